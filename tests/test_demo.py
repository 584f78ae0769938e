"""The demo in its CI setting produces every file it promises, through the CLI."""
from __future__ import annotations

import json

import pytest

from lgssm_ppl import demo
from lgssm_ppl.cli import main


@pytest.mark.slow
def test_quick_demo_writes_every_promised_file(tmp_path, capsys):
    out = tmp_path / "demo-test"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out / "report.md") in printed and "| ROC AUC of eq.-13 α (per frame), clean vs noise |" in printed
    missing = [f for f in demo.DEMO_FILES if not (out / f).is_file()]
    assert not missing, f"demo did not write {missing}"
    for folder, n in (("episodes", demo.QUICK.train_episodes), ("validation", demo.QUICK.val_episodes),
                      ("corrupted", demo.QUICK.corrupted_episodes)):
        assert len(list((out / folder).glob("*.mcap"))) == n
    report = (out / "report.md").read_text()
    for png in (out / "figures").glob("*.png"):
        assert f"](figures/{png.name})" in report
    result = json.loads((out / "results" / "demo.json").read_text())["data"]
    assert set(result["auc"]) == {"noise", "obstruction", "drop"}
    assert result["train"]["L_train"] > 0 and result["train"]["steps"] >= 1
    # a second run into the same folder refuses to overwrite it
    assert main(["demo", "--quick", "--out", str(out)]) == 2
    assert "already holds a demo run" in capsys.readouterr().err


def test_demo_config_is_the_pendulum_recipe_shrunk():
    from lgssm_ppl.config import load_recipe

    cfg, paper = demo.demo_config(demo.QUICK), load_recipe("pendulum")
    assert (cfg.model.z_dim, cfg.model.a_dim, cfg.model.u_dim) == (paper.model.z_dim, paper.model.a_dim,
                                                                  paper.model.u_dim)
    assert cfg.train.max_time_s == demo.QUICK.train_seconds and cfg.data.episodes == demo.QUICK.train_episodes
    assert cfg.model.image_size == cfg.data.image_size == 32
    # the Gaussian/SSE decoder collapsed to the average frame in the demo; cross-entropy with the
    # KL annealed in, finished before the dynamics network joins, is what learns here
    for settings in (demo.QUICK, demo.FULL):
        t = demo.demo_config(settings).train
        assert demo.demo_config(settings).model.likelihood == "bernoulli"
        assert t.kl_scale(0) < 0.1 and t.kl_scale(t.kl_anneal_steps) == 1.0
        assert 0 < t.kl_anneal_steps <= t.dynamics_warmup_steps < t.max_steps
