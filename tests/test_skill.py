"""The state probe and the skill metrics: real pendulum renderings, independent arithmetic."""
import numpy as np
import pytest
import torch

from lgssm_ppl.evaluation.skill import (BLOW_UP_FACTOR, StateProbe, SkillConfig, blow_ups,
                                        run_skill, skill_score)
from lgssm_ppl.config import ModelConfig
from lgssm_ppl.evaluation.episodes import load_episodes
from lgssm_ppl.rollout import collect
from lgssm_ppl.model import LatentDynamicsModel
from lgssm_ppl.tasks.pendulum import PendulumTask


def _render(task, states):
    frames = []
    for s in states:
        task.reset(state=s)
        frames.append(task.render())
    return np.stack(frames)


@pytest.fixture(scope="module")
def pendulum_bank():
    task = PendulumTask(image_size=32)
    try:
        angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
        states = np.stack([angles, np.zeros_like(angles)], 1)
        yield task, _render(task, states), states
    finally:
        task.close()


def test_probe_reads_the_angle_of_unseen_frames(pendulum_bank):
    task, frames, states = pendulum_bank
    probe = StateProbe(frames, states, "pendulum")
    rng = np.random.default_rng(0)
    test = np.stack([rng.uniform(-np.pi, np.pi, 50), rng.uniform(-3, 3, 50)], 1)
    err = probe.error(probe(_render(task, test)), test)
    # the bank is 1 degree apart: the nearest frame is within half a degree plus rendering
    assert err.shape == (50,)
    assert err.max() < 0.05


def test_probe_error_wraps_the_angle_and_averages_joints():
    frames = np.zeros((2, 4, 4), np.uint8)
    probe = StateProbe(frames, np.zeros((2, 2)), "pendulum")
    est = np.array([[np.pi - 0.01]])
    truth = np.array([[-np.pi + 0.01, 5.0]])
    assert probe.error(est, truth) == pytest.approx([0.02])
    ur = StateProbe(frames, np.zeros((2, 4)), "ur10")
    assert ur.error(np.array([[0.1, -0.3]]), np.array([[0.0, 0.0, 9.0, 9.0]])) == pytest.approx([0.2])


def test_probe_rejects_bad_input():
    from lgssm_ppl.plugins import TASKS

    unprobed = type("Unprobed", (TASKS.get("pendulum"),), {"name": "unprobed", "probe": None})
    with pytest.raises(ValueError, match="task 'unprobed' declares no state probe.*ProbeSpec"):
        StateProbe(np.zeros((2, 4, 4), np.uint8), np.zeros((2, 2)), unprobed)
    probe = StateProbe(np.zeros((2, 4, 4), np.uint8), np.zeros((2, 2)), "pendulum")
    assert (probe.unit, probe.tolerance, probe.label) == ("rad", 0.2, "angle")
    with pytest.raises(ValueError, match="2 state coordinates, the logged states 3"):
        StateProbe(np.zeros((2, 4, 4), np.uint8), np.zeros((2, 3)), "pendulum")
    with pytest.raises(ValueError, match="expected"):
        probe(np.zeros((3, 5, 5), np.uint8))


def test_blow_ups_and_skill_score():
    black = np.full((3, 4), 0.01)
    mse = np.array([[0.01] * 4, [0.01, 0.05, 0.01, 0.01], [0.02] * 4])
    assert blow_ups(mse, black).tolist() == [False, True, False]
    assert BLOW_UP_FACTOR * 0.01 < 0.05
    model = np.array([0.5, 1.0])
    trivial = {"a": np.array([1.0, 2.0]), "b": np.array([2.0, 0.5])}
    assert skill_score(model, trivial) == pytest.approx([0.5, -1.0])


def test_run_skill_baselines_match_direct_computation(pendulum_bank, tmp_path):
    task, frames, states = pendulum_bank
    probe = StateProbe(frames, states, "pendulum")
    torch.manual_seed(0)
    model = LatentDynamicsModel(ModelConfig(image_size=32, encoder="mlp", decoder="mlp", num_bases=2,
                                            rnn_hidden=8))
    collect("pendulum", 4, tmp_path, seed=7, n_frames=8, task_options={"image_size": 32},
            progress=False)
    eps = load_episodes([tmp_path], progress=False)
    cfg = SkillConfig(n_init=3, horizon=5, n_boot=200)
    mean_frame = frames.astype(np.float32).mean(0) / 255.0
    res = run_skill(model, eps, probe, mean_frame, cfg)
    truth = np.stack([e.images[3:8] for e in eps]).astype(np.float32) / 255.0
    truth_states = np.stack([e.states[3:8] for e in eps])
    # black frame: MSE is the mean square of the truth
    np.testing.assert_allclose(res.mse["black"], (truth ** 2).mean((-2, -1)), rtol=1e-5)
    # last frame held: the probe's reading of frame n_init, scored against every later state
    last = probe(np.stack([e.images[2] for e in eps]))
    np.testing.assert_allclose(res.state_error["last frame"],
                               probe.error(np.repeat(last[:, None], 5, 1), truth_states))
    s = res.summary()
    assert set(s) >= {"model", "black", "mean frame", "last frame", "reconstruction", "skill"}
    assert len(s["model"]["mean"]) == 5
    for k in range(5):
        lo, m, hi = s["model"]["mean_low"][k], s["model"]["mean"][k], s["model"]["mean_high"][k]
        assert lo <= m <= hi


def test_run_skill_mirror_keeps_the_better_explained_view_and_ignores_mirroring_the_data(
        pendulum_bank, tmp_path):
    """SkillConfig(mirror=True): each sequence's prediction is the plain one or the flipped
    prediction from the mirrored inputs, whichever filter has the larger log-marginal (checked
    against model.filter directly); so mirroring the episodes themselves (frames flipped,
    controls and states negated) leaves every pixel error unchanged, which the plain
    prediction of this untrained, asymmetric model does not. The UR10 is refused."""
    import dataclasses

    from lgssm_ppl.evaluation.episodes import frames_tensor

    task, frames, states = pendulum_bank
    probe = StateProbe(frames, states, "pendulum")
    torch.manual_seed(1)
    model = LatentDynamicsModel(ModelConfig(image_size=32, encoder="mlp", decoder="mlp",
                                            num_bases=2, rnn_hidden=8))
    collect("pendulum", 6, tmp_path, seed=11, n_frames=8, task_options={"image_size": 32},
            progress=False)
    eps = load_episodes([tmp_path], progress=False)
    flipped = [dataclasses.replace(e, images=np.ascontiguousarray(e.images[..., ::-1]),
                                   clean_images=None, actions=-e.actions, states=-e.states)
               for e in eps]
    mean_frame = frames.astype(np.float32).mean(0) / 255.0
    plain_cfg = SkillConfig(n_init=3, horizon=5, n_boot=50)
    cfg = dataclasses.replace(plain_cfg, mirror=True)
    res, res_f = (run_skill(model, e, probe, mean_frame, cfg) for e in (eps, flipped))
    np.testing.assert_allclose(res_f.mse["model"], res.mse["model"], rtol=1e-5, atol=1e-9)
    plain, plain_f = (run_skill(model, e, probe, mean_frame, plain_cfg) for e in (eps, flipped))
    assert not np.allclose(plain_f.mse["model"], plain.mse["model"], rtol=1e-3)
    # the chosen view, sequence by sequence, from the batch filter's evidence
    x = frames_tensor(np.stack([e.images[:3] for e in eps]))
    u = torch.from_numpy(np.stack([e.actions[:2] for e in eps]).astype(np.float32))
    with torch.no_grad():
        lm = model.filter(model.encode(x)[0], u).log_marginal
        lm_m = model.filter(model.encode(x.flip(-1))[0], -u).log_marginal
    chosen = (lm_m > lm).numpy()
    expect = np.where(chosen[:, None], plain_f.mse["model"], plain.mse["model"])
    np.testing.assert_allclose(res.mse["model"], expect, rtol=1e-5, atol=1e-9)
    assert res.mirrored == pytest.approx(chosen.mean()) and 0 < chosen.mean() < 1
    assert plain.mirrored is None and res.summary()["mirrored"] == res.mirrored
    ur10_bank = np.zeros((4, 32, 32), np.uint8), np.zeros((4, 4))
    with pytest.raises(ValueError, match="mirror=True needs a task .* 'ur10'"):
        run_skill(model, eps, StateProbe(*ur10_bank, "ur10"), mean_frame, cfg)
