"""A task from its own package, through every command, with no change to the library.

``examples/task_slider`` is a distribution of its own (``lgssm-example-task``) that registers
the ``slider`` task through the ``lgssm_ppl.tasks`` entry point; it is installed as a user
installs a plugin (``pip install --no-deps -e examples/task_slider``). Its state is a block's
position (m) and velocity (m/s). The test collects its episodes, trains the smoke recipe on
them, calibrates, evaluates, controls and replays, and checks that the numbers agree with an
independent reading of the logs and that every table speaks in the slider's own units, never
in the pendulum's radians. Sizes are tiny (16 px frames, a few episodes and steps): the
commands are exercised, the model learns little.
"""
from __future__ import annotations

import json
import re
from importlib import metadata

import numpy as np
import pytest

from lgssm_ppl.cli import main
from lgssm_ppl.mcap_log import read_episode
from lgssm_ppl.plugins import TASKS

SIZE, FRAMES = 16, 12
RADIANS = re.compile(r"\brad\b")


@pytest.fixture(scope="module")
def slider():
    """The installed plugin's task class, found through its entry point."""
    points = [e for e in metadata.entry_points(group="lgssm_ppl.tasks") if e.name == "slider"]
    if not points:
        pytest.fail("the example task plugin is not installed: pip install --no-deps -e "
                    "examples/task_slider (it registers 'slider' under lgssm_ppl.tasks)")
    TASKS.refresh()
    cls = TASKS.get("slider")
    assert cls.__module__ == "lgssm_example_task"
    return cls


@pytest.fixture(scope="module")
def run(slider, tmp_path_factory):
    """Collect, train, calibrate: the checkpoint and the folders every later command reads."""
    root = tmp_path_factory.mktemp("slider")
    data, held, out = root / "episodes", root / "held", root / "run"
    for folder, episodes, seed in ((data, 6, 0), (held, 3, 100)):
        assert main(["collect", "slider", "--episodes", str(episodes), "--frames", str(FRAMES),
                     "--seed", str(seed), "--option", f"image_size={SIZE}",
                     "--out", str(folder)]) == 0
    assert main(["train", "smoke", "--data", str(data), "--out", str(out), "--no-progress",
                 f"model.image_size={SIZE}", "model.encoder=mlp", "model.decoder=mlp",
                 "data.task=slider", f"data.image_size={SIZE}", f"data.frames={FRAMES}",
                 "train.max_steps=4", "train.eval_every=2", "train.checkpoint_every=2",
                 "train.dynamics_warmup_steps=2", "train.kl_anneal_steps=2"]) == 0
    ckpt = out / "checkpoint.pt"
    assert main(["calibrate", str(ckpt), "--no-progress"]) == 0
    return {"root": root, "data": data, "held": held, "ckpt": ckpt}


def test_collected_episodes_record_the_slider_and_its_units(run):
    ep = read_episode(sorted(run["data"].glob("*.mcap"))[0])
    assert ep.metadata["task"] == "slider" and ep.images.shape == (FRAMES, SIZE, SIZE)
    assert [(c["name"], c["unit"]) for c in ep.metadata["state_coordinates"]] == [
        ("position", "m"), ("velocity", "m/s")]


def test_evaluate_scores_the_position_in_metres(run, capsys):
    out = run["root"] / "evaluate"
    capsys.readouterr()
    assert main(["evaluate", str(run["ckpt"]), "--data", str(run["held"]), "--split", "all",
                 "--probe-data", str(run["data"]), "--horizon", "4", "--no-latent",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "position error at step 4 (m), clean, model: mean" in printed
    assert "predicted frames within 0.02 m" in printed
    skill = json.loads((out / "results" / "skill.json").read_text())
    assert skill["data"]["clean"]["unit"] == "m" and skill["data"]["clean"]["tolerance"] == 0.02
    assert skill["tables"][0]["caption"].startswith("State error (m)")
    report = (out / "report.md").read_text()
    assert "(m)" in report and not RADIANS.search(report), \
        "an evaluation of the slider speaks of radians"
    assert (out / "figures" / "skill.png").stat().st_size > 0


def test_control_and_replay_report_the_slider_in_its_own_units(run, slider, capsys):
    out = run["root"] / "control"
    capsys.readouterr()
    assert main(["control", str(run["ckpt"]), "--task", "slider", "--episodes", "1",
                 "--steps", "3", "planner.horizon=3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "units: tracking cost and holding start in m^2, distances |q_g-q| in m" in printed
    assert not RADIANS.search(printed) and "upright" not in printed
    log = out / "control" / "episode_00000.mcap"
    ep = read_episode(log)
    # the tracking cost by hand: the position is the only entry of q (the velocity is a rate)
    goal = np.asarray(ep.metadata["goal_state"])
    cost = float(np.sum((goal[0] - ep.states[:, 0]) ** 2))
    assert f"{cost:.4f}" in printed
    assert main(["replay", str(out / "control"), "--ckpt", str(run["ckpt"]),
                 "--out", str(run["root"] / "replay.json")]) == 0
    replayed = json.loads((run["root"] / "replay.json").read_text())
    (row,) = replayed["data"]["episodes"]
    assert row["tracking_cost"] == pytest.approx(cost, rel=1e-9)
    assert not RADIANS.search(capsys.readouterr().out)
