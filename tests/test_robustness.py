"""Robustness per corruption kind and novelty plugin (lgssm_ppl.evaluation.robustness)."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from lgssm_ppl.evaluation.episodes import frames_tensor
from lgssm_ppl.evaluation.robustness import RobustnessConfig, corrupt_window, robustness
from lgssm_ppl.metrics import roc_auc
from lgssm_ppl.novelty import measure_novelty_calibration
from test_model import small_model


def _episodes(n, T=10, size=8, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        th = rng.uniform(-np.pi, np.pi) + 0.2 * np.arange(T)
        img = np.zeros((T, size, size), np.uint8)
        for k in range(T):
            img[k, int(4 + 3 * np.sin(th[k])) % size, int(4 + 3 * np.cos(th[k])) % size] = 255
        out.append(SimpleNamespace(images=img, clean_images=None, actions=rng.normal(size=(T - 1, 1)),
                                   states=np.stack([th, np.zeros(T)], 1), n_frames=T, path=f"ep{i}"))
    return out


def test_corrupt_window_touches_exactly_the_given_frames():
    x = _episodes(1, T=8)[0].images
    y = corrupt_window(x, "stale", (3, 6), np.random.default_rng(0))
    np.testing.assert_array_equal(y[[0, 1, 2, 4, 5, 7]], x[[0, 1, 2, 4, 5, 7]])
    np.testing.assert_array_equal(y[3], x[2])
    np.testing.assert_array_equal(y[6], x[5])
    donor = np.full((2, 8, 8), 7, np.uint8)
    assert (corrupt_window(x, "swap", (4,), np.random.default_rng(0), donor)[4] == 7).all()


def test_every_kind_and_plugin_side_by_side():
    torch.manual_seed(0)
    model = small_model()
    train, val = _episodes(6), _episodes(5, seed=1)
    x = frames_tensor(np.stack([e.images for e in train]))
    u = torch.from_numpy(np.stack([e.actions for e in train]).astype(np.float32))
    model.novelty_calibration = measure_novelty_calibration(model, [(x, u)], 0.9)
    cfg = RobustnessConfig(n_init=4, horizon=3, corrupt_at=(1, 3), n_boot=50)
    r = robustness(model, train, val, "pendulum", plugins=("paper", "innovation"), kinds=("drop", "swap"),
                   config=cfg)
    assert [(row["kind"], row["plugin"]) for row in r.rows] == [
        ("drop", "paper"), ("drop", "innovation"), ("swap", "paper"), ("swap", "innovation")]
    # the reported AUC is that of the pipeline's own alpha, recomputed here
    clean = frames_tensor(np.stack([e.images[:4] for e in val]))
    uv = torch.from_numpy(np.stack([e.actions[:3] for e in val]).astype(np.float32))
    dropped = clean.clone()
    dropped[:, [1, 3]] = 0
    with torch.no_grad():
        a_clean = model.filter_images(clean, uv, novelty="innovation")[1].numpy()
        a_drop = model.filter_images(dropped, uv, novelty="innovation")[1].numpy()
    row = r.rows[1]
    assert row["auc"] == roc_auc(a_clean.ravel(), a_drop[:, [1, 3]].ravel())
    # a dropped frame is all black: it differs from its clean frame where the dot was
    changed = (dropped[:, [1, 3]] != clean[:, [1, 3]]).flatten(2).any(-1).numpy()
    assert row["changed"] == pytest.approx(changed.mean())
    assert row["auc_changed"] == roc_auc(a_clean.ravel(), a_drop[:, [1, 3]][changed])
    assert row["alpha_clean"] == pytest.approx(float(a_clean.astype(np.float64).mean()), rel=1e-6)
    # without alpha the prediction does not depend on the plugin
    assert r.rows[0]["err_plain"] == r.rows[1]["err_plain"]
    lo, hi = row["diff_ci"]
    assert lo <= row["diff"] <= hi
