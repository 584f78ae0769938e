"""Time one SVI step (forward + backward + Adam) of the paper's model at its training shapes,
against a baseline measured in the same run, and the CPU recipes' steps against their FLOP
limit.

    python bench/train_step.py --quick          # ~1 min: pendulum, batch 8 x 31, 2 steps
    python bench/train_step.py [--steps 3] [--batch 64] [--shapes pendulum ur10] [--bf16] [--parts]
    python bench/train_step.py --limit [--recipes pendulum_cpu ur10_cpu] [--limit-steps 20]

``--limit`` times, for each recipe at its own batch and window (random frames), the step as
``lgssm train`` runs it (``train.fast_step``: :mod:`lgssm_ppl.training.fast_step`) and the
reference ``Trace_ELBO`` step, interleaved in one process (the median of ``--limit-steps``
steps, two rounds), counts the reference step's FLOPs with torch's ``FlopCounterMode``,
measures the machine's fp32 GEMM rate (2048 x 2048 ``torch.mm``) in the same run, and prints
the FLOP limit (GFLOP / GEMM rate) and the share of it each step reaches. The ``--shapes``
table gains a ``fast`` row (the default nets with the fast step).

The baseline stands in for the authors' released code: the same model with a plain fp32
NCHW build of the paper's conv encoder and decoder (``nn.Sequential`` of ``nn.Conv2d`` /
``nn.ConvTranspose2d``, the first transposed convolution on the 1x1 map included; sizes in
docs/reference/reference-settings.md), unoptimised: oneDNN's default kernels, no layout conversion,
no precision choice. Settings timed, interleaved step by step in one process (the first round
is a warm-up, then the median of ``--steps`` rounds):

- ``baseline``: the plain build above;
- ``default``: the package as a user gets it (``model.conv_bf16=auto``: the per-CPU probe of
  :mod:`lgssm_ppl.precision` picks precision and layout);
- ``fp32``: ``model.conv_bf16=false`` (fp32, channels-last);
- ``bf16``: ``model.conv_bf16=true``, only with ``--bf16`` (10x slower than fp32 on CPUs
  without bf16 units, so not timed by default).

``--parts`` adds, per setting, the encoder (forward + backward), decoder and likelihood
(forward + backward) and the Kalman part (``log p(a | u)`` forward + backward) on their own;
what the step costs beyond their sum is Pyro, the optimiser and the rest.

OpenMP's default spin-waiting makes small ops (the Kalman loop, the GRU) tens of times slower
when the two cores are shared with other processes, so this script sets
``OMP_WAIT_POLICY=PASSIVE`` unless the environment already sets it (training should do the same).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

# before torch loads the OpenMP runtime
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pyro  # noqa: E402
import pyro.optim  # noqa: E402
import torch  # noqa: E402
from pyro.infer import SVI, Trace_ELBO  # noqa: E402
from torch import nn  # noqa: E402

from lgssm_ppl import precision  # noqa: E402
from lgssm_ppl.config import ModelConfig  # noqa: E402
from lgssm_ppl.distributions import CollapsedLGSSM  # noqa: E402
from lgssm_ppl.model import LatentDynamicsModel  # noqa: E402
from lgssm_ppl.networks import probe_nets  # noqa: E402
from lgssm_ppl.training.objective import ELBOLoss  # noqa: E402

SHAPES = {
    # windows of 31 frames, Dz=3, Da=2, Du=1, K=15, GRU 128 (recipes/pendulum.py)
    "pendulum": (31, ModelConfig(z_dim=3, a_dim=2, u_dim=1, likelihood="bernoulli")),
    # windows of 6 frames, Dz=10, Da=4, Du=2 (docs/reference/reference-settings.md)
    "ur10": (6, ModelConfig(z_dim=10, a_dim=4, u_dim=2)),
}


class PlainEncoder(nn.Module):
    """The paper's conv encoder as the released code builds it: fp32, NCHW, nn modules."""

    def __init__(self, a_dim: int):
        super().__init__()
        self.a_dim = a_dim
        self.net = nn.Sequential(
            nn.Conv2d(1, 32, 4, 2), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
            nn.Conv2d(64, 128, 4, 2), nn.ReLU(), nn.Conv2d(128, 256, 4, 2), nn.ReLU(),
            nn.Flatten(), nn.Linear(1024, 2 * a_dim))

    def forward(self, x):
        h = self.net(x.reshape(-1, *x.shape[-3:])).reshape(*x.shape[:-3], 2 * self.a_dim)
        mean, log_var = h.split(self.a_dim, -1)
        return mean, (0.5 * log_var).exp() + 1e-4


class PlainDecoder(nn.Module):
    """The paper's conv decoder as the released code builds it: fp32, NCHW, nn modules."""

    def __init__(self, a_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(a_dim, 1024), nn.Unflatten(1, (1024, 1, 1)),
            nn.ConvTranspose2d(1024, 128, 5, 2), nn.ReLU(), nn.ConvTranspose2d(128, 64, 5, 2),
            nn.ReLU(), nn.ConvTranspose2d(64, 32, 6, 2), nn.ReLU(),
            nn.ConvTranspose2d(32, 1, 6, 2), nn.Sigmoid())

    def forward(self, a):
        y = self.net(a.reshape(-1, a.shape[-1]))
        return y.reshape(*a.shape[:-1], *y.shape[1:])


def _build(setting: str, cfg: ModelConfig) -> LatentDynamicsModel:
    torch.manual_seed(0)
    if setting == "baseline":
        return LatentDynamicsModel(cfg, encoder=PlainEncoder(cfg.a_dim),
                                   decoder=PlainDecoder(cfg.a_dim))
    value = {"default": "auto", "fast": "auto", "fp32": "false", "bf16": "true"}[setting]
    return LatentDynamicsModel(ModelConfig.from_dict({**cfg.to_dict(), "conv_bf16": value}))


class _FastStep:
    """``step(x, u)`` as ``lgssm train`` runs it: the fast loss, backward, torch Adam."""

    def __init__(self, model: LatentDynamicsModel, lr: float, fast: bool = True):
        self.model, self.loss = model, ELBOLoss(model, fast=fast)
        self.opt = torch.optim.Adam(model.parameters(), lr=lr)

    def step(self, x, u) -> float:
        self.opt.zero_grad(set_to_none=True)
        loss = self.loss(x, u) / x.shape[0]
        loss.backward()
        self.opt.step()
        return float(loss.detach())


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _parts(model: LatentDynamicsModel, x, u) -> dict:
    """Seconds of the encoder, decoder + likelihood and Kalman part, each fwd + bwd alone."""
    model.zero_grad()
    out = {"encoder": _timed(lambda: model.encoder(x)[0].sum().backward())}
    a = model.encoder(x)[0].detach()

    def dec():
        model.likelihood(model.decoder(a)).log_prob(x).sum().backward()

    out["decoder"] = _timed(dec)
    a = a.requires_grad_()
    out["kalman"] = _timed(
        lambda: CollapsedLGSSM(model.dynamics, u).log_prob(a).sum().backward())
    model.zero_grad()
    return out


def bench_shape(name: str, batch: int, steps: int, settings: list[str], parts: bool) -> list:
    T, cfg = SHAPES[name]
    torch.manual_seed(0)
    x = torch.rand(batch, T, cfg.channels, cfg.image_size, cfg.image_size)
    u = 0.1 * torch.randn(batch, T - 1, cfg.u_dim)
    runs = {}
    for s in settings:
        model = _build(s, cfg)
        pyro.clear_param_store()
        # each SVI keeps its own param store so the interleaved runs do not share parameters
        store = pyro.get_param_store().get_state()
        runs[s] = dict(model=model, store=store,
                       svi=SVI(model.model, model.guide, pyro.optim.Adam({"lr": 3e-4}),
                               Trace_ELBO()), t=[], parts=[])
        if s == "fast":
            runs[s]["svi"] = _FastStep(model, 3e-4)
    for r in range(steps + 1):  # pass 0: warm-up
        for s, run in runs.items():
            pyro.get_param_store().set_state(run["store"])
            dt = _timed(lambda: run["svi"].step(x, u))
            run["store"] = pyro.get_param_store().get_state()
            if parts:
                p = _parts(run["model"], x, u)
            if r:
                run["t"].append(dt)
                if parts:
                    run["parts"].append(p)
    rows = []
    for s, run in runs.items():
        step = statistics.median(run["t"])
        row = {"shape": name, "setting": s, "step_s": step, "seq_per_s": batch / step,
               "frames_per_s": batch * T / step, "all": run["t"]}
        if parts:
            for k in ("encoder", "decoder", "kalman"):
                row[k] = statistics.median(p[k] for p in run["parts"])
        rows.append(row)
    return rows


def gemm_rate(threads: int, n: int = 2048, reps: int = 10) -> float:
    """GFLOP/s of an fp32 ``n x n`` matrix product (the best of ``reps``, after a warm-up)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = min(_timed(lambda: torch.mm(a, b)) for _ in range(reps))
    return 2 * n ** 3 / best / 1e9


def step_gflop(step, x, u) -> float:
    """GFLOP of one ``step(x, u)`` (forward, backward, optimiser) by torch's FlopCounterMode."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        step(x, u)
    return counter.get_total_flops() / 1e9


def limit_rows(recipe: str, steps: int) -> dict:
    """The fast and the reference step of ``recipe`` at its batch and window, interleaved in
    one process: two rounds of ``steps`` timed steps each (medians), after two warm-up steps."""
    from lgssm_ppl.config import load_recipe
    from lgssm_ppl.demo import FULL, demo_config

    cfg = demo_config(FULL) if recipe == "demo" else load_recipe(recipe)
    c, B, T = cfg.model, cfg.train.batch_size, cfg.data.window
    torch.manual_seed(0)
    x = torch.rand(B, T, c.channels, c.image_size, c.image_size)
    u = 0.3 * torch.randn(B, T - 1, c.u_dim)
    runs = {}
    for name, fast in (("fast", True), ("reference", False)):
        torch.manual_seed(0)
        pyro.clear_param_store()
        runs[name] = _FastStep(LatentDynamicsModel(c), 1e-5, fast=fast)
    gflop = step_gflop(runs["reference"].step, x, u)
    rounds = []
    for _ in range(2):
        times = {k: [] for k in runs}
        for i in range(steps + 2):
            for k, run in runs.items():
                dt = _timed(lambda: run.step(x, u))
                if i >= 2:
                    times[k].append(dt)
        rounds.append({k: statistics.median(v) for k, v in times.items()})
    return {"recipe": recipe, "shape": f"{B}x{T}", "gflop": gflop, "rounds": rounds,
            "reason": runs["fast"].loss.reason}


def report_limits(recipes, steps: int, threads: int) -> None:
    torch.set_num_threads(threads)
    rate = gemm_rate(threads)
    print(f"fp32 GEMM 2048^2 on {threads} threads: {rate:.0f} GFLOP/s (best of 10, this run); "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'recipe':13} {'B x T':>6} {'GFLOP':>6} {'limit ms':>8}  round  {'fast ms':>8} "
          f"{'ref ms':>8} {'speed-up':>8} {'fast % of limit':>15}")
    for recipe in recipes:
        row = limit_rows(recipe, steps)
        limit = row["gflop"] / rate
        for i, r in enumerate(row["rounds"]):
            head = (f"{recipe:13} {row['shape']:>6} {row['gflop']:6.3f} {1e3 * limit:8.2f}" if not i
                    else " " * 37)
            print(f"{head}  {i + 1:>5}  {1e3 * r['fast']:8.1f} {1e3 * r['reference']:8.1f} "
                  f"{r['reference'] / r['fast']:7.2f}x {100 * limit / r['fast']:14.1f}%", flush=True)
        if row["reason"] is not None:
            print(f"  ({recipe}: the fast step is not used: {row['reason']})")
    print(f"load average {os.getloadavg()[0]:.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3, help="timed steps per setting")
    parser.add_argument("--batch", type=int, default=64, help="sequences per step")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (training uses 2)")
    parser.add_argument("--shapes", nargs="+", default=["pendulum"], choices=list(SHAPES))
    parser.add_argument("--bf16", action="store_true", help="also time model.conv_bf16=true")
    parser.add_argument("--parts", action="store_true",
                        help="also time encoder / decoder / Kalman forward+backward alone")
    parser.add_argument("--quick", action="store_true",
                        help="pendulum at batch 8, 2 timed steps (about a minute)")
    parser.add_argument("--limit", action="store_true",
                        help="the CPU recipes' steps against their FLOP limit (module docstring)")
    parser.add_argument("--recipes", nargs="+", default=["pendulum_cpu", "ur10_cpu"],
                        help="recipes for --limit; 'demo' is lgssm demo's model, 'pendulum' the "
                             "paper's conv shape (B64 x 31, 64 x 64: seconds per step)")
    parser.add_argument("--limit-steps", type=int, default=20, help="timed steps per round")
    args = parser.parse_args()
    if args.quick:
        args.batch, args.steps, args.shapes = 8, 2, ["pendulum"]
    torch.set_num_threads(args.threads)
    choice = precision.conv_choice("auto", probe_nets)
    flags = precision.bf16_flags()
    print(f"CPU {precision._cpu_model()!r} ({os.cpu_count()} logical CPUs; bf16 units: "
          f"{', '.join(flags) if flags else 'none'}); GPU: not used")
    print(f"torch {torch.__version__}, {args.threads} threads, median of {args.steps} "
          f"interleaved steps after one warm-up, OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(precision.describe(choice))
    if args.limit:
        report_limits(args.recipes, args.limit_steps, args.threads)
        return
    settings = ["baseline", "default", "fast", "fp32"] + (["bf16"] if args.bf16 else [])
    head = (f"{'shape':9} {'setting':9} {'B x T':>7} {'s/step':>7} {'seq/s':>6} {'frames/s':>8} "
            f"{'vs baseline':>11}")
    if args.parts:
        head += f" {'enc s':>6} {'dec s':>6} {'kalman s':>8} {'rest s':>6}"
    print(head + "   all steps (s)")
    for name in args.shapes:
        rows = bench_shape(name, args.batch, args.steps, settings, args.parts)
        base = next(r for r in rows if r["setting"] == "baseline")["step_s"]
        T = SHAPES[name][0]
        for r in rows:
            line = (f"{name:9} {r['setting']:9} {f'{args.batch}x{T}':>7} {r['step_s']:7.2f} "
                    f"{r['seq_per_s']:6.1f} {r['frames_per_s']:8.0f} "
                    f"{base / r['step_s']:10.2f}x")
            if args.parts:
                rest = r["step_s"] - r["encoder"] - r["decoder"] - r["kalman"]
                line += f" {r['encoder']:6.2f} {r['decoder']:6.2f} {r['kalman']:8.2f} {rest:6.2f}"
            print(line + "   " + " ".join(f"{t:.2f}" for t in r["all"]), flush=True)


if __name__ == "__main__":
    main()
