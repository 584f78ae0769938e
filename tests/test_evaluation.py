"""Tests for lgssm_ppl.evaluation: the experiments of section IV on real episode logs."""
from __future__ import annotations

import numpy as np
import pytest

from lgssm_ppl.evaluation.control import control_costs, record_control
from lgssm_ppl.evaluation.episodes import corrupt_frames, frames_tensor, load_episodes
from lgssm_ppl.evaluation.latent import latent_structure, record_latent_structure
from lgssm_ppl.evaluation.ood import ood_detection, record_ood
from lgssm_ppl.evaluation.prediction import CONDITIONS, PredictionConfig, run_prediction_experiment


# ------------------------------------------------------------- experiments on real episode logs

SIZE = 16


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    import torch

    from lgssm_ppl.config import ModelConfig
    from lgssm_ppl.model import LatentDynamicsModel
    from lgssm_ppl.rollout import collect

    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("ex")
    collect("pendulum", 4, root / "val", seed=40, n_frames=24, task_options={"image_size": SIZE}, progress=False)
    model = LatentDynamicsModel(ModelConfig(image_size=SIZE, encoder="mlp", decoder="mlp", rnn_hidden=8,
                                            num_bases=2, conv_bf16=False))
    L_train = float(model.reconstruction_error(
        frames_tensor(np.stack([e.images for e in load_episodes([root / "val"], progress=False)]))).detach().mean())
    return {"root": root, "model": model, "L_train": L_train,
            "episodes": load_episodes([root / "val"], progress=False)}


OPTS = (("min_side", 4), ("max_side", 8), ("max_offset", 6))


def test_corrupt_frames_touches_exactly_the_named_frames():
    frames = np.random.default_rng(0).integers(0, 200, size=(5, SIZE, SIZE), dtype=np.uint8)
    out = corrupt_frames(frames, {1: "noise", 3: "drop"}, np.random.default_rng(1))
    changed = [not np.array_equal(a, b) for a, b in zip(frames, out)]
    assert changed == [False, True, False, True, False]
    assert not out[3].any()
    with pytest.raises(ValueError, match="cannot corrupt frame 7"):
        corrupt_frames(frames, {7: "noise"}, np.random.default_rng(1))


def test_prediction_config_parsing_and_validation():
    assert PredictionConfig.parse_corruptions("2=noise, 4=obstruction") == ((2, "noise"), (4, "obstruction"))
    with pytest.raises(ValueError, match="FRAME=KIND"):
        PredictionConfig.parse_corruptions("noise")
    with pytest.raises(ValueError, match="not one of the initial frames"):
        PredictionConfig(corruptions=((5, "noise"),))
    with pytest.raises(ValueError, match="unknown corruption kind"):
        PredictionConfig(corruptions=((2, "sepia"),))


def test_prediction_experiment_conditions(setup):
    c = PredictionConfig(horizon=18, options=OPTS, batch_size=3)
    r = run_prediction_experiment(setup["model"], setup["L_train"], setup["episodes"], c, progress=False)
    for k in CONDITIONS:
        assert r.mse[k].shape == (4, 18) and np.all(r.mse[k] >= 0)
    assert r.states.shape == (4, 18, 2) and r.z_pred[CONDITIONS[0]].shape == (4, 18, 3)
    assert np.all(r.alpha["corrupted, without α"] == 1.0)
    # α is per frame: only the corrupted frames 2 and 4 get a different weight
    a_c, a_k = r.alpha["corrupted, with α"], r.alpha["clean, with α"]
    assert np.array_equal(a_c[:, [0, 2]], a_k[:, [0, 2]]) and np.all(a_c[:, [1, 3]] != a_k[:, [1, 3]])
    # the per-step MSE is the mean over pixels of the decoded prediction against the clean frames
    ep = setup["episodes"][0]
    pred = r.example["clean, without α"][4:]
    truth = ep.images[4:22].astype(np.float64) / 255.0
    assert r.mse["clean, without α"][0] == pytest.approx(((pred - truth) ** 2).mean(axis=(1, 2)), rel=1e-4)
    s = r.summary()
    assert s["ratio without/with α"] == pytest.approx(s["corrupted, without α"]["mse"] / s["corrupted, with α"]["mse"])


def test_prediction_without_corruption_matches_the_clean_baseline(setup):
    c = PredictionConfig(horizon=10, corruptions=())
    r = run_prediction_experiment(setup["model"], setup["L_train"], setup["episodes"], c, progress=False)
    np.testing.assert_allclose(r.mse["corrupted, with α"], r.mse["clean, with α"], rtol=1e-6)
    np.testing.assert_allclose(r.mse["corrupted, without α"], r.mse["clean, without α"], rtol=1e-6)


def test_prediction_rejects_short_episodes(setup):
    with pytest.raises(ValueError, match="at least 30 frames"):
        run_prediction_experiment(setup["model"], setup["L_train"], setup["episodes"],
                                     PredictionConfig(horizon=26), progress=False)


def test_latent_structure_and_ood(setup, tmp_path, brute_force_auc):
    ls = latent_structure(setup["model"], setup["L_train"], setup["episodes"], horizon=20, max_frames=10,
                             options=dict(OPTS), progress=False)
    assert ls.z_smooth.shape == (4 * 24, 3) and ls.states_smooth.shape == (96, 2)
    assert all(v.shape == (4 * 20, 3) for v in ls.z_pred.values()) and ls.states_pred.shape == (80, 2)
    R = setup["model"].dynamics.R.detach().double().numpy()
    for means, covs in ls.measurements.values():
        assert means.shape == (10, 2) and covs.shape == (10, 2, 2)
        assert np.allclose(covs, R[None] * (covs[:, 0, 0] / R[0, 0])[:, None, None])  # R / α: a scaled R
    ood = ood_detection(setup["model"], setup["L_train"], setup["episodes"], options=dict(OPTS), progress=False)
    assert set(ood.auc) == {"noise", "obstruction", "drop"}
    for kind, auc in ood.auc.items():
        assert ood.alpha[kind].shape == (96,)
        assert auc == pytest.approx(brute_force_auc(ood.alpha["clean"], ood.alpha[kind]))
    # figures and sections land in the run folder
    record_latent_structure(ls, tmp_path)
    record_ood(ood, tmp_path)
    for name in ("latent_space", "predicted_latents", "measurements", "alpha_hist"):
        assert (tmp_path / "figures" / f"{name}.png").stat().st_size > 1000
    assert {p.stem for p in (tmp_path / "results").glob("*.json")} == {"latent", "ood"}


def test_control_costs_groups_logs(tmp_path):
    from lgssm_ppl.rollout import ExplorationPolicy, run_episode
    from lgssm_ppl.tasks.corruptions import Corruption
    from lgssm_ppl.tasks.pendulum import PendulumTask

    with PendulumTask(image_size=SIZE) as task:
        expected = {}
        for trial in (0, 1):
            for use_alpha in (True, False):
                goal = [0.5 * trial, 0.0]
                r = run_episode(task, ExplorationPolicy(trial), 5, tmp_path / f"t{trial}{use_alpha}.mcap", seed=trial,
                                corruption=Corruption(kind="drop", N_o=1, D=2),
                                metadata={"goal_state": goal, "use_alpha": use_alpha, "trial": trial})
                err = (np.array(goal)[0] - r.states[:, 0] + np.pi) % (2 * np.pi) - np.pi
                expected[(trial, "N_o=1, D=2", use_alpha)] = [float(np.square(err).sum())]
    costs = control_costs(load_episodes([tmp_path], progress=False))
    assert costs.keys() == expected.keys()
    for k in costs:
        assert costs[k] == pytest.approx(expected[k])
    record_control(costs, tmp_path / "run")
    assert (tmp_path / "run" / "figures" / "tracking_costs.png").exists()
