"""The tables ``lgssm control`` prints: one row per episode with the run's summary lines, and the
experiment's costs and falls with against without alpha per occlusion class."""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from lgssm_ppl.metrics import mean_ci, proportion_ci

__all__ = ["format_table", "format_experiment"]


def _units(rows: Sequence[dict]) -> tuple[str, str]:
    """``(cost unit, distance unit)`` of the rows' positions ``q``: ``m^2`` and ``m`` where they
    share a unit, the units named otherwise."""
    units = list(dict.fromkeys(rows[0]["position_units"])) if rows else []
    if len(units) == 1:
        return f"{units[0]}^2", units[0]
    mixed = "mixed: " + ", ".join(units)
    return mixed, mixed


def format_table(rows: Sequence[dict]) -> str:
    """The per-episode table ``lgssm control`` prints, the units of the task's positions in
    the header."""
    cost_unit, unit = _units(rows)
    lines = [f"{'episode':>7}  {'tracking cost':>13}  {'holding start':>13}  "
             f"{'final |q_g-q|':>13}  {'closest (frame)':>15}  {'converged':>9}  "
             f"{'step ms':>7}  file"]
    for r in rows:
        closest = f"{r['closest_error']:.4f} ({r['closest_step']})"
        lines.append(f"{r['episode']:>7}  {r['cost']:>13.4f}  {r['hold_cost']:>13.4f}  "
                     f"{r['final_error']:>13.4f}  {closest:>15}  {r['converged']:>9.2f}  "
                     f"{r['step_ms']:>7.2f}  {os.path.basename(r['path'])}"
                     + ("  (infeasible start: no controller can recover it)"
                        if r.get("start_recoverable") is False
                        and r.get("control_kind") != "swingup" else ""))
    median = lambda key: np.median([r[key] for r in rows])  # noqa: E731
    lines.append(f"{'median':>7}  {median('cost'):>13.4f}  {median('hold_cost'):>13.4f}  "
                 f"{median('final_error'):>13.4f}  {median('closest_error'):>15.4f}")
    balance = [r for r in rows if "upright_pi6" in r and r.get("control_kind") != "swingup"]
    swingup = [r for r in rows if "return" in r and r.get("control_kind") == "swingup"]
    if swingup:
        returns = np.array([r["return"] for r in swingup])
        # a bootstrap interval: returns are bounded and bimodal (caught or not), and a normal
        # interval over 5 of them reached below 0
        ci = mean_ci(returns.astype(np.float64), method="bootstrap") if len(returns) > 1 else None
        ci = f" [95 % bootstrap CI {ci.low:.1f}, {ci.high:.1f}]" if ci is not None else ""
        label = f" ({swingup[0]['reward_label']})" if swingup[0].get("reward_label") else ""
        within = (f"; {100 * np.mean([r['upright_pi6'] for r in swingup]):.1f} % of frames "
                  f"within pi/6" if "upright_pi6" in swingup[0] else "")
        lines.append(f"swing-up: return{label} mean "
                     f"{returns.mean():.1f}{ci}, median {np.median(returns):.1f}, min "
                     f"{returns.min():.0f}, max {returns.max():.0f} of at most "
                     f"{swingup[0]['return_max']}{within}")
    if balance:
        def share(key):  # % of frames, with a 95 % interval over episodes (bootstrap)
            v = 100 * np.array([r[key] for r in balance], dtype=np.float64)
            if len(v) < 2:
                return f"{v.mean():.1f} %"
            ci = mean_ci(v, method="bootstrap")
            return f"{v.mean():.1f} % [{ci.low:.1f}, {ci.high:.1f}]"

        fell = int(sum(bool(r["fell"]) for r in balance))
        falls = proportion_ci(fell, len(balance))
        lines.append(f"upright: {share('upright_pi6')} of frames within pi/6, "
                     f"{share('upright_8deg')} within 8 deg; frames within 8 deg (dm-control's "
                     f"reward per frame) mean {np.mean([r['reward'] for r in balance]):.1f} of "
                     f"{balance[0]['frames']} frames; "
                     f"{fell} of {len(balance)} episodes fell (|{balance[0]['angle']}| > pi/2; "
                     f"{100 * falls.mean:.0f} %, 95 % CI {100 * falls.low:.0f}-"
                     f"{100 * falls.high:.0f} %)")
        if balance[0].get("lead_in"):
            lines.append(f"after the {balance[0]['lead_in']} free lead-in frames (the controlled "
                         f"ones): "
                         f"{share('controlled_pi6')} within pi/6, {share('controlled_8deg')} "
                         f"within 8 deg")
    judged = [r["start_recoverable"] for r in rows if r.get("start_recoverable") is not None
              and r.get("control_kind") != "swingup"]
    if judged:
        lines.append(f"{len(judged) - sum(judged)} of {len(judged)} starts cannot be recovered by "
                     "any controller (outside the task's recoverable set)")
    lines.append(f"units: tracking cost and holding start in {cost_unit}, distances |q_g-q| in "
                 f"{unit}")
    return "\n".join(lines)


def format_experiment(rows: Sequence[dict]) -> str:
    """Median and mean tracking cost with and without alpha per occlusion class, how often the
    run with alpha beat its paired run without (same trial, class, repeat and seed), and the
    median cost of holding the start (the reference a controller must beat)."""
    lines = [f"{'N_o':>3} {'D':>3} {'runs':>5}  {'median with':>11}  {'median without':>14}  "
             f"{'mean with':>9}  {'mean without':>12}  {'with < without':>14}  "
             f"{'holding start':>13}"]
    for N_o, D in dict.fromkeys((r["N_o"], r["D"]) for r in rows):
        with_, without = ([r["cost"] for r in rows if (r["N_o"], r["D"]) == (N_o, D)
                           and r["use_alpha"] is flag] for flag in (True, False))
        wins = np.mean(np.array(with_) < np.array(without))
        hold = np.median([r["hold_cost"] for r in rows if (r["N_o"], r["D"]) == (N_o, D)])
        lines.append(f"{N_o:>3} {D:>3} {len(with_):>5}  {np.median(with_):>11.4f}  "
                     f"{np.median(without):>14.4f}  {np.mean(with_):>9.4f}  "
                     f"{np.mean(without):>12.4f}  {wins:>14.2f}  {hold:>13.4f}")
    if rows and "fell" in rows[0]:  # balance: falls and time upright, with against without
        lines.append("")
        lines.append(f"{'N_o':>3} {'D':>3}  {'falls with':>10}  {'falls without':>13}  "
                     f"{'within pi/6 with':>16}  {'without':>7}  {'within 8 deg with':>17}  "
                     f"{'without':>7}")
        for N_o, D in dict.fromkeys((r["N_o"], r["D"]) for r in rows):
            sel = {flag: [r for r in rows if (r["N_o"], r["D"]) == (N_o, D)
                          and r["use_alpha"] is flag] for flag in (True, False)}
            falls = {f: sum(bool(r["fell"]) for r in v) for f, v in sel.items()}
            pct = lambda f, k: 100 * np.mean([r[k] for r in sel[f]])  # noqa: E731
            lines.append(f"{N_o:>3} {D:>3}  {falls[True]:>10}  {falls[False]:>13}  "
                         f"{pct(True, 'upright_pi6'):>15.1f}%  {pct(False, 'upright_pi6'):>6.1f}%  "
                         f"{pct(True, 'upright_8deg'):>16.1f}%  {pct(False, 'upright_8deg'):>6.1f}%")
    lines.append(f"units: tracking costs in {_units(rows)[0]}")
    return "\n".join(lines)
