"""torch.compile (inductor) against eager for the paper's conv encoder and decoder, forward and
backward at the training shape, timed side by side in one process (medians of interleaved runs).

    python bench/compile_convs.py [--frames 1984] [--repeats 5] [--threads 2]

The pendulum recipe's step encodes and decodes B64 x 31 = 1984 frames of 64x64; the convs are
most of the step (bench/train_step.py --parts). Prints the CPU model, the compile time, and each
setting's median seconds and its ratio to eager.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from lgssm_ppl.networks import ConvDecoder, ConvEncoder


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1984)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    enc, dec = ConvEncoder(2, bf16="false"), ConvDecoder(2, bf16="false")
    x = torch.rand(args.frames, 1, 64, 64)

    def step(e, d):
        a, s = e(x)
        loss = (d(a + s) - x).square().sum()
        loss.backward()
        return loss

    eager = lambda: step(enc, dec)  # noqa: E731
    t0 = time.perf_counter()
    enc_c, dec_c = torch.compile(enc), torch.compile(dec)
    step(enc_c, dec_c)  # compiles forward and backward
    compile_s = time.perf_counter() - t0
    compiled = lambda: step(enc_c, dec_c)  # noqa: E731
    with torch.no_grad():
        diff = float((enc(x[:64])[0] - enc_c(x[:64])[0]).abs().max())
    times = {"eager fp32": [], "torch.compile fp32": []}
    eager()
    for _ in range(args.repeats):
        for name, fn in (("eager fp32", eager), ("torch.compile fp32", compiled)):
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    print(f"CPU: {_cpu()}; torch {torch.__version__}; {args.threads} threads; {args.frames} frames "
          f"64x64; compile {compile_s:.1f} s; max |encoder difference| {diff:.2e}")
    base = statistics.median(times["eager fp32"])
    print(f"{'setting':<22} {'median s':>9} {'vs eager':>9}")
    for name, ts in times.items():
        m = statistics.median(ts)
        print(f"{name:<22} {m:>9.3f} {base / m:>8.2f}x")


if __name__ == "__main__":
    main()
