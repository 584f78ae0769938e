"""Tests for lgssm_ppl.evaluation.replay on a tiny trained pendulum model and real collection/control logs."""
from __future__ import annotations

import json

import numpy as np
import pytest

from lgssm_ppl.evaluation import replay as rp
from lgssm_ppl.cli import main
from lgssm_ppl.mcap_log import read_episode

SIZE = 16  # the tiny_run fixture's frames (tests/conftest.py)
# an obstruction covering a large part of the 16-px frame, so α must notice it
BIG_OBSTRUCTION = dict(min_side=6, max_side=10, max_offset=6)


@pytest.fixture(scope="module")
def run(tmp_path_factory, tiny_run):
    from lgssm_ppl.control.runner import RunSpec, run_control
    from lgssm_ppl.rollout import collect
    from lgssm_ppl.tasks.corruptions import Corruption

    root = tmp_path_factory.mktemp("tiny")
    ckpt = tiny_run(root)
    corrupt = Corruption(kind="obstruction", N_o=2, D=2, first=1, **BIG_OBSTRUCTION)
    collect("pendulum", 3, root / "corrupted", seed=900, n_frames=12, corruption=corrupt,
            task_options={"image_size": SIZE}, progress=False)
    rows = run_control(RunSpec(ckpt, "pendulum", root / "ctl", episodes=1, steps=6, seed=5,
                               corruption=Corruption(kind="obstruction", N_o=1, D=2, first=1,
                                                     **BIG_OBSTRUCTION),
                               use_alpha=True, progress=False))
    return {"root": root, "ckpt": ckpt, "control_rows": rows}


def test_replay_collection_logs_with_and_without_alpha(run):
    with_a = rp.replay([run["root"] / "corrupted"], run["ckpt"], use_alpha=True, progress=False)
    without = rp.replay([run["root"] / "corrupted"], run["ckpt"], use_alpha=False, progress=False)
    assert with_a["summary"]["episodes"] == 3 and with_a["summary"]["frames"] == 36
    assert with_a["summary"]["corrupted_frames"] == 12  # 2 occurrences x 2 frames x 3 episodes
    # obstructions reconstruct badly: α is lower on them, and α separates them from clean frames
    assert with_a["summary"]["alpha_corrupted"] < with_a["summary"]["alpha_clean"]
    assert with_a["auc"]["obstruction"] > 0.9
    # the encoder and α do not depend on the filter; the filter does
    assert with_a["summary"]["recon_mse"] == pytest.approx(without["summary"]["recon_mse"])
    assert with_a["summary"]["filtered_mse"] != pytest.approx(without["summary"]["filtered_mse"], rel=1e-6)
    for m in with_a["episodes"]:
        assert m["tracking_cost"] is None and m["latent_logged_maxdiff"] is None
        labels = read_episode(m["path"]).topics["/camera/corruption"]
        assert [k != "none" for k in m["kinds"]] == [p["kind"] != "none" for _, p in labels]


def test_replay_control_log_agrees_with_the_controller(run):
    from lgssm_ppl.metrics import cost_spec

    (row,) = run["control_rows"]
    ep = read_episode(row["path"])
    res = rp.replay([row["path"]], run["ckpt"], use_alpha=True, progress=False)
    (m,) = res["episodes"]
    assert m["same_checkpoint"] is True
    # tracking cost from the logged ground truth: the controller's own number, and by hand
    assert m["tracking_cost"] == pytest.approx(row["cost"], rel=1e-9)
    dims, periodic = cost_spec(ep.metadata["state_coordinates"])
    err = np.asarray(ep.metadata["goal_state"])[dims] - ep.states[:, dims]
    err[:, [dims.index(i) for i in periodic]] = (err[:, [dims.index(i) for i in periodic]] + np.pi) % (2 * np.pi) - np.pi
    assert m["tracking_cost"] == pytest.approx(float(np.square(err).sum()), rel=1e-9)
    # the replayed α and filtered latents reproduce what the controller logged online
    assert m["alpha_logged_maxdiff"] < 1e-4
    assert m["latent_logged_maxdiff"] < 1e-3


def test_replay_cli_writes_a_report_section(run, capsys):
    out = run["root"] / "results" / "replay.json"
    assert main(["replay", str(run["root"] / "corrupted"), "--ckpt", str(run["ckpt"])]) == 0
    printed = capsys.readouterr().out
    assert "AUC of α, clean vs obstruction" in printed and str(out) in printed
    section = json.loads(out.read_text())
    assert section["data"]["use_alpha"] is True and len(section["tables"][0]["rows"]) == 4
    assert main(["replay", str(run["root"] / "corrupted"), "--ckpt", str(run["ckpt"]), "--no-alpha",
                 "--out", str(run["root"] / "elsewhere.json")]) == 0
    assert json.loads((run["root"] / "elsewhere.json").read_text())["data"]["use_alpha"] is False


def test_replay_rejects_mismatched_inputs(run, tmp_path, capsys):
    from lgssm_ppl.rollout import collect

    collect("pendulum", 1, tmp_path / "big", seed=1, n_frames=4, task_options={"image_size": 24}, progress=False)
    assert main(["replay", str(tmp_path / "big"), "--ckpt", str(run["ckpt"])]) == 2
    assert "expects 16x16" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "nothing"), "--ckpt", str(run["ckpt"])]) == 2
    assert "no episode log or folder" in capsys.readouterr().err
    with pytest.raises(ValueError, match=".json"):
        rp.write_replay_section({"summary": {}, "use_alpha": True}, tmp_path / "x.txt")
