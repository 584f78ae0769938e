"""Model cards: a Markdown page generated from a checkpoint's own metadata.

:func:`model_card` reads only what the file holds (config, training lineage, calibration,
``metrics_eval``) so a card cannot drift from its checkpoint; ``lgssm card CKPT --out FILE``
writes it. Machine-specific entries (absolute data roots, the paths a model was exported or
evaluated from) are left out: they say nothing about the model.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

__all__ = ["model_card", "write_card", "card_for"]

# the baselines lgssm evaluate sets beside the model (lgssm_ppl.evaluation.skill)
_BASELINES = ("black", "mean frame", "last frame", "reconstruction")


def _state_error_words(skill: Mapping[str, Any], task: str) -> tuple[str, str]:
    """``(what, unit)`` of the skill section's state error: as its summary records them, or,
    for a summary that does not, from the registered task's probe declaration."""
    clean = skill.get("clean") if isinstance(skill.get("clean"), Mapping) else {}
    if clean.get("label") and clean.get("unit"):
        return f"{clean['label']} error", str(clean["unit"])
    from lgssm_ppl.plugins import TASKS, UnknownPluginError

    try:
        cls = TASKS.get(task)
    except UnknownPluginError:
        return "state error", "in the task's units"
    if cls.probe is None:
        return "state error", "in the task's units"
    units = {c.name: c.unit for c in cls.coordinates}
    read = [units[n] for n in cls.probe.reads]
    shared = len(set(read)) == 1 and len(set(cls.probe.tolerance)) == 1
    label = cls.probe.label or (cls.probe.reads[0].replace("_", " ") if len(read) == 1
                                else "mean " + ", ".join(cls.probe.reads))
    return f"{label} error", read[0] if shared else "tolerances"


def _f(value: Any, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        # small figures (pixel MSE) keep three significant digits
        return f"{value:.{digits}f}" if abs(value) >= 0.1 or value == 0 else f"{value:.3g}"
    return str(value)


def _pct(value: Any) -> str:
    return "–" if not isinstance(value, (int, float)) else f"{100 * value:.1f} %"


def _date(t: Any) -> str:
    if not isinstance(t, (int, float)):
        return "–"
    return _dt.datetime.fromtimestamp(float(t), _dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def _table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(_f(c) if not isinstance(c, str) else c for c in r) + " |"
            for r in rows]
    return out + [""]


def _data_line(data: Any) -> str:
    """A data fingerprint without its machine path: files, hash and task options."""
    if isinstance(data, str):
        return data
    if not isinstance(data, Mapping):
        return "–"
    parts = []
    if data.get("files") is not None:
        parts.append(f"{data['files']} episode files")
    if data.get("sha256"):
        parts.append(f"SHA-256 `{str(data['sha256'])[:16]}…`")
    if data.get("task_options"):
        opts = ", ".join(f"{k}={v}" for k, v in data["task_options"].items())
        parts.append(f"task options `{opts}`")
    return "; ".join(parts) or "–"


def _steps(horizon: int) -> list[int]:
    return sorted({s for s in (5, 10, horizon) if 1 <= s <= horizon})


def _at(values: Any, steps: Sequence[int]) -> str:
    if not isinstance(values, Sequence) or not values:
        return "–"
    return " / ".join(_f(values[s - 1]) if s <= len(values) else "–" for s in steps)


def _evaluation(ev: Mapping[str, Any], name: str, task: str, model_cfg: Mapping[str, Any],
                step: Any) -> list[str]:
    horizon = int(ev.get("horizon") or 0)
    skill = ev.get("skill") or {}
    steps = _steps(horizon) if horizon else []
    what, unit = _state_error_words(skill, task) if skill else ("state error", "")
    out = ["## Evaluation", ""]
    command = ev.get("command") or (
        f"lgssm evaluate {name} --data VAL --split {ev.get('split', 'all')} --probe-data PROBE")
    out += [f"Recorded in `metrics_eval` by `lgssm export CKPT {name}.pt --eval EVAL_DIR` from "
            f"the output of:", "", "```bash", command, "```", ""]
    settings = [("episodes", ev.get("episodes")), ("frames predicted", horizon or None),
                ("split", ev.get("split")), ("evaluated at step", ev.get("step")),
                ("re-linearisation passes", ev.get("relinearize_passes")),
                ("re-linearisation damping", ev.get("relinearize_damping")),
                ("mirror view", ev.get("mirror")), ("seconds", ev.get("seconds"))]
    for key in ("cpu", "commit", "date"):
        if ev.get(key):
            settings.append((key, ev[key]))
    out += _table(["setting", "value"], [(k, v) for k, v in settings if v is not None])
    notes = []
    if step is not None and ev.get("step") is not None and ev["step"] != step:
        notes.append(f"the evaluation is of step {ev['step']}; the weights are of step {step}")
    for key in ("relinearize_passes", "relinearize_damping"):
        if ev.get(key) is not None and model_cfg.get(key) is not None and ev[key] != model_cfg[key]:
            notes.append(f"the evaluation ran with {key}={ev[key]}; the model's config now "
                         f"has {model_cfg[key]}")
    if "relinearize_passes" not in ev and model_cfg.get("relinearize_passes"):
        notes.append("the evaluation does not record its re-linearisation settings")
    if notes:
        out += ["!!! warning \"The evaluation may not match the weights or settings\"",
                "    " + "; ".join(notes) + f". Re-run the command above and `lgssm export` "
                "to refresh these figures.", ""]
    if steps and skill:
        label = " / ".join(str(s) for s in steps)
        rows = []
        for case, res in skill.items():
            model = (res or {}).get("model") or {}
            rows.append([case, _at(model.get("mean"), steps), _at(model.get("median"), steps),
                         _pct(model.get("within_all")), _f(model.get("blow_ups"))])
        tol = next((r.get("tolerance") for r in skill.values() if isinstance(r, Mapping)), None)
        out += [f"Mean and median {what} ({unit}) of the state read from each predicted frame, "
                f"at steps {label}; share of predicted frames within {_f(tol, 2)} {unit} over "
                f"steps 1-{horizon}; sequences that blow up.", ""]
        out += _table(["frames", f"mean at {label}", f"median at {label}", "within",
                       "blow-ups"], rows)
        clean = skill.get("clean") or {}
        base = [[b, _at((clean.get(b) or {}).get("mean"), steps),
                 _pct((clean.get(b) or {}).get("within_all"))] for b in _BASELINES if b in clean]
        if base:
            out += [f"Baselines on the clean frames (mean {what} at steps {label}):", ""]
            out += _table(["baseline", f"mean at {label}", "within"], base)
    pred = ev.get("prediction") or {}
    rows = [[k, v.get("mse"), v.get("low"), v.get("high")] for k, v in pred.items()
            if isinstance(v, Mapping)]
    if rows:
        out += [f"Pixel MSE of the {horizon}-step prediction (95 % interval):", ""]
        out += _table(["frames", "MSE", "low", "high"], rows)
    if ev.get("auc"):
        out += ["ROC AUC of α per frame, clean frames against each corruption:", ""]
        out += _table(["corruption", "AUROC"], list(ev["auc"].items()))
    return out


def model_card(state: Mapping[str, Any], name: str, size_bytes: int | None = None,
               sha256: str | None = None, shipped: bool = True) -> str:
    """The Markdown card of a checkpoint dict ``state`` (as :func:`~lgssm_ppl.checkpoint.read_checkpoint`
    returns it) named ``name``: a shipped model's name (``shipped``) or a file's stem."""
    cfg = state.get("config") or {}
    model = cfg.get("model") or {}
    data_cfg = cfg.get("data") or {}
    train = cfg.get("train") or {}
    task = data_cfg.get("task", "?")
    command = (f"lgssm card {name} --out docs/models/{name}.md" if shipped
               else f"lgssm card {name}.pt")
    out = [f"# Model card: {name}", "",
           f"Generated from the checkpoint's metadata by `{command}`; every figure below is "
           "read from the file.", ""]
    file_rows = [("file", f"`recipes/pretrained/{name}.pt`" if shipped else f"`{name}.pt`"),
                 ("size", f"{size_bytes / 1e6:.2f} MB" if size_bytes else None),
                 ("SHA-256", f"`{sha256}`" if sha256 else None),
                 ("saved", _date(state.get("saved_at"))),
                 ("exported", _date(state.get("exported_at")) if state.get("exported_at") else None),
                 ("versions", ", ".join(f"{k} {v}" for k, v in (state.get("versions") or {}).items())),
                 ("optimiser state", "included" if state.get("optimizer") else "none (a model to use, not to resume)")]
    out += ["## File", ""] + _table(["field", "value"], [(k, v) for k, v in file_rows if v is not None])
    out += ["## Model", ""]
    model_rows = [("recipe", f"`{cfg.get('name', '?')}`"), ("task", f"`{task}`"),
                  ("image", f"{model.get('channels', 1)} x {model.get('image_size')} x {model.get('image_size')}"),
                  ("latent z, measurement a, control u", f"{model.get('z_dim')}, {model.get('a_dim')}, {model.get('u_dim')}"),
                  ("encoder / decoder", f"`{model.get('encoder')}` / `{model.get('decoder')}`"),
                  ("dynamics", f"`{model.get('dynamics')}`, {model.get('num_bases')} base matrices, GRU {model.get('rnn_hidden')}"),
                  ("guide / likelihood", f"`{model.get('guide')}` / `{model.get('likelihood')}`"),
                  ("novelty", f"`{model.get('novelty')}`"),
                  ("Q, R, Σ1 (initial, learned?)", f"{_f(model.get('Q_init'))} ({_f(model.get('learn_Q'))}), "
                   f"{_f(model.get('R_init'))} ({_f(model.get('learn_R'))}), {_f(model.get('init_cov'))}"),
                  ("re-linearisation", f"{model.get('relinearize_passes')} passes, damping "
                   f"{_f(model.get('relinearize_damping'))}, tolerance {_f(model.get('relinearize_tol'))}")]
    out += _table(["field", "value"], model_rows)
    out += ["## Training", ""]
    lr = f"{train.get('lr')}" + (f" → {train.get('lr_final')} ({train.get('lr_schedule')})"
                                  if train.get("lr_schedule") not in (None, "constant") else "")
    train_rows = [("steps of the last stage", state.get("step")),
                  ("steps in all", state.get("steps_total") or state.get("step")),
                  ("epochs", state.get("epoch")), ("batch", train.get("batch_size")),
                  ("learning rate", lr), ("window (frames)", data_cfg.get("window")),
                  ("mirrored windows", train.get("mirror")),
                  ("data", _data_line(state.get("data")))]
    out += _table(["field", "value"], [(k, v) for k, v in train_rows if v is not None])
    stages = state.get("fine_tuned_from") or []
    if stages:
        out += ["Stages trained before this one (each fine-tuned by `lgssm train RECIPE --init`):", ""]
        out += _table(["stage", "steps", "data"],
                      [(s.get("stage"), s.get("step"), _data_line(s.get("data"))) for s in stages])
    val = (state.get("metrics") or {}).get("val")
    if val:
        out += [f"Validation bound at step {val.get('step')}: −ELBO {_f(val.get('loss'), 1)} nats "
                f"per window (reconstruction {_f(val.get('recon'), 1)}, KL {_f(val.get('kl'), 1)}).", ""]
    cal = state.get("novelty_calibration") or {}
    if cal:
        out += ["## Novelty calibration", "",
                "Thresholds measured on the training frames by `lgssm calibrate` (α = 1 below "
                "them; see [Alpha](../concepts/alpha.md)).", ""]
        cal_rows = [("L̄_train (eq. 13)", cal.get("L_train")), ("frames", cal.get("frames")),
                    ("quantile / recon quantile", f"{cal.get('quantile')} / {cal.get('recon_quantile')}"),
                    ("recon threshold", cal.get("recon")), ("scale threshold", cal.get("scale")),
                    ("innovation threshold (frame 1 / later)",
                     f"{_f(cal.get('innovation_first'))} / {_f(cal.get('innovation'))}")]
        out += _table(["field", "value"], cal_rows)
    ev = state.get("metrics_eval")
    if isinstance(ev, Mapping):
        out += _evaluation(ev, name, task, model, state.get("step"))
    else:
        out += ["## Evaluation", "", f"The file records no evaluation. `lgssm evaluate {name} "
                f"--data VAL --split all --probe-data PROBE --out EVAL_DIR` measures it and "
                f"`lgssm export CKPT {name}.pt --eval EVAL_DIR` stores it.", ""]
    changes = state.get("config_changes") or []
    if changes:
        out += ["## Settings changed after training", ""]
        out += _table(["date", "weights", "change"],
                      [(_date(c.get("at")), c.get("weights", "–"),
                        "`" + json.dumps(c.get("change"), sort_keys=True) + "`") for c in changes])
    return "\n".join(out).rstrip() + "\n"


def card_for(checkpoint: str | os.PathLike) -> str:
    """The card of a checkpoint file or of a shipped model's name (``"pendulum"``)."""
    from lgssm_ppl.checkpoint import (file_sha256, is_pretrained, read_checkpoint,
                                      resolve_checkpoint)

    path = resolve_checkpoint(checkpoint)
    state = read_checkpoint(path)
    return model_card(state, Path(path).stem, path.stat().st_size, file_sha256(path),
                      shipped=is_pretrained(path))


def write_card(checkpoint: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write :func:`card_for` ``checkpoint`` to ``out`` atomically; returns the path."""
    from lgssm_ppl._atomic import atomic_write_text

    return atomic_write_text(Path(out), card_for(checkpoint))
