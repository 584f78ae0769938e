"""Checkpoints by path or by the name of a shipped pretrained model."""
from pathlib import Path

import pytest

from lgssm_ppl.checkpoint import is_pretrained, pretrained_dir, pretrained_names, resolve_checkpoint


def test_unknown_name_lists_the_shipped_models():
    with pytest.raises(FileNotFoundError, match="no pretrained model of that name ships") as err:
        resolve_checkpoint("no_such_model")
    for name in pretrained_names():
        assert name in str(err.value)


def test_a_folder_is_not_a_checkpoint_and_the_hint_names_the_file(tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="did you mean .*checkpoint.pt"):
        resolve_checkpoint(tmp_path)


def test_an_existing_path_wins_over_a_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pendulum").write_bytes(b"x")  # a file called like a shipped model
    assert resolve_checkpoint("pendulum").resolve() == (tmp_path / "pendulum").resolve()
    assert not is_pretrained(tmp_path / "pendulum")


def test_shipped_models_resolve_by_name_and_are_marked_pretrained():
    for name in pretrained_names():
        path = resolve_checkpoint(name)
        assert path == pretrained_dir() / f"{name}.pt" and is_pretrained(path)


def test_calibrate_refuses_to_rewrite_a_shipped_model(capsys):
    from lgssm_ppl.cli import main

    before = (pretrained_dir() / "pendulum.pt").read_bytes()
    for ref in ("pendulum", str(pretrained_dir() / "pendulum.pt")):
        assert main(["calibrate", ref, "--no-progress"]) == 2
        assert "is a shipped model" in capsys.readouterr().err
    assert (pretrained_dir() / "pendulum.pt").read_bytes() == before


def test_export_drops_the_optimiser_and_keeps_what_a_user_needs(tiny_run, tmp_path):
    import torch

    from lgssm_ppl.checkpoint import export_checkpoint, load_checkpoint

    src = tiny_run(tmp_path / "run")
    dst = export_checkpoint(src, tmp_path / "shipped.pt", skill={"note": "measured"})
    raw = torch.load(dst, weights_only=True)
    assert raw["optimizer"] is None and raw["rng"] is None and raw["skill"] == {"note": "measured"}
    (m_src, meta_src), (m_dst, meta_dst) = load_checkpoint(src), load_checkpoint(dst)
    for (k, a), (_, b) in zip(m_src.state_dict().items(), m_dst.state_dict().items()):
        assert torch.equal(a, b), k
    assert meta_dst["L_train"] == meta_src["L_train"]
    assert m_dst.novelty_calibration == m_src.novelty_calibration
    assert dst.stat().st_size < Path(src).stat().st_size  # the Adam moments are gone


def test_export_refuses_an_uncalibrated_checkpoint(tiny_run, tmp_path):
    import torch

    from lgssm_ppl.checkpoint import export_checkpoint

    src = tiny_run(tmp_path / "run")
    state = torch.load(src, weights_only=True)
    state["L_train"] = None
    torch.save(state, tmp_path / "raw.pt")
    with pytest.raises(ValueError, match="lgssm calibrate"):
        export_checkpoint(tmp_path / "raw.pt", tmp_path / "x.pt")


def test_the_shipped_pendulum_model_predicts_the_angle(tmp_path):
    """The shipped model, loaded by name with weights_only, predicts fresh episodes (seeds it
    never saw) far better than holding the last frame: a broken or stale artifact fails."""
    import numpy as np

    from lgssm_ppl import load_checkpoint
    from lgssm_ppl.evaluation.episodes import load_episodes
    from lgssm_ppl.evaluation.skill import SkillConfig, StateProbe, run_skill
    from lgssm_ppl.rollout import collect
    from lgssm_ppl.tasks.pendulum import PendulumTask

    model, meta = load_checkpoint("pendulum")
    assert meta.get("steps_total", meta["step"]) >= 20_000 and meta["L_train"] > 0
    assert model.novelty_calibration.innovation
    # its robust pipeline: the damped re-linearisation run to convergence, a config edit that
    # left the weights unchanged and is recorded in the checkpoint's config_changes
    c = model.config
    assert (c.relinearize_passes, c.relinearize_damping, c.relinearize_tol) == (20, 0.5, 1e-3)
    assert meta["config_changes"][-1]["weights"] == "unchanged"
    size = model.config.image_size
    task = PendulumTask(image_size=size)
    try:  # the probe's bank: one frame per degree, rendered directly
        angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
        frames = []
        for a in angles:
            task.reset(state=np.array([a, 0.0]))
            frames.append(task.render())
    finally:
        task.close()
    probe = StateProbe(np.stack(frames), np.stack([angles, np.zeros_like(angles)], 1), "pendulum")
    collect("pendulum", 12, tmp_path, seed=7_000_000, n_frames=24, task_options={"image_size": size},
            progress=False)
    eps = load_episodes([tmp_path], progress=False)
    s = run_skill(model, eps, probe, np.stack(frames).mean(0) / 255.0,
                  SkillConfig(n_init=4, horizon=20, n_boot=200)).summary()
    assert s["model"]["median"][9] < 0.3 and s["model"]["mean"][9] < 0.5 * s["last frame"]["mean"][9]


def test_control_takes_a_shipped_model_by_name_and_reports_balance(tmp_path):
    """run_control resolves a pretrained name; pendulum_balance plans first after its free
    lead-in frames and its rows carry the balance measures."""
    import numpy as np

    from lgssm_ppl.control.runner import RunSpec, run_control
    from lgssm_ppl.mcap_log import read_episode

    rows = run_control(RunSpec("pendulum", "pendulum_balance", tmp_path, episodes=1, steps=6,
                               progress=False))
    row = rows[0]
    assert {"upright_pi6", "upright_8deg", "reward", "fell", "start_recoverable"} <= row.keys()
    assert row["start_recoverable"] is True and 0.0 <= row["upright_8deg"] <= row["upright_pi6"] <= 1.0
    ep = read_episode(row["path"])
    assert ep.metadata["control"]["history"] == 4
    theta = np.abs(ep.states[:, 0])  # the controlled shares leave the 3 free lead-in frames out
    assert row["lead_in"] == 3 and row["upright_pi6"] == np.mean(theta <= np.pi / 6)
    assert row["controlled_pi6"] == np.mean(theta[3:] <= np.pi / 6)
    assert row["controlled_8deg"] == np.mean(theta[3:] <= np.radians(8.0))
    assert row["plans"] == 3  # frames 3..5 plan; 0..2 are the lead-in at zero torque
    np.testing.assert_array_equal(ep.actions[:3], 0.0)
    assert (tmp_path / "balance.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_export_command_ships_a_checkpoint_with_its_evaluation(tiny_run, tmp_path, capsys):
    import json

    import torch

    from lgssm_ppl.cli import main

    from lgssm_ppl.checkpoint import file_sha256

    src = tiny_run(tmp_path / "run")
    sha = file_sha256(src)
    results = tmp_path / "eval" / "results"
    results.mkdir(parents=True)
    (results / "skill.json").write_text(json.dumps({"data": {"clean": {"model": {"mean": [0.1]}}}}))

    def evaluated(digest):
        (results / "evaluate.json").write_text(json.dumps(
            {"data": {"auc": {"drop": 0.9}, "skill": "x", "checkpoint_sha256": digest}}))

    evaluated("0" * 64)  # the results of another file
    assert main(["export", str(src), str(tmp_path / "m.pt"), "--eval", str(tmp_path / "eval")]) == 2
    assert "its results are of" in capsys.readouterr().err and not (tmp_path / "m.pt").exists()
    evaluated(sha)
    assert main(["export", str(src), str(tmp_path / "m.pt"), "--eval", str(tmp_path / "eval")]) == 0
    assert "no optimiser state" in capsys.readouterr().out
    raw = torch.load(tmp_path / "m.pt", weights_only=True)
    assert raw["optimizer"] is None
    assert raw["metrics_eval"] == {"skill": {"clean": {"model": {"mean": [0.1]}}},
                                   "auc": {"drop": 0.9}, "checkpoint_sha256": sha}
    assert main(["export", str(src), str(tmp_path / "n.pt"), "--eval", str(tmp_path)]) == 2
    assert "run `lgssm evaluate" in capsys.readouterr().err


def test_the_shipped_ur10_model_predicts_the_joints(tmp_path):
    """The shipped UR10 model, loaded by name, predicts the joint angles of fresh episodes over
    the 9-step MPC horizon far better than holding the last frame."""
    import numpy as np

    from lgssm_ppl import load_checkpoint
    from lgssm_ppl.evaluation.episodes import load_episodes
    from lgssm_ppl.evaluation.skill import SkillConfig, fit_probe, run_skill
    from lgssm_ppl.rollout import collect

    model, meta = load_checkpoint("ur10")
    assert meta["L_train"] > 0 and model.novelty_calibration.innovation
    assert model.config.image_size == 64 and meta.get("optimizer") is None
    collect("ur10", 24, tmp_path / "probe", seed=8_000_000, progress=False)
    collect("ur10", 8, tmp_path / "val", seed=8_100_000, progress=False)
    probe, mean_frame = fit_probe(load_episodes([tmp_path / "probe"], progress=False), "ur10")
    eps = load_episodes([tmp_path / "val"], progress=False)
    s = run_skill(model, eps, probe, mean_frame, SkillConfig(n_init=4, horizon=9, n_boot=200)).summary()
    # a 24-episode probe reads the true frames to ~0.03 rad; the model's error stays near it
    assert s["model"]["mean"][8] < 0.1 and s["model"]["mean"][8] < 0.4 * s["last frame"]["mean"][8]


def test_swingup_with_the_shipped_model_reports_dm_controls_return(tmp_path):
    """The pendulum swing-up through run_control: its return is what dm-control's own
    environment gives for the logged torques from the logged start, and swingup.png is drawn."""
    import numpy as np
    from dm_control import suite

    from lgssm_ppl.control.config import control_recipe
    from lgssm_ppl.control.runner import RunSpec, run_control
    from lgssm_ppl.mcap_log import read_episode

    settings = control_recipe("pendulum_swingup").override(
        ["planner.horizon=12", "planner.switch_periods=8"])
    rows = run_control(RunSpec("pendulum", "pendulum_swingup", tmp_path, episodes=1, steps=5,
                               seed=3, progress=False), settings)
    (row,) = rows
    assert row["control_kind"] == "swingup" and row["return_max"] == 15
    ep = read_episode(row["path"])
    assert ep.metadata["control"]["cost"] == "image"
    env = suite.load("pendulum", "swingup")
    env.reset()
    with env.physics.reset_context():
        env.physics.named.data.qpos["hinge"] = ep.states[0, 0]
        env.physics.named.data.qvel["hinge"] = ep.states[0, 1]
    assert ep.states[0, 1] == 0.0  # dm-control's start: at rest
    expected = 0.0
    for k, u in enumerate(ep.actions):
        expected += sum(env.step(u).reward for _ in range(3))
        # the same physics: the logged trajectory comes back
        np.testing.assert_allclose(env.physics.named.data.qvel["hinge"][0], ep.states[k + 1, 1],
                                   atol=1e-9)
    assert row["return"] == expected
    assert (tmp_path / "swingup.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_control_cli_runs_the_pendulum_task_as_the_swing_up(tmp_path, capsys):
    """`lgssm control pendulum --task pendulum` (the swing-up of the pendulum task) runs
    pendulum_swingup, says so, and prints the return line."""
    from lgssm_ppl.cli import main as cli_main
    from lgssm_ppl.mcap_log import read_episode

    assert cli_main(["control", "pendulum", "--task", "pendulum", "--episodes", "1", "--steps",
                     "3", "planner.horizon=6", "--out", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "--task pendulum runs task pendulum_swingup (task pendulum's control_task)" in err
    assert "swing-up: return (dm-control's reward" in out and "of at most 9;" in out
    ep = read_episode(tmp_path / "control" / "episode_00000.mcap")
    assert ep.metadata["task"] == "pendulum_swingup" and ep.metadata["control"]["cost"] == "image"
    assert len(ep.topics["/reward"]) == 3


def test_the_shipped_2nm_pendulum_model_runs_only_at_its_torque_limit(tmp_path, capsys):
    """`pendulum_2nm` (fine-tuned on data collected at torque_limit=2) records that limit,
    controls the task at it by name, and refuses dm-control's 1 N m with a clear error."""
    from lgssm_ppl.checkpoint import load_checkpoint
    from lgssm_ppl.cli import main as cli_main
    from lgssm_ppl.mcap_log import read_episode

    assert "pendulum_2nm" in pretrained_names()
    _, meta = load_checkpoint(resolve_checkpoint("pendulum_2nm"))
    assert meta["data"]["task_options"]["torque_limit"] == 2
    assert cli_main(["control", "pendulum_2nm", "--task", "pendulum_balance", "--option",
                     "torque_limit=2", "--episodes", "1", "--steps", "3", "planner.horizon=6",
                     "--out", str(tmp_path / "ok")]) == 0
    ep = read_episode(tmp_path / "ok" / "control" / "episode_00000.mcap")
    assert ep.metadata["task_options"] == {"torque_limit": 2}
    assert ep.metadata["action_high"] == [2.0]
    capsys.readouterr()
    assert cli_main(["control", "pendulum_2nm", "--task", "pendulum_balance", "--episodes", "1",
                     "--steps", "3", "--out", str(tmp_path / "bad")]) == 2
    assert "torque_limit=2, but this task has 1" in capsys.readouterr().err


def test_the_100k_pendulum_model_was_trained_from_scratch_on_the_benchmarks_budget():
    """`pendulum_100k`: its own collection only (no --init, no extra data), 1040 episodes of 32
    frames: 1040 x 31 controls x 3 physics steps = 96 720 <= 100 000 environment steps; the
    swing-up task's data options are recorded, and it loads with its alpha calibration."""
    from lgssm_ppl.checkpoint import load_checkpoint, resolve_checkpoint
    from lgssm_ppl.plugins import TASKS

    _, meta = load_checkpoint(resolve_checkpoint("pendulum_100k"))
    assert meta["init_from"] is None and not meta.get("fine_tuned_from")
    files, frames = meta["data"]["files"], meta["config"].data.frames
    substeps = TASKS.get("pendulum").substeps
    assert files * (frames - 1) * substeps == 96_720 <= 100_000
    assert meta["data"]["task_options"]["swing_share"] == 0.3 and meta["L_train"] > 0


def _pendulum_frames(tmp_path, image_size: int, n_frames: int = 10):
    """Two collected pendulum episodes as ``x (2, T, 1, S, S)`` in [0, 1] and ``u (2, T-1, 1)``."""
    import torch

    from lgssm_ppl.mcap_log import read_episode
    from lgssm_ppl.rollout import collect

    out = tmp_path / f"ep{image_size}"
    collect("pendulum", 2, out, seed=11, n_frames=n_frames, task_options={"image_size": image_size},
            progress=False)
    eps = [read_episode(p) for p in sorted(out.glob("*.mcap"))]
    x = torch.stack([torch.as_tensor(e.images) for e in eps]).float()[:, :, None] / 255
    u = torch.stack([torch.as_tensor(e.actions) for e in eps]).float()
    return x, u


def test_frames_of_another_size_name_the_collect_option(tmp_path):
    """64x64 frames (the task's default) fed to the 32x32 shipped model: the error names the
    option that collects frames the model reads."""
    from lgssm_ppl import load_checkpoint

    model, _ = load_checkpoint("pendulum")
    x, u = _pendulum_frames(tmp_path, 64, n_frames=4)
    with pytest.raises(ValueError, match=r"expected \(\*batch, T, 1, 32, 32\).*"
                                         r"--option image_size=32"):
        model.filter_images(x, u)


def test_filter_images_and_predict_record_no_graph_unless_asked(tmp_path):
    """Inference mode by default: no autograd graph, and the same values as the recorded run;
    ``grad=True`` records the graph to the weights."""
    import torch

    from lgssm_ppl import load_checkpoint

    model, _ = load_checkpoint("pendulum")
    x, u = _pendulum_frames(tmp_path, 32)
    post, alpha = model.filter_images(x[:, :4], u[:, :3])
    pred = model.predict(post, u[:, 3:])
    assert not (post.means.requires_grad or alpha.requires_grad or pred.images.requires_grad)
    assert pred.images.shape == (2, 6, 1, 32, 32) and pred.z_means.shape == (2, 6, 3)
    post_g, alpha_g = model.filter_images(x[:, :4], u[:, :3], grad=True)
    pred_g = model.predict(post_g, u[:, 3:], grad=True)
    assert pred_g.images.requires_grad
    torch.testing.assert_close(pred_g.images.detach(), pred.images, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(post_g.means.detach(), post.means, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(alpha_g.detach(), alpha)
    pred_g.images.sum().backward()
    assert model.decoder.parameters().__next__().grad is not None
    with torch.no_grad():  # the caller's mode wins with grad=True
        assert not model.predict(post, u[:, 3:], grad=True).images.requires_grad
