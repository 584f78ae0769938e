"""Write docs/results/scene-perturbations.md from the outputs of bench/scene_perturbations.py.

Usage::

    python docs/scripts/scene_perturbations_page.py RUN [RUN ...] [--out docs/results]
        [--assets docs/assets] [--control TASK=DIR ...]

``RUN`` is the ``--out`` of ``bench/scene_perturbations.py``: its ``results.json`` gives the
per-kind table, its perturbed logs (``RUN/TASK/KIND/episode_00000.mcap``, clean render on
``/camera/image_clean``) the strips of what the camera saw, written as PNG into the assets
folder. The page is stamped with the command, the CPU, the commit and the date of the outputs
(as ``docs/scripts/results_pages.py`` stamps the other results pages), and says which of the
targets each kind meets. ``--control TASK=DIR`` adds the occluder classes of an ``lgssm control
--experiment --corrupt kind=occluder`` run.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from results_pages import commit, cpu_model, table  # noqa: E402

COMMAND = ("nice -n 10 python bench/scene_perturbations.py --out RUN_TASK --tasks TASK --episodes 24 "
           "--probe-episodes 150")
STRIP_FRAMES = 8
# the thresholds each table marks: detection on visibly changed frames, prediction with α within 1.5x of
# clean, without α at least 2x worse than with it, α's cost on clean frames at most 2 %
AUC_TARGET, WITH_TARGET, WITHOUT_TARGET, CLEAN_COST = 0.95, 1.5, 2.0, 0.02


def strip(run: Path, task: str, kinds: list[str], dst: Path) -> bool:
    """Clean frames on top, then one row per kind: the same instants as perturbed."""
    from PIL import Image, ImageDraw

    from lgssm_ppl.mcap_log import read_episode

    rows, names = [], []
    for kind in kinds:
        path = run / task / kind / "episode_00000.mcap"
        if not path.is_file():
            continue
        ep = read_episode(path)
        if not rows:
            rows.append(ep.clean_images[:STRIP_FRAMES])
            names.append("clean")
        rows.append(ep.images[:STRIP_FRAMES])
        names.append(kind)
    if not rows:
        return False
    H, W = rows[0].shape[-2:]
    scale = max(2, 128 // W)
    label_w, gap = 110, 2
    canvas = Image.new("L", (label_w + STRIP_FRAMES * (W * scale + gap), len(rows) * (H * scale + gap)), 40)
    draw = ImageDraw.Draw(canvas)
    for r, (frames, name) in enumerate(zip(rows, names)):
        y = r * (H * scale + gap)
        draw.text((6, y + H * scale // 2 - 6), name, fill=255)
        for c, frame in enumerate(frames):
            img = Image.fromarray(np.asarray(frame)).resize((W * scale, H * scale), Image.NEAREST)
            canvas.paste(img, (label_w + c * (W * scale + gap), y))
    dst.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(dst)
    return True


def _ci(d: dict, key: str, low: str, high: str) -> str:
    if d.get(key) is None:
        return "–"
    return f"{d[key]:.3f} [{d[low]:.3f}, {d[high]:.3f}]"


def _err(p: dict) -> str:
    return f"{p['median']:.3f} [{p['low']:.3f}, {p['high']:.3f}]"


def task_section(task: str, rows: dict) -> list[str]:
    unit = next(iter(rows.values()))["prediction"]["unit"]
    head = ["kind", "AUC all [95 % CI]", "AUC visible [95 % CI]", "visible / perturbed frames",
            f"error with α ({unit})", "error without α", "error clean", "with α / clean",
            "without / with α", "α's cost on clean"]
    body, verdicts = [], []
    for kind, r in rows.items():
        d, p = r["detection"], r["prediction"]
        body.append([kind, _ci(d, "auc", "auc_low", "auc_high"),
                     _ci(d, "auc_visible", "auc_visible_low", "auc_visible_high"),
                     f"{d['visible_frames']} / {d['frames']}", _err(p["perturbed, with α"]),
                     _err(p["perturbed, without α"]), _err(p["clean, without α"]),
                     p["ratio with α / clean"], p["ratio without / with α"],
                     f"{100 * p['clean cost of α']:+.1f} %"])
        auc = d["auc_visible"]
        verdicts.append([kind, None if auc is None else auc >= AUC_TARGET,
                         p["ratio with α / clean"] <= WITH_TARGET,
                         p["ratio without / with α"] >= WITHOUT_TARGET,
                         p["clean cost of α"] <= CLEAN_COST])
    lines = [f"## {task}", "", f"![{task}: clean frames, then each kind](../assets/"
             f"scene_perturbations_{task}.png)", "",
             f"*First held-out episode, frames 1-{STRIP_FRAMES}: the top row is the task's own "
             "render, each row below the same instants in the perturbed scene.*", ""]
    lines += table(head, body)
    lines += ["Each kind against the thresholds (AUC >= 0.95 on visibly changed frames; with α within 1.5x of clean; "
              "without α at least 2x worse than with; α's cost on clean frames <= 2 %):", ""]
    lines += table(["kind", "detection", "with α <= 1.5x clean", "without α >= 2x with",
                    "clean cost <= 2 %"], verdicts)
    return lines


CONTROL_COMMANDS = {
    "pendulum": "lgssm control pendulum --task pendulum --experiment --corrupt kind=occluder "
                "--classes 0x1,1x2,2x3 --trials 5 --repeats 1 --out CONTROL_PENDULUM",
    "ur10": "lgssm control ur10 --task ur10 --experiment --corrupt kind=occluder --classes "
            "1x2,2x2 --repeats 1 --out CONTROL_UR10",
}


def _median_ci(values) -> str:
    from lgssm_ppl.evaluation.scene import median_ci

    if not len(values):
        return "–"
    m, lo, hi = median_ci(values)
    return f"{m:.3f} [{lo:.3f}, {hi:.3f}]"


def control_section(folders: dict) -> list[str]:
    """The occluder classes of ``lgssm control --experiment`` runs (``task -> --out``)."""
    lines = ["## Control", "",
             "The occlusion experiment of section IV-B with the scene occluder in place of the "
             "painted rectangle: every start x occluder class (N_o passes of D frames; 0x1 is "
             "the clean run from the same starts), with and without α under the same seed, so "
             "the same occluder paths. Cost: the tracking cost sum_k ||q_goal - q_k||^2 "
             "(rad^2); medians over runs with bootstrap 95 % intervals; *with < without*: the "
             "share of paired runs where α's cost is lower.", ""]
    if not folders:
        return lines + ["Not measured: " + "; ".join(f"`{c}`" for c in CONTROL_COMMANDS.values()), ""]
    rows = []
    for task, folder in folders.items():
        path = Path(folder) / "control" / "experiment.json"
        if not path.is_file():
            rows.append([task, "not measured", "", "", "", "", ""])
            continue
        data = json.loads(path.read_text())["rows"]
        classes = sorted({(r["N_o"], r["D"]) for r in data})
        for n_o, d in classes:
            pick = [r for r in data if (r["N_o"], r["D"]) == (n_o, d)]
            w = {(r["trial"], r["repeat"]): r for r in pick if r["use_alpha"]}
            wo = {(r["trial"], r["repeat"]): r for r in pick if not r["use_alpha"]}
            pairs = [k for k in w if k in wo]
            wins = float(np.mean([w[k]["cost"] < wo[k]["cost"] for k in pairs])) if pairs else None
            falls = [sum(bool(r.get("fell")) for r in group.values()) if any("fell" in r for r in group.values())
                     else None for group in (w, wo)]
            rows.append([task, f"{n_o}x{d}", len(pairs), _median_ci([r["cost"] for r in w.values()]),
                         _median_ci([r["cost"] for r in wo.values()]), wins,
                         "–" if falls[0] is None else f"{falls[0]} / {falls[1]}"])
        lines += [f"`{CONTROL_COMMANDS.get(task, task)}`", ""]
    return lines + table(["task", "class N_oxD", "paired runs", "cost with α", "cost without α",
                          "with < without", "falls with / without"], rows)


SWINGUP_COMMAND = ("lgssm control pendulum --task pendulum --episodes 2 --steps 333 --corrupt "
                   "kind=occluder,N_o=4,D=4 [--no-alpha] --out SWINGUP_WITH (SWINGUP_WITHOUT)")


def swingup_section(folders: list) -> list[str]:
    """dm-control's swing-up return with the scene occluder, with α and without."""
    from lgssm_ppl.evaluation.episodes import load_episodes
    from lgssm_ppl.mcap_log import REWARD_TOPIC

    if len(folders) != 2:
        return []
    rows = []
    for label, folder in zip(("with α", "without α"), folders):
        eps = load_episodes([Path(folder) / "control"], progress=False)
        returns = [sum(p["reward"] for _, p in ep.topics.get(REWARD_TOPIC, [])) for ep in eps]
        rows.append([label, len(returns), ", ".join(f"{r:.0f}" for r in returns),
                     float(np.median(returns))])
    return (["### Swing-up", "", f"`{SWINGUP_COMMAND}`: dm-control's return (physics steps "
             "within 8 degrees of upright, of 999) of each episode, 4 occluder passes of 4 "
             "frames each; too few episodes for an interval.", ""]
            + table(["controller", "episodes", "returns", "median return"], rows))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", nargs="+", help="bench outputs (a task in a later one replaces it)")
    p.add_argument("--out", default=str(ROOT / "docs" / "results"))
    p.add_argument("--assets", default=str(ROOT / "docs" / "assets"))
    p.add_argument("--control", action="append", default=[], metavar="TASK=DIR",
                   help="the --out of an `lgssm control --experiment --corrupt kind=occluder` run")
    p.add_argument("--swingup", nargs=2, default=[], metavar=("WITH", "WITHOUT"),
                   help="the --out of the swing-up runs with the occluder, with α and without")
    args = p.parse_args(argv)
    results, where, settings, newest = {}, {}, None, 0.0
    for run in map(Path, args.run):
        found = json.loads((run / "results.json").read_text())
        settings = settings or found.pop("settings")
        found.pop("settings", None)
        for task, rows in found.items():
            results[task], where[task] = rows, run
        newest = max(newest, (run / "results.json").stat().st_mtime)
    written = dt.datetime.fromtimestamp(newest, dt.timezone.utc)
    lines = ["# Scene perturbations", "",
             "Perturbations rendered by MuJoCo in each task's own scene "
             "(`--corrupt kind=NAME`, `lgssm_ppl.tasks.scene`), scored with the shipped models "
             "(`recipes/pretrained/pendulum.pt`, `ur10.pt`).", "",
             "!!! info \"How these figures were made\"", f"    `{COMMAND}`", "",
             "    for TASK in pendulum and ur10, then `python docs/scripts/"
             "scene_perturbations_page.py RUN_PENDULUM RUN_UR10 --control pendulum=CONTROL_PENDULUM "
             f"--control ur10=CONTROL_UR10` (the control commands below). CPU: {cpu_model()}; "
             f"commit `{commit()}`; outputs written {written:%Y-%m-%d %H:%M UTC}.", "",
             f"Per task, {settings['episodes']} held-out exploration episodes (seeds from "
             f"{settings['held_out_seed']}) are rendered again with each kind at its default "
             "parameters, every frame perturbed (each its own draw), the clean render logged "
             "beside it. **Detection**: ROC AUC of α (eq. 13, frame by frame) separating the "
             "clean frames from the perturbed ones, over all perturbed frames and over the "
             "*visibly changed* ones: at least 10 % of the system's pixels (MuJoCo's "
             "segmentation of the clean view) changed by at least 16 gray levels (6 %). 95 % "
             "intervals resample episodes. **Prediction**: the paper's setting, 4 initial "
             "frames of which frames 2 and 4 are perturbed, filtered with α (the model's own "
             "robust pipeline: its calibrated novelty plugin, as in `lgssm evaluate`'s skill "
             "section) and without (every frame weighed 1), "
             "predicted over the task's horizon (pendulum 20, UR10 9 steps) with the logged "
             "controls; the error is the state a nearest-frame probe (fitted on "
             f"{settings['probe_episodes']} other clean episodes) reads from each predicted "
             "frame, averaged over the horizon per episode; medians over episodes with "
             "bootstrap 95 % intervals. *Clean* is the prediction from the clean initial "
             "frames without α; α's cost on clean is the clean prediction with α against it.",
             ""]
    for task, rows in results.items():
        strip(where[task], task, list(rows), Path(args.assets) / f"scene_perturbations_{task}.png")
        lines += task_section(task, rows)
    lines += control_section(dict(item.split("=", 1) for item in args.control))
    lines += swingup_section(args.swingup)
    out = Path(args.out) / "scene-perturbations.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines).rstrip() + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
