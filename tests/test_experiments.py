"""Tests for lgssm_ppl.experiments: statistics against independent references."""
from __future__ import annotations

import numpy as np
import pytest

from lgssm_ppl import experiments as ex


def _brute_force_auc(pos, neg):
    """Pairwise count: each (positive, negative) pair scores 1 if ordered right, ½ if tied."""
    pos, neg = np.ravel(pos), np.ravel(neg)
    wins = sum((p > n) + 0.5 * (p == n) for p in pos for n in neg)
    return wins / (pos.size * neg.size)


@pytest.mark.parametrize("seed", range(5))
def test_roc_auc_matches_pairwise_count_with_ties(seed):
    rng = np.random.default_rng(seed)
    # small integer scores force many ties, the case a rank formula most easily gets wrong
    pos = rng.integers(0, 6, size=rng.integers(1, 40))
    neg = rng.integers(-1, 4, size=rng.integers(1, 40))
    assert ex.roc_auc(pos, neg) == pytest.approx(_brute_force_auc(pos, neg), abs=1e-12)


def test_roc_auc_extremes_and_symmetry():
    assert ex.roc_auc([3, 4], [1, 2]) == 1.0
    assert ex.roc_auc([1, 2], [3, 4]) == 0.0
    assert ex.roc_auc([1, 1], [1, 1, 1]) == 0.5
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=50), rng.normal(0.5, 1, size=70)
    assert ex.roc_auc(a, b) + ex.roc_auc(b, a) == pytest.approx(1.0)


def test_roc_auc_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one negative"):
        ex.roc_auc([1.0], [])
    with pytest.raises(ValueError, match="non-finite"):
        ex.roc_auc([np.nan], [1.0])


def test_t_interval_known_case():
    # x = 1..5: mean 3, s = sqrt(2.5), t_{0.975, 4} = 2.776 (printed t tables)
    ci = ex.mean_ci(np.arange(1.0, 6.0), level=0.95, method="t")
    half = 2.776 * np.sqrt(2.5) / np.sqrt(5)
    assert ci.mean == pytest.approx(3.0)
    assert ci.low == pytest.approx(3.0 - half, abs=1e-3)
    assert ci.high == pytest.approx(3.0 + half, abs=1e-3)


@pytest.mark.parametrize("shape", [(), (4,), (3, 2)], ids=str)
def test_interval_shapes_follow_trailing_axes(shape):
    x = np.random.default_rng(1).normal(size=(12, *shape))
    for method in ("t", "bootstrap"):
        ci = ex.mean_ci(x, method=method, n_boot=200)
        assert ci.mean.shape == ci.low.shape == ci.high.shape == shape
        assert np.all(ci.low <= ci.mean) and np.all(ci.mean <= ci.high)


@pytest.mark.parametrize("method", ["t", "bootstrap"])
def test_interval_coverage_monte_carlo(method):
    # intervals for the mean of N(2, 1) samples, each one 30 draws: ~95 % must cover 2
    rng = np.random.default_rng(2)
    x = rng.normal(2.0, 1.0, size=(30, 400))
    ci = ex.mean_ci(x, level=0.95, method=method, n_boot=1000)
    coverage = np.mean((ci.low <= 2.0) & (2.0 <= ci.high))
    # percentile bootstrap undercovers slightly at n = 30; both stay well inside this band
    assert 0.90 <= coverage <= 0.985


def test_bootstrap_is_seeded_and_degenerate_for_constant_samples():
    x = np.random.default_rng(3).exponential(size=25)
    assert ex.mean_ci(x, method="bootstrap", seed=5) == ex.mean_ci(x, method="bootstrap", seed=5)
    ci = ex.mean_ci(np.full(10, 7.0), method="bootstrap")
    assert ci.low == ci.high == 7.0


def test_mean_ci_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 2 samples"):
        ex.mean_ci([1.0])
    with pytest.raises(ValueError, match="unknown confidence-interval method"):
        ex.mean_ci([1.0, 2.0], method="wald")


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
        ex._frames_tensor(np.stack([e.images for e in ex.load_episodes([root / "val"], progress=False)]))).detach().mean())
    return {"root": root, "model": model, "L_train": L_train,
            "episodes": ex.load_episodes([root / "val"], progress=False)}


OPTS = (("min_side", 4), ("max_side", 8), ("max_offset", 6))


def test_corrupt_frames_touches_exactly_the_named_frames():
    frames = np.random.default_rng(0).integers(0, 200, size=(5, SIZE, SIZE), dtype=np.uint8)
    out = ex.corrupt_frames(frames, {1: "noise", 3: "drop"}, np.random.default_rng(1))
    changed = [not np.array_equal(a, b) for a, b in zip(frames, out)]
    assert changed == [False, True, False, True, False]
    assert not out[3].any()
    with pytest.raises(ValueError, match="cannot corrupt frame 7"):
        ex.corrupt_frames(frames, {7: "noise"}, np.random.default_rng(1))


def test_prediction_config_parsing_and_validation():
    assert ex.PredictionConfig.parse_corruptions("2=noise, 4=obstruction") == ((2, "noise"), (4, "obstruction"))
    with pytest.raises(ValueError, match="FRAME=KIND"):
        ex.PredictionConfig.parse_corruptions("noise")
    with pytest.raises(ValueError, match="not one of the initial frames"):
        ex.PredictionConfig(corruptions=((5, "noise"),))
    with pytest.raises(ValueError, match="unknown corruption kind"):
        ex.PredictionConfig(corruptions=((2, "blur"),))


def test_prediction_experiment_conditions(setup):
    c = ex.PredictionConfig(horizon=18, options=OPTS, batch_size=3)
    r = ex.run_prediction_experiment(setup["model"], setup["L_train"], setup["episodes"], c, progress=False)
    for k in ex.CONDITIONS:
        assert r.mse[k].shape == (4, 18) and np.all(r.mse[k] >= 0)
    assert r.states.shape == (4, 18, 2) and r.z_pred[ex.CONDITIONS[0]].shape == (4, 18, 3)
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
    c = ex.PredictionConfig(horizon=10, corruptions=())
    r = ex.run_prediction_experiment(setup["model"], setup["L_train"], setup["episodes"], c, progress=False)
    np.testing.assert_allclose(r.mse["corrupted, with α"], r.mse["clean, with α"], rtol=1e-6)
    np.testing.assert_allclose(r.mse["corrupted, without α"], r.mse["clean, without α"], rtol=1e-6)


def test_prediction_rejects_short_episodes(setup):
    with pytest.raises(ValueError, match="at least 30 frames"):
        ex.run_prediction_experiment(setup["model"], setup["L_train"], setup["episodes"],
                                     ex.PredictionConfig(horizon=26), progress=False)


def test_latent_structure_and_ood(setup, tmp_path):
    ls = ex.latent_structure(setup["model"], setup["L_train"], setup["episodes"], horizon=20, max_frames=10,
                             options=dict(OPTS), progress=False)
    assert ls.z_smooth.shape == (4 * 24, 3) and ls.states_smooth.shape == (96, 2)
    assert all(v.shape == (4 * 20, 3) for v in ls.z_pred.values()) and ls.states_pred.shape == (80, 2)
    R = setup["model"].dynamics.R.detach().double().numpy()
    for means, covs in ls.measurements.values():
        assert means.shape == (10, 2) and covs.shape == (10, 2, 2)
        assert np.allclose(covs, R[None] * (covs[:, 0, 0] / R[0, 0])[:, None, None])  # R / α: a scaled R
    ood = ex.ood_detection(setup["model"], setup["L_train"], setup["episodes"], options=dict(OPTS), progress=False)
    assert set(ood.auc) == {"noise", "obstruction", "drop"}
    for kind, auc in ood.auc.items():
        assert ood.alpha[kind].shape == (96,)
        assert auc == pytest.approx(_brute_force_auc(ood.alpha["clean"], ood.alpha[kind]))
    # figures and sections land in the run folder
    ex.record_latent_structure(ls, tmp_path)
    ex.record_ood(ood, tmp_path)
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
    costs = ex.control_costs(ex.load_episodes([tmp_path], progress=False))
    assert costs.keys() == expected.keys()
    for k in costs:
        assert costs[k] == pytest.approx(expected[k])
    ex.record_control(costs, tmp_path / "run")
    assert (tmp_path / "run" / "figures" / "tracking_costs.png").exists()
