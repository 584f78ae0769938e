"""Write the results pages (docs/results/*.md) from the outputs of the commands they name.

Usage::

    python docs/scripts/results_pages.py RUNS [--out docs/results]

``RUNS`` holds one folder per command, named as in :data:`PAGES` (``RUNS/balance`` is the
``--out`` of the balance command, and so on). Each page reads only those outputs (the MCAP logs
and the ``results/*.json`` / ``control/experiment.json`` the commands write) and is stamped
with the command, the CPU (``lscpu``'s model name), the commit and the date of the outputs. A
folder that is missing leaves a page that names the command producing it. Figures the commands
draw are copied beside the pages.
"""
from __future__ import annotations

import argparse
import datetime as dt
import glob
import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Run:
    """One command whose output folder a page reads."""

    folder: str
    command: str
    figures: tuple[str, ...] = ()


EVALUATE = Run("evaluate", "lgssm evaluate pendulum --data VAL --split all --probe-data PROBE "
                           "--out RUNS/evaluate",
               ("figures/skill.png", "figures/prediction_strip.png"))
DEMO = Run("demo", "lgssm demo --out RUNS/demo", ("figures/skill.png", "figures/prediction_strip.png"))
BALANCE = Run("balance", "lgssm control pendulum --task pendulum_balance --episodes 50 "
                         "--steps 100 --out RUNS/balance", ("balance.png", "prediction_strip.png"))
EXPERIMENT = Run("experiment", "lgssm control pendulum --task pendulum --experiment --trials 10 "
                               "--repeats 2 --out RUNS/experiment", ("figures/tracking_costs.png",))
SWINGUP = Run("swingup", "lgssm control pendulum --task pendulum --episodes 10 --steps 333 "
                         "--out RUNS/swingup", ("swingup.png", "prediction_strip.png"))
UR10 = Run("ur10", "lgssm control ur10 --task ur10 --out RUNS/ur10", ("prediction_strip.png",))
UR10_EXPERIMENT = Run("ur10_experiment", "lgssm control ur10 --task ur10 --experiment --repeats 5 "
                                         "--out RUNS/ur10_experiment", ("figures/tracking_costs.png",))
VAL_DATA = ("lgssm collect pendulum --episodes 200 --seed 900000 --frames 32 --option "
            "image_size=32 --out VAL\nlgssm collect pendulum --episodes 256 --seed 910000 --frames 32 "
            "--option image_size=32 --out PROBE")


# ---------------------------------------------------------------------------- stamps


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown CPU"
    name = re.search(r"^Model name:\s*(.+)$", out, flags=re.M)
    cores = re.search(r"^CPU\(s\):\s*(\d+)$", out, flags=re.M)
    return (name.group(1).strip() if name else "unknown CPU") + (
        f", {cores.group(1)} CPUs" if cores else "")


def commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out


def _outputs(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.is_file()]


def _wall_time(runs: Path, run: Run) -> str | None:
    """``real`` of ``time`` in ``RUNS/<folder>.txt``, where the command's log was kept."""
    log = runs / f"{run.folder}.txt"
    if not log.is_file():
        return None
    m = re.search(r"^real\s+(\S+)", log.read_text(errors="replace"), flags=re.M)
    return m.group(1) if m else None


def stamp(runs: Path, run: Run, machine: dict) -> list[str]:
    folder = runs / run.folder
    newest = max(p.stat().st_mtime for p in _outputs(folder))
    date = dt.datetime.fromtimestamp(newest, dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = ["!!! info \"How these figures were made\"",
             f"    `{run.command}`", "",
             f"    CPU: {machine['cpu']}; commit `{machine['commit']}`; outputs written {date}"
             + (f"; wall time {wall}" if (wall := _wall_time(runs, run)) else "") + ".", ""]
    return lines


def missing(run: Run) -> list[str]:
    return ["!!! note \"Not measured yet\"",
            f"    `{run.command}` produces these figures; then "
            "`python docs/scripts/results_pages.py RUNS` writes them here.", ""]


def table(head, rows) -> list[str]:
    def cell(v):
        if isinstance(v, bool) or v is None:
            return {True: "yes", False: "no", None: "–"}[v]
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) >= 0.01 or v == 0 else f"{v:.3g}"
        return str(v)

    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return out + ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows] + [""]


def figures(runs: Path, run: Run, out: Path, page: str) -> list[str]:
    lines = []
    for rel in run.figures:
        src = runs / run.folder / rel
        if src.is_file():
            dst = out / "figures" / f"{page}_{run.folder}_{Path(rel).name}"
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
            lines += [f"![{Path(rel).stem.replace('_', ' ')}](figures/{dst.name})", ""]
    return lines


def section_tables(path: Path) -> list[str]:
    """The tables of a report section (``results/NAME.json``) as the command wrote them."""
    section = json.loads(path.read_text())
    lines = []
    for t in section.get("tables", []):
        lines += [f"**{t.get('caption', '')}**", ""] + table(t["columns"], t["rows"])
    return lines


# ---------------------------------------------------------------------------- control logs


def episodes(folder: Path):
    from lgssm_ppl.mcap_log import read_episode

    return [read_episode(p) for p in sorted(glob.glob(str(folder / "control" / "*.mcap")))]


def _ci(values, pct=True) -> str:
    from lgssm_ppl.metrics import mean_ci

    v = np.asarray(values, dtype=np.float64) * (100 if pct else 1)
    if len(v) < 2:
        return f"{v.mean():.1f}"
    ci = mean_ci(v, method="bootstrap")
    return f"{v.mean():.1f} [{ci.low:.1f}, {ci.high:.1f}]"


def lead_in(metadata: dict) -> int:
    """The free frames before control starts: the episode's ``lead_in`` task option, else the
    task's default for it (0 for a task without one)."""
    import inspect

    from lgssm_ppl.plugins import TASKS

    options = metadata.get("task_options") or {}
    if "lead_in" in options:
        return int(options["lead_in"])
    param = inspect.signature(TASKS.get(metadata["task"]).__init__).parameters.get("lead_in")
    return 0 if param is None else int(param.default)


def balance_rows(eps) -> dict:
    """Per episode: shares of frames with |angle| within pi/6 and 8 degrees (every frame, and
    the controlled ones after the free lead-in), and whether it fell (|angle| > pi/2 after it)."""
    out = {"pi6": [], "deg8": [], "ctl_pi6": [], "ctl_deg8": [], "fell": []}
    for e in eps:
        theta = np.abs(e.states[:, 0])
        ctl = theta[lead_in(e.metadata):]
        out["pi6"].append(float((theta <= np.pi / 6).mean()))
        out["deg8"].append(float((theta <= np.radians(8)).mean()))
        out["ctl_pi6"].append(float((ctl <= np.pi / 6).mean()))
        out["ctl_deg8"].append(float((ctl <= np.radians(8)).mean()))
        out["fell"].append(bool((ctl > np.pi / 2).any()))
    return out


def _returns(eps) -> np.ndarray:
    return np.array([sum(p["reward"] for _, p in e.topics.get("/reward", [])) for e in eps])


def _catch(catch) -> str:
    if not isinstance(catch, dict) or not catch.get("enabled", True):
        return "off" if not catch or isinstance(catch, dict) else str(catch)
    return (f"on (enters below {catch.get('enter')}, leaves above {catch.get('leave')}, "
            f"filter window {catch.get('filter_window')})")


def _model_line(eps) -> str:
    """The model and the controller settings the first episode's metadata records (the
    controller's config under ``control``, or its settings at the top level)."""
    m = eps[0].metadata
    c = m.get("control") or m
    mirror = (c.get("views") or {}).get("mirror") if "views" in c else c.get("mirror")
    name = Path(str(m.get("checkpoint", "?"))).stem
    return (f"Model `{name}` (SHA-256 `{str(m.get('checkpoint_sha256', ''))[:12]}…`), task "
            f"`{m.get('task')}`, {len(eps)} episodes of {len(eps[0].states)} frames; novelty "
            f"`{m.get('novelty')}`, cost `{c.get('cost')}`, mirror view "
            f"{'on' if mirror else 'off'}, filter window "
            f"{c.get('filter_window') or 'every frame'}, catch {_catch(c.get('catch'))}.")


def experiment_rows(folder: Path) -> list[dict]:
    return json.loads((folder / "control" / "experiment.json").read_text())["rows"]


def experiment_table(rows: list[dict]) -> list[str]:
    """Per occlusion class: tracking cost (and, for balance, falls) with and without alpha."""
    out = []
    for cls in dict.fromkeys((r["N_o"], r["D"]) for r in rows):
        sel = {f: [r for r in rows if (r["N_o"], r["D"]) == cls and r["use_alpha"] is f]
               for f in (True, False)}
        paired = {(r["trial"], r["repeat"]): r["cost"] for r in sel[False]}
        wins = [r["cost"] < paired[(r["trial"], r["repeat"])] for r in sel[True]
                if (r["trial"], r["repeat"]) in paired]
        row = [f"{cls[0]}, {cls[1]}", len(sel[True]),
               float(np.median([r["cost"] for r in sel[True]])),
               float(np.median([r["cost"] for r in sel[False]])),
               f"{100 * np.mean(wins):.0f} %" if wins else "–"]
        if "fell" in rows[0]:
            row += [sum(bool(r["fell"]) for r in sel[True]), sum(bool(r["fell"]) for r in sel[False])]
        out.append(row)
    head = ["N_o, D", "runs", "median cost with α", "median cost without α", "with α lower (paired)"]
    if rows and "fell" in rows[0]:
        head += ["falls with α", "falls without α"]
    return table(head, out)


# ---------------------------------------------------------------------------- pages


def page_balance(runs: Path, out: Path, machine: dict) -> list[str]:
    lines = ["# Balance", "",
             "The shipped pendulum model balances the pole upright from pixels (task "
             "`pendulum_balance`: random starts inside the set a bounded torque can recover, a "
             "few free frames before control starts). The controller sees only 32x32 frames; the "
             "ground-truth angle is read from the logs to score it.", ""]
    folder = runs / BALANCE.folder
    if (folder / "control").is_dir() and (eps := episodes(folder)):
        r = balance_rows(eps)
        from lgssm_ppl.metrics import proportion_ci

        falls = proportion_ci(int(sum(r["fell"])), len(r["fell"]))
        lines += stamp(runs, BALANCE, machine) + [_model_line(eps), ""]
        lines += table(["measure", "value (mean over episodes, 95 % bootstrap CI)"], [
            ["frames with abs(angle) within π/6 (%)", _ci(r["pi6"])],
            ["frames within 8° (%)", _ci(r["deg8"])],
            ["controlled frames (after the lead-in) within π/6 (%)", _ci(r["ctl_pi6"])],
            ["controlled frames within 8° (%)", _ci(r["ctl_deg8"])],
            ["episodes that fell (abs(angle) > π/2)",
             f"{int(sum(r['fell']))} of {len(r['fell'])} (95 % CI {100 * falls.low:.0f}-"
             f"{100 * falls.high:.0f} %)"]])
        lines += figures(runs, BALANCE, out, "balance")
    else:
        lines += missing(BALANCE)
    lines += ["## Under occlusions", "",
              "The occlusion experiment of section IV-B on the balance task: every start × "
              "occlusion class × repeat, with and without α under the same seed (so the same "
              "rectangles on the same frames).", ""]
    folder = runs / EXPERIMENT.folder
    if (folder / "control" / "experiment.json").is_file():
        lines += stamp(runs, EXPERIMENT, machine) + experiment_table(experiment_rows(folder))
        lines += figures(runs, EXPERIMENT, out, "balance")
    else:
        lines += missing(EXPERIMENT)
    return lines


def page_swingup(runs: Path, out: Path, machine: dict) -> list[str]:
    lines = ["# Swing-up", "",
             "From dm-control's swing-up starts (the pole at rest at a uniformly drawn angle) the "
             "controller pumps energy in with a torque too weak to lift the pole directly, and "
             "the catch hands over to the balancing planner near upright. The score is "
             "dm-control's return: the physics steps (3 per control step) with the pole within 8° "
             "of upright.", ""]
    folder = runs / SWINGUP.folder
    if (folder / "control").is_dir() and (eps := episodes(folder)):
        ret = _returns(eps)
        r = balance_rows(eps)
        lines += stamp(runs, SWINGUP, machine) + [_model_line(eps), ""]
        from lgssm_ppl.plugins import TASKS

        physics = (len(eps[0].states) - 1) * int(getattr(TASKS.get(eps[0].metadata["task"]),
                                                          "substeps", 1))
        lines += table(["measure", "value"], [
            [f"return of {physics} physics steps, mean [95 % bootstrap CI]", _ci(ret, pct=False)],
            ["return, median / min / max", f"{np.median(ret):.1f} / {ret.min():.0f} / {ret.max():.0f}"],
            ["frames within π/6 (%)", _ci(r["pi6"])]])
        lines += table(["episode", "seed", "return"],
                       [[i, e.metadata.get("seed"), f"{v:.0f}"] for i, (e, v) in enumerate(zip(eps, ret))])
        lines += figures(runs, SWINGUP, out, "swingup")
    else:
        lines += missing(SWINGUP)
    return lines


def page_ur10(runs: Path, out: Path, machine: dict) -> list[str]:
    from lgssm_ppl.evaluation.control import tracking_cost_from_log

    lines = ["# UR10 control", "",
             "The shipped UR10 model drives joints 2 and 3 of the simulated arm from six start "
             "configurations to the goal image, 24 steps of 0.5 s, from 64x64 frames. The "
             "tracking cost is the summed squared joint error over the logged frames.", ""]
    folder = runs / UR10.folder
    if (folder / "control").is_dir() and (eps := episodes(folder)):
        from lgssm_ppl.metrics import cost_spec, tracking_cost
        from lgssm_ppl.tasks.base import logged_coordinates

        rows = []
        for i, e in enumerate(eps):
            goal = np.asarray(e.metadata["goal_state"], dtype=np.float64)
            dims, periodic = cost_spec([c.to_dict() for c in logged_coordinates(e.metadata)])
            hold = np.repeat(e.states[:1], len(e.states), axis=0)
            rows.append([i, tracking_cost_from_log(e), float(tracking_cost(hold, goal, dims, periodic)),
                         float(np.sqrt(tracking_cost(e.states[-1:], goal, dims, periodic)))])
        lines += stamp(runs, UR10, machine) + [_model_line(eps), ""]
        lines += table(["episode", "tracking cost", "holding the start", "final distance to the goal (rad)"],
                       rows)
        lines += [f"Median tracking cost {np.median([r[1] for r in rows]):.3f}, against "
                  f"{np.median([r[2] for r in rows]):.3f} for holding the start.", ""]
        lines += figures(runs, UR10, out, "ur10")
    else:
        lines += missing(UR10)
    lines += ["## Under occlusions", ""]
    folder = runs / UR10_EXPERIMENT.folder
    if (folder / "control" / "experiment.json").is_file():
        lines += stamp(runs, UR10_EXPERIMENT, machine) + experiment_table(experiment_rows(folder))
        lines += figures(runs, UR10_EXPERIMENT, out, "ur10")
    else:
        lines += missing(UR10_EXPERIMENT)
    return lines


def _json_page(runs: Path, out: Path, machine: dict, run: Run, sections: tuple[str, ...],
               page: str) -> list[str]:
    results = runs / run.folder / "results"
    found = [results / f"{name}.json" for name in sections if (results / f"{name}.json").is_file()]
    if not found:
        return missing(run)
    lines = stamp(runs, run, machine)
    for path in found:
        lines += section_tables(path)
    return lines + figures(runs, run, out, page)


def page_prediction(runs: Path, out: Path, machine: dict) -> list[str]:
    lines = ["# Prediction", "",
             "The shipped pendulum model filters 4 frames and predicts the next 20 open loop "
             "under the logged controls; each predicted frame's angle is read back by a "
             "nearest-neighbour state probe fitted on other episodes, and set beside four "
             "baselines (an all-black frame, the mean training frame, the last observed frame "
             "held, and the model's own reconstruction of the true frame). The corrupted rows "
             "start from frames 2 (noise) and 4 (obstruction) corrupted.", "",
             "The held-out and probe episodes:", "", "```bash", VAL_DATA, "```", ""]
    lines += _json_page(runs, out, machine, EVALUATE, ("evaluate", "skill"), "prediction")
    lines += ["## The demo", "",
              "`lgssm demo` trains a small model from scratch and runs the same experiments on "
              "48 held-out episodes.", ""]
    return lines + _json_page(runs, out, machine, DEMO, ("demo", "skill"), "prediction")


def page_novelty(runs: Path, out: Path, machine: dict) -> list[str]:
    lines = ["# Novelty", "",
             "How well α separates corrupted frames from clean ones: the ROC AUC of each NOVELTY "
             "plugin per corruption kind, counted on the frames each corruption changes, on the "
             "held-out episodes of the [prediction page](prediction.md).", ""]
    alpha_hist = ("figures/alpha_hist.png",)
    lines += _json_page(runs, out, machine, replace(EVALUATE, figures=alpha_hist),
                        ("robustness", "ood"), "novelty")
    lines += ["## The demo", ""]
    return lines + _json_page(runs, out, machine, replace(DEMO, figures=alpha_hist), ("ood",),
                              "novelty")


PAGES = {"prediction": page_prediction, "novelty": page_novelty, "balance": page_balance,
         "swingup": page_swingup, "ur10": page_ur10}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="folder holding one output folder per command")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    parser.add_argument("--cpu", default=None, help="CPU to stamp (default: lscpu's model name)")
    parser.add_argument("--commit", default=None, help="commit to stamp (default: HEAD)")
    args = parser.parse_args(argv)
    if not args.runs.is_dir():
        parser.error(f"{args.runs} is not a folder; pass the folder holding the run folders")
    machine = {"cpu": args.cpu or cpu_model(), "commit": args.commit or commit()}
    args.out.mkdir(parents=True, exist_ok=True)
    fig = args.out / "figures"
    if fig.is_dir():
        shutil.rmtree(fig)
    for name, build in PAGES.items():
        text = "\n".join(build(args.runs, args.out, machine)).rstrip() + "\n"
        (args.out / f"{name}.md").write_text(text, encoding="utf-8")
        print(f"wrote {args.out / (name + '.md')}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
