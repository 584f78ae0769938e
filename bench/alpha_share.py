"""The paper's setting per corruption kind: 4 initial frames filtered through
``model.filter_images``, frames 2 and 4 corrupted, the state error 20 steps on.

Per kind: the ROC AUC of α (clean run's frames against the corrupted ones), the mean α of the
corrupted frames and the share of them at exactly 0, the mean α of the uncorrupted frames of
the same windows, ``combined``'s recon and scale α of the corrupted frames, the mean state
error (rad, nearest-neighbour state probe) at step 20 with α,
without α and (``--oracle``) with α = 0 on exactly the corrupted frames and 1 elsewhere; the
clean windows with and without α. ``shiftN`` shifts the frame N px to the right (black fill).

    python bench/alpha_share.py CKPT HELD_OUT --probe PROBE --plugin combined_share --oracle
    python bench/alpha_share.py CKPT HELD_OUT --probe PROBE --kinds drop,swap,shift4 --n 64

The figures and the commands that collect the episodes: docs/design/alpha-share.md.
"""
import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from lgssm_ppl.checkpoint import load_checkpoint
from lgssm_ppl.evaluation.episodes import clean_frames, frames_tensor, load_episodes
from lgssm_ppl.evaluation.robustness import corrupt_window
from lgssm_ppl.evaluation.skill import fit_probe
from lgssm_ppl.filtering import filter_relinearized
from lgssm_ppl.metrics import roc_auc
from lgssm_ppl import novelty as nv

TUNED = ("drop", "swap", "shift4", "occlusion_black")
UNTUNED = ("noise", "obstruction", "blur", "defocus", "stale", "salt_pepper", "stripes",
           "overexpose", "underexpose", "gain", "occlusion_grey")


def corrupt(x, kind, at, rng, donor):
    if kind.startswith("shift"):
        px = int(kind[5:])
        out = x.copy()
        for k in at:
            s = np.zeros_like(x[k])
            s[:, px:] = x[k][:, :-px]
            out[k] = s
        return out
    return corrupt_window(x, kind, at, rng, donor)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ckpt")
    ap.add_argument("data")
    ap.add_argument("--probe", required=True, help="episodes to fit the state probe on")
    ap.add_argument("--kinds", default=",".join(TUNED))
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-init", type=int, default=4)
    ap.add_argument("--at", default="1,3")
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--plugin", default=None)
    ap.add_argument("--oracle", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.manual_seed(0)
    model, meta = load_checkpoint(args.ckpt)
    model.eval()
    eps = load_episodes([args.data], progress=False)[: args.n]
    probe_eps = load_episodes([args.probe], progress=False)
    probe, _ = fit_probe(probe_eps, "pendulum")
    n, H = args.n_init, args.horizon
    at = [int(v) for v in args.at.split(",")]
    clean = np.stack([clean_frames(e)[: n + H] for e in eps])
    u_all = torch.from_numpy(np.stack([e.actions[: n + H - 1] for e in eps]).astype(np.float32))
    truth = np.stack([e.states[n + H - 1] for e in eps])
    cal = model.novelty_calibration
    plugin = args.plugin

    def run(inputs, mode):
        x = frames_tensor(inputs)
        u = u_all[:, : n - 1]
        with torch.no_grad():
            if mode == "plain":
                post, alpha = model.filter_images(x, u, False)
            elif mode == "alpha":
                post, alpha = model.filter_images(x, u, True, plugin)
            elif mode == "oracle":
                a, _, _ = model.frame_statistics(x)
                alpha = torch.ones(x.shape[:2])
                alpha[:, at] = 0.0
                c = model.config
                post = filter_relinearized(model.dynamics, a, u, alpha, None, c.relinearize_passes,
                                           c.relinearize_damping, c.relinearize_tol)
            img = model.predict(post, u_all[:, n - 1:]).images
        last = img[:, -1, 0].float().clamp(0, 1).numpy()
        err = probe.error(probe(last), truth)
        return err, alpha.double().numpy()

    def parts(inputs):
        x = frames_tensor(inputs)
        with torch.no_grad():
            _, _, st = model.frame_statistics(x)
            return (nv.recon_alpha(st, cal).numpy(), nv.scale_alpha(st, cal).numpy())

    res = {}
    e_plain, _ = run(clean[:, :n], "plain")
    e_alpha, a_clean = run(clean[:, :n], "alpha")
    rc, sc = parts(clean[:, :n])
    res["clean"] = {"err_alpha": float(e_alpha.mean()), "err_plain": float(e_plain.mean()),
                    "alpha_mean": float(a_clean.mean()), "alpha_at": float(a_clean[:, at].mean()),
                    "recon_at": float(rc[:, at].mean()), "scale_at": float(sc[:, at].mean()),
                    "alpha_min_at": float(a_clean[:, at].min())}
    print(f"{args.ckpt} n={len(eps)} clean: err α {e_alpha.mean():.3f} plain {e_plain.mean():.3f} "
          f"mean α {a_clean.mean():.3f} (at {a_clean[:, at].mean():.3f}, frame means "
          f"{np.round(a_clean.mean(0), 3).tolist()})", flush=True)
    base = float(e_alpha.mean())
    for kind in args.kinds.split(","):
        rng = np.random.default_rng(args.seed)
        inputs = []
        for i, x in enumerate(clean[:, :n]):
            donor = np.concatenate([clean[j, :n] for j in range(len(eps)) if j != i])
            inputs.append(corrupt(x, kind, at, rng, donor))
        inputs = np.stack(inputs)
        ea, aa = run(inputs, "alpha")
        ep, _ = run(inputs, "plain")
        row = {"auc": float(roc_auc(a_clean.ravel(), aa[:, at].ravel())),
               "alpha_at": float(aa[:, at].mean()), "alpha_zero": float((aa[:, at] == 0).mean()),
               "alpha_others": float(np.delete(aa, at, 1).mean()),
               "err_alpha": float(ea.mean()), "err_plain": float(ep.mean()),
               "err_alpha_med": float(np.median(ea))}
        rc, sc = parts(inputs)
        row["recon_at"], row["scale_at"] = float(rc[:, at].mean()), float(sc[:, at].mean())
        if args.oracle:
            eo, _ = run(inputs, "oracle")
            row["err_oracle"] = float(eo.mean())
        res[kind] = row
        print(f"  {kind:16s} auc {row['auc']:.3f} α@ {row['alpha_at']:.3f} (0: {row['alpha_zero']:.2f}, "
              f"recon {row['recon_at']:.2f} scale {row['scale_at']:.2f}) others {row['alpha_others']:.2f} | err α "
              f"{row['err_alpha']:.3f} ({row['err_alpha'] / base:.1f}x) plain {row['err_plain']:.3f} "
              f"({row['err_plain'] / base:.1f}x)"
              + (f" oracle {row['err_oracle']:.3f} ({row['err_oracle'] / base:.1f}x)" if args.oracle else ""),
              flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "res": res}, f, indent=1)


if __name__ == "__main__":
    t = time.time()
    main()
    print(f"{time.time() - t:.0f} s", file=sys.stderr)
