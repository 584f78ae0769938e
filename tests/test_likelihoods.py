"""Likelihood plugins against torch's reference densities; swapping by name and entry point."""
import math
import sys
import textwrap

import pytest
import torch

from lgssm_ppl.config import ModelConfig
from lgssm_ppl.model import LatentDynamicsModel
from lgssm_ppl.plugins import LIKELIHOODS, UnknownPluginError

BATCH_SHAPES = [(), (4,), (3, 2)]


@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
@pytest.mark.parametrize("name", ["gaussian", "laplace", "bernoulli"])
def test_log_prob_matches_reference(name, batch_shape):
    cfg = ModelConfig(likelihood_scale=0.3)
    lik = LIKELIHOODS.create(name, cfg)
    mean = torch.rand(*batch_shape, 5, 1, 4, 4)
    x = torch.rand(*batch_shape, 5, 1, 4, 4)
    lp = lik(mean).log_prob(x)
    assert lp.shape == (*batch_shape, 5)
    if name == "gaussian":
        ref = -0.5 * ((x - mean) / 0.3) ** 2 - math.log(0.3) - 0.5 * math.log(2 * math.pi)
    elif name == "laplace":
        ref = -(x - mean).abs() / 0.3 - math.log(2 * 0.3)
    else:
        ref = x * mean.log() + (1 - x) * (1 - mean).log()
    torch.testing.assert_close(lp, ref.sum((-3, -2, -1)))


def test_default_gaussian_is_summed_squared_error():
    """s^2 = 1/2: -log p(x | x_hat) = ||x - x_hat||^2 + const (the released loss)."""
    lik = LIKELIHOODS.create("gaussian", ModelConfig())
    x, m1, m2 = torch.rand(3, 1, 1, 4, 4).unbind(0)
    d = lik(m1).log_prob(x) - lik(m2).log_prob(x)
    sse = lambda m: ((x - m) ** 2).sum((-3, -2, -1))  # noqa: E731
    torch.testing.assert_close(d, sse(m2) - sse(m1))


def test_learned_scale_is_a_parameter():
    learned = LIKELIHOODS.create("laplace", ModelConfig(learn_likelihood_scale=True))
    fixed = LIKELIHOODS.create("laplace", ModelConfig())
    assert [n for n, _ in learned.named_parameters()] == ["log_scale"]
    assert list(fixed.parameters()) == []
    with pytest.raises(ValueError, match="likelihood_scale"):
        LIKELIHOODS.create("gaussian", ModelConfig(likelihood_scale=0.0))


def test_model_swaps_likelihood_by_name():
    cfg = dict(image_size=8, encoder="mlp", decoder="mlp", num_bases=2, rnn_hidden=4)
    for name in ("gaussian", "laplace", "bernoulli"):
        m = LatentDynamicsModel(ModelConfig(likelihood=name, **cfg))
        assert type(m.likelihood) is LIKELIHOODS.get(name)
    with pytest.raises(UnknownPluginError, match="bernoulli, gaussian, laplace"):
        LatentDynamicsModel(ModelConfig(likelihood="poisson", **cfg))


def test_entry_point_likelihood_is_found(tmp_path, monkeypatch):
    """A third-party package's entry point in group lgssm_ppl.likelihoods is one config value."""
    (tmp_path / "my_lik.py").write_text(textwrap.dedent("""\
        import pyro.distributions as dist
        import torch

        class StudentT(torch.nn.Module):
            def __init__(self, config):
                super().__init__()

            def forward(self, x_mean):
                return dist.StudentT(3.0, x_mean, 0.1).to_event(3)
        """))
    dist_info = tmp_path / "my_lik-1.0.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-lik\nVersion: 1.0\n")
    (dist_info / "entry_points.txt").write_text(
        "[lgssm_ppl.likelihoods]\nstudent_t = my_lik:StudentT\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    LIKELIHOODS.refresh()
    try:
        assert "student_t" in LIKELIHOODS.names()
        m = LatentDynamicsModel(ModelConfig(likelihood="student_t", image_size=8, encoder="mlp",
                                            decoder="mlp", num_bases=2, rnn_hidden=4))
        x = torch.rand(2, 3, 1, 8, 8)
        assert m.likelihood(m.decode(m.encode(x)[0])).log_prob(x).shape == (2, 3)
    finally:
        monkeypatch.undo()
        # refresh() keeps entry points already resolved; drop this one for later tests
        LIKELIHOODS._plugins.pop("student_t", None)
        LIKELIHOODS.refresh()
        sys.modules.pop("my_lik", None)
    assert "student_t" not in LIKELIHOODS.names()
