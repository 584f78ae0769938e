"""Time one SVI step (forward + backward + Adam) of the paper's model at its training shapes.

    /work/venv/bin/python bench/train_step.py [--steps 5] [--threads 2] [--shapes pendulum ur10]

OpenMP's default spin-waiting makes small ops (the Kalman loop, the GRU) tens of times slower
when the two cores are shared with other processes, so this script sets
``OMP_WAIT_POLICY=PASSIVE`` unless the environment already sets it (training should do the same).

Prints, per shape and with the bf16 autocast of the convolutions on and off, the median
seconds per step, sequences/s and frames/s, and what the Kalman part costs (the prior's
``log p(a | u)`` forward and backward on its own). Reference: the authors' released code takes
a median 5.5 s per pendulum step (11.5 sequences/s) on a 2-core machine of this kind.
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

from lgssm_ppl.distributions import CollapsedLGSSM  # noqa: E402
from lgssm_ppl.config import ModelConfig  # noqa: E402
from lgssm_ppl.model import LatentDynamicsModel  # noqa: E402

SHAPES = {
    # batch 64 windows of 31 frames, Dz=3, Da=2, Du=1, K=15, GRU 128 (released pendulum script)
    "pendulum": (64, 31, ModelConfig(z_dim=3, a_dim=2, u_dim=1)),
    # batch 64 windows of 6 frames, Dz=10, Da=4, Du=2 (paper/reference-settings.md)
    "ur10": (64, 6, ModelConfig(z_dim=10, a_dim=4, u_dim=2)),
}
REFERENCE_SEQ_PER_S = 11.5  # authors' code, pendulum shape


def _median_time(fn, steps: int) -> float:
    fn()  # warm-up: allocations, autocast caches
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_shape(name: str, steps: int, bf16: bool) -> dict:
    B, T, cfg = SHAPES[name]
    cfg = ModelConfig.from_dict({**cfg.to_dict(), "conv_bf16": bf16})
    torch.manual_seed(0)
    pyro.clear_param_store()
    model = LatentDynamicsModel(cfg)
    x = torch.rand(B, T, cfg.channels, cfg.image_size, cfg.image_size)
    u = 0.1 * torch.randn(B, T - 1, cfg.u_dim)
    svi = SVI(model.model, model.guide, pyro.optim.Adam({"lr": 3e-4}), Trace_ELBO())
    step = _median_time(lambda: svi.step(x, u), steps)
    a = model.encode(x)[0].detach().requires_grad_()

    def kalman_part():
        model.zero_grad()
        CollapsedLGSSM(model.dynamics, u).log_prob(a).sum().backward()

    kalman = _median_time(kalman_part, steps)
    # the bound on fixed data, same weights (seed 0 before training) and same noise
    pyro.clear_param_store()
    torch.manual_seed(0)
    fresh = LatentDynamicsModel(cfg)
    with torch.no_grad():
        torch.manual_seed(1)
        elbo = fresh.loss_terms(x, u)["elbo"].item()
    return {"shape": name, "bf16": bf16, "step_s": step, "seq_per_s": B / step,
            "frames_per_s": B * T / step, "kalman_s": kalman, "elbo": elbo,
            "params": sum(p.numel() for p in model.parameters())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="timed steps per setting")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (training uses 2)")
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, median of {args.steps} steps, "
          f"OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}, load average "
          f"{os.getloadavg()[0]:.1f}")
    header = (f"{'shape':9} {'bf16':>5} {'s/step':>7} {'seq/s':>7} {'frames/s':>9} "
              f"{'kalman s':>9} {'kalman %':>8} {'vs ref':>7} {'params':>9}")
    print(header)
    rows = []
    for name in args.shapes:
        for bf16 in (True, False):
            r = bench_shape(name, args.steps, bf16)
            rows.append(r)
            ref = (f"{r['seq_per_s'] / REFERENCE_SEQ_PER_S:6.2f}x" if name == "pendulum"
                   else f"{'-':>7}")
            print(f"{name:9} {str(bf16):>5} {r['step_s']:7.3f} {r['seq_per_s']:7.1f} "
                  f"{r['frames_per_s']:9.0f} {r['kalman_s']:9.3f} "
                  f"{100 * r['kalman_s'] / r['step_s']:7.1f}% {ref} {r['params']:9d}", flush=True)
    for name in args.shapes:
        on, off = (next(r for r in rows if r["shape"] == name and r["bf16"] is b)
                   for b in (True, False))
        print(f"{name}: bf16 autocast speed-up {off['step_s'] / on['step_s']:.2f}x; one-sample "
              f"ELBO per sequence at initialisation {on['elbo']:.2f} (bf16) vs "
              f"{off['elbo']:.2f} (fp32), relative difference "
              f"{abs(on['elbo'] - off['elbo']) / abs(off['elbo']):.1e}")


if __name__ == "__main__":
    main()
