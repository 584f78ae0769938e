"""Novelty scores alpha (eq. 13 and the released variant)."""
import math

import pytest
import torch

from lgssm_ppl.novelty import MAX_ALPHA
from lgssm_ppl.plugins import NOVELTY, UnknownPluginError

BATCH_SHAPES = [(), (4,), (3, 2)]


@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_paper_score(batch_shape):
    L = torch.rand(*batch_shape, 5) * 10 + 0.1
    alpha = NOVELTY.get("paper")(L, 2.0)
    assert alpha.shape == L.shape
    torch.testing.assert_close(alpha, torch.tensor([math.log(1 + 2.0 / v) for v in
                                                    L.flatten().tolist()]).reshape(L.shape))
    # a frame at the training average gets log 2; worse frames get less weight
    torch.testing.assert_close(NOVELTY.get("paper")(torch.tensor([2.0]), 2.0),
                               torch.tensor([math.log(2.0)]))


def test_released_score_is_the_inverse_of_its_R_scale():
    L = torch.tensor([1.0, 2.0, 40.0])
    alpha = NOVELTY.get("released")(L, 2.0)
    # R_k = alpha' R with alpha' = 10 log(1 + L / L_train)
    torch.testing.assert_close(1 / alpha, 10 * torch.log1p(L / 2.0))
    # a clean frame (L = L_train) gets R scaled by 10 log 2 ~ 6.9
    assert abs(1 / alpha[1].item() - 6.93) < 0.01


@pytest.mark.parametrize("name", ["paper", "released"])
def test_perfect_reconstruction_is_capped(name):
    alpha = NOVELTY.get(name)(torch.tensor([0.0, 1e-30, 1.0]), 1.0)
    assert torch.isfinite(alpha).all()
    assert alpha[0] == MAX_ALPHA and 0 < alpha[2] < alpha[1] <= MAX_ALPHA


@pytest.mark.parametrize("name", ["paper", "released"])
def test_bad_inputs(name):
    score = NOVELTY.get(name)
    with pytest.raises(ValueError, match="L_train"):
        score(torch.ones(3), 0.0)
    with pytest.raises(ValueError, match="L_train"):
        score(torch.ones(3), -1.0)
    with pytest.raises(ValueError, match="non-finite"):
        score(torch.tensor([float("nan")]), 1.0)


def test_unknown_novelty_lists_known():
    with pytest.raises(UnknownPluginError, match="combined, combined_share, innovation, paper, recon, released, scale"):
        NOVELTY.get("entropy")
