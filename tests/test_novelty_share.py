"""combined_share: a frame's score as the share of the correction it keeps (correction_alpha),
checked against filterpy's Kalman update."""
import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from lgssm_ppl.filtering import prior_ratio
from lgssm_ppl.novelty import (DECISION, SHARPNESS, NoveltyCalibration, correction_alpha,
                               measure_novelty_calibration, share_decision, share_frame)
from lgssm_ppl.plugins import NOVELTY
from test_model import batch, small_model


def _kf(P, R, C, m):
    kf = KalmanFilter(dim_x=P.shape[0], dim_z=R.shape[0])
    kf.x, kf.P, kf.H, kf.R = m.copy(), P.copy(), C, R.copy()
    return kf


@pytest.mark.parametrize("share", [0.0, 0.1, 0.5, 0.9, 1.0])
def test_the_update_moves_the_mean_by_the_share_along_the_widest_direction(share):
    """filterpy's update with R / correction_alpha(share) moves the mean by exactly ``share``
    of filterpy's full (R) correction along the measurement direction the prediction is least
    sure of, and by no more than that share along the others; share 0 leaves the prediction
    as it is (the frame removed)."""
    rng = np.random.default_rng(0)
    Dz, Da = 3, 2
    G = rng.normal(size=(Dz, Dz))
    P = G @ G.T * 50.0 + np.eye(Dz)  # a wide prediction: lambda >> 1
    R = np.diag([0.1, 0.3])
    C = rng.normal(size=(Da, Dz))
    m, z = rng.normal(size=Dz), rng.normal(size=Da) * 5.0
    t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    lam = float(prior_ratio(t(P), t(C), t(R)))
    Lr = np.linalg.cholesky(R)
    M = np.linalg.solve(Lr, np.linalg.solve(Lr, C @ P @ C.T).T)
    vals, vecs = np.linalg.eigh(M)
    assert lam == pytest.approx(vals[-1], rel=1e-9) and lam > 100
    alpha = float(correction_alpha(t(share), t(P), t(C), t(R)))
    full = _kf(P, R, C, m)
    full.update(z)
    part = _kf(P, R, C, m)
    if alpha > 0:
        part.update(z, R=R / alpha)
    else:
        assert share == 0
    # corrections in whitened measurement space, projected on the eigen-directions
    w_full = vecs.T @ np.linalg.solve(Lr, C @ (full.x - m))
    w_part = vecs.T @ np.linalg.solve(Lr, C @ (part.x - m))
    assert w_part[-1] == pytest.approx(share * w_full[-1], rel=1e-6, abs=1e-9)
    assert np.all(np.abs(w_part) <= share * np.abs(w_full) + 1e-9)
    if share == 0:
        np.testing.assert_array_equal(part.x, m)
    if share == 1:
        np.testing.assert_allclose(part.x, full.x, rtol=1e-12)


def test_r_over_share_keeps_nearly_all_the_correction_where_the_prediction_is_wide():
    """The reason for the share: a weight of 0.1 on R keeps > 90 % of the correction when the
    prediction is 200 times the noise, correction_alpha keeps 10 %."""
    P, R, C = (torch.eye(1, dtype=torch.float64) * v for v in (200.0, 1.0, 1.0))
    gain = lambda a: float(P[0, 0] / (P[0, 0] + R[0, 0] / a))  # noqa: E731
    full = gain(1.0)
    assert gain(0.1) / full > 0.9
    a = float(correction_alpha(torch.tensor(0.1, dtype=torch.float64), P, C, R))
    assert gain(a) / full == pytest.approx(0.1, rel=1e-9)


def test_combined_share_filters_with_the_weights_it_returns_and_skips_what_it_rejects():
    """filter_images with combined_share returns the weights the filter used (the plain
    filter with them gives the same posterior, relinearisation off); a frame whose share is
    below DECISION is skipped exactly, the others keep combined's gate weight."""
    model = small_model(dynamics="constant")
    x, u = batch(B=4, T=8)
    cal = measure_novelty_calibration(model, [(x, u)], 0.9, 0.9)
    model.novelty_calibration = cal
    x_bad = x.clone()
    x_bad[:, 3] = 0.0  # an all-black frame
    with torch.no_grad():
        post, alpha = model.filter_images(x_bad, u, novelty="combined_share", relinearize_passes=0)
        _, gated = model.filter_images(x_bad, u, novelty="innovation", relinearize_passes=0)
        a, _, stats = model.frame_statistics(x_bad)
        soft = share_frame(stats, cal)
        want = model.filter(a, u, alpha)
    torch.testing.assert_close(post.means, want.means)
    torch.testing.assert_close(post.covs, want.covs)
    skipped = soft < DECISION
    assert skipped.any() and (~skipped).any()
    assert (alpha[skipped] == 0).all()
    # the gate judges each frame against the prediction of the frames before it: equal to
    # innovation's alone up to the first skipped frame of each window
    for b in range(x.shape[0]):
        first = int(skipped[b].nonzero()[0]) if skipped[b].any() else x.shape[1]
        torch.testing.assert_close(alpha[b, :first], gated[b, :first])


def test_share_frame_is_one_below_the_thresholds_and_falls_as_a_power_past_them():
    L_tau, s_tau = 2.0, 3.0
    cal = NoveltyCalibration(recon=L_tau, scale=s_tau, scale_mean=[0.0], scale_precision=[[1.0]])

    def stats(L, s):
        from lgssm_ppl.novelty import FrameStatistics
        return FrameStatistics(torch.tensor([L]), torch.tensor([[float(np.sqrt(s))]]))

    assert float(share_frame(stats(0.5 * L_tau, 0.5 * s_tau), cal)) == 1.0
    assert float(share_frame(stats(0.1, 2 * s_tau), cal)) == pytest.approx(0.5 ** SHARPNESS)
    # decided: used whole up to the scale at which the share is DECISION, skipped past it
    edge = s_tau * DECISION ** (-1.0 / SHARPNESS)
    assert float(share_decision(stats(0.1, 0.99 * edge), cal)) == 1.0
    assert float(share_decision(stats(0.1, 1.01 * edge), cal)) == 0.0
    assert NOVELTY.get("combined_share").share and NOVELTY.get("combined_share").gate
    assert not NOVELTY.get("combined").share
