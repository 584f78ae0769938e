"""How well a pendulum model predicts the pole as it approaches upright: the swing-up's catch.

From states near upright and moving towards it (some with enough energy to go over, ``s > 0``,
some not, ``s < 0``, with ``s = θ + θ̇ / 4.4`` the unstable mode), the true frames are rendered
for ``--n-init`` frames and then ``--horizon`` more under zero torque; the model filters the
first ones and predicts the rest. Each predicted frame's angle is read by the nearest rendered
frame on a 0.5° grid (the image is a function of the angle alone), against the simulator's.
A model that cannot tell whether the pole will go over cannot plan to stop it there.
Last column: the mean absolute angle error over the horizon (rad); one start at rest 0.3 rad
off upright is the reference of a slow pole. No training data is needed.
Run: ``python bench/approach_prediction.py [--checkpoint pendulum] [--n-init 4] [--horizon 15]``.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

# (angle, angular velocity) from the left towards upright; s = θ + θ̇/4.4 above or below 0
STARTS = [(-0.85, 4.4), (-0.85, 3.6), (-0.6, 3.5), (-0.6, 2.4), (-0.4, 2.5), (-0.4, 1.6),
          (0.3, 0.0)]


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="pendulum", help="a pendulum checkpoint or name")
    parser.add_argument("--n-init", type=int, default=4, help="frames filtered (default 4)")
    parser.add_argument("--horizon", type=int, default=15, help="frames predicted (default 15)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from lgssm_ppl.checkpoint import load_checkpoint
    from lgssm_ppl.plugins import TASKS

    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    task = TASKS.create("pendulum", image_size=model.config.image_size)
    try:
        lin = task.balance_linearisation()
        grid = np.linspace(-np.pi, np.pi, 721)[:-1]
        frames = []
        for t in grid:
            task.reset(state=np.array([t, 0.0]))
            frames.append(task.observe()[0].ravel())
        G = np.stack(frames)
        print(f"{args.checkpoint}: {args.n_init} frames filtered, {args.horizon} predicted at "
              "zero torque; angles every 3rd predicted frame (rad)")
        print(f"{'start (angle, velocity)':>24} {'s':>6}  {'simulator':<34} {'model':<34} {'err':>5}")
        errs = []
        for th0, om0 in STARTS:
            task.reset(state=np.array([th0, om0]))
            x, s = [], []
            for _ in range(args.n_init + args.horizon):
                x.append(task.observe())
                s.append(task.state())
                task.step(np.zeros(1))
            x = torch.from_numpy(np.stack(x))[None]
            true = np.stack(s)[args.n_init:, 0]
            with torch.no_grad():
                a = model.encode(x[:, :args.n_init])[0]
                post = model.filter(a, torch.zeros(1, args.n_init - 1, model.config.u_dim))
                pred = model.predict(post, torch.zeros(1, args.horizon, model.config.u_dim))
                out = model.decode(pred.a_means[0]).numpy().reshape(args.horizon, -1)
            est = grid[((out[:, None, :] - G[None]) ** 2).sum(-1).argmin(1)]
            err = float(np.abs(_wrap(est - true)).mean())
            errs.append(err)
            mode = th0 + lin["lam"] / lin["omega2"] * om0
            fmt = lambda v: " ".join(f"{x:+.2f}" for x in v[::3])  # noqa: E731
            print(f"{f'({th0:+.2f}, {om0:+.1f})':>24} {mode:>+6.2f}  {fmt(true):<34} "
                  f"{fmt(est):<34} {err:>5.2f}")
        print(f"mean error over the approaching starts: {np.mean(errs[:-1]):.2f} rad; "
              f"from rest: {errs[-1]:.2f}")
    finally:
        task.close()


if __name__ == "__main__":
    main()
