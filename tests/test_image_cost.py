"""The goal-image cost of the swing-up (lgssm_ppl.control.image_cost) and the MPC's nonlinear
measurement costs: checked against a convolution, finite differences and the quadratic goal."""
import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lgssm_ppl.control.image_cost import ImageGoalCost, gaussian_blur
from lgssm_ppl.control.planner.config import MPCConfig
from lgssm_ppl.control.planner.problem import MeasurementCost, MeasurementGoal
from lgssm_ppl.control.planner.search import LatentMPC


def conv_blur(x, sigma):
    """The same Gaussian as a zero-padded 2-D convolution (the reference)."""
    r = int(np.ceil(4 * sigma))
    g = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=x.dtype) / sigma) ** 2)
    g = g / g.sum()
    k = (g[:, None] * g[None, :])[None, None]
    return F.conv2d(x, k, padding=r)


@pytest.mark.parametrize("sigma", [1.0, 2.5, 4.8])
def test_blur_is_the_zero_padded_gaussian_convolution_sampled_every_stride(sigma):
    x = torch.rand(3, 1, 20, 20, dtype=torch.float64)
    ref = conv_blur(x, sigma)
    torch.testing.assert_close(gaussian_blur(x, sigma), ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(gaussian_blur(x, sigma, stride=3), ref[..., ::3, ::3],
                               rtol=1e-10, atol=1e-12)


def tiny_decoder(da=2, size=12, seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(da, 32), torch.nn.Tanh(),
                              torch.nn.Linear(32, size * size), torch.nn.Sigmoid()).double()
    return lambda a: net(a).reshape(-1, 1, size, size)


def test_gauss_newton_expansion_has_the_costs_gradient_and_values_batch():
    """At the point it expands around, the quadratic (a - t)ᵀ W (a - t) has the gradient of
    the cost itself (Gauss-Newton is exact to first order); values() is value() per plan."""
    decode = tiny_decoder()
    with torch.no_grad():
        goal = decode(torch.tensor([[0.3, -0.2]], dtype=torch.float64))[0]  # float64 throughout
    cost = ImageGoalCost(decode, goal, 2, blur=0.2, scale=10.0, eps=1e-4)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 2))
    q = cost.expand(a)
    assert q.a_goal.shape == (5, 2) and q.weight.shape == (5, 2, 2)
    for k in range(5):
        grad = np.empty(2)
        for i in range(2):
            e = np.zeros(2)
            e[i] = 1e-5
            grad[i] = (cost.value((a[k] + e)[None]) - cost.value((a[k] - e)[None])) / 2e-5
        np.testing.assert_allclose(2 * q.weight[k] @ (a[k] - q.a_goal[k]), grad, rtol=1e-4,
                                   atol=1e-7)
        assert np.all(np.linalg.eigvalsh(q.weight[k]) >= -1e-12)
    batch = rng.normal(size=(4, 5, 2))
    np.testing.assert_allclose(cost.values(batch), [cost.value(b) for b in batch], rtol=1e-10)
    # the goal frame's own measurement is (nearly) free
    assert cost.value(np.array([[0.3, -0.2]])) < 1e-10 < cost.value(a[:1])
    with pytest.raises(ValueError, match=r"expected finite \(T, 2\)"):
        cost.value(np.zeros((3, 3)))


class QuadraticCost(MeasurementCost):
    """A MeasurementCost that is exactly a fixed measurement goal."""

    def __init__(self, goal: MeasurementGoal):
        self.goal, self.da, self.ridge = goal, goal.a_goal.shape[-1], goal.ridge

    def value(self, a):
        e = a - self.goal.a_goal
        return float(np.einsum("ki,ij,kj->", e, self.goal.weight, e))

    def expand(self, a):
        return MeasurementGoal(np.broadcast_to(self.goal.a_goal, a.shape).copy(),
                               np.broadcast_to(self.goal.weight, (len(a), self.da, self.da)).copy(),
                               self.ridge)


def smooth_model(n=3, m=1, da=2, seed=1):
    """A nonlinear model: matrices that depend on the plan's controls (as a GRU's do)."""
    rng = np.random.default_rng(seed)
    A0 = np.eye(n) + 0.05 * rng.normal(size=(n, n))
    B0, C0 = 0.3 * rng.normal(size=(n, m)), rng.normal(size=(da, n))

    def linearize_batch(z0, U):
        s = np.tanh(U.sum(-1))[..., None, None]  # (N, T, 1, 1)
        A = A0 + 0.05 * s * np.eye(n)
        B = np.broadcast_to(B0, U.shape[:2] + B0.shape) * (1 + 0.2 * s)
        C = np.broadcast_to(C0, U.shape[:2] + C0.shape) * (1 + 0.1 * s)
        return A, B, C

    def linearize(z0, u):
        return tuple(x[0] for x in linearize_batch(z0, u[None]))

    return linearize, linearize_batch


def test_a_quadratic_measurement_cost_plans_as_the_measurement_goal_and_batching_agrees():
    linearize, linearize_batch = smooth_model()
    goal = MeasurementGoal(np.array([0.5, -1.0]), np.diag([1.0, 2.0]), 1e-3)
    cfg = MPCConfig(horizon=8, u_min=-1, u_max=1, R_mpc=0.05,
                    initial_plans=6, switch_periods=(4, 6))
    z0, zg = np.array([1.0, -0.5, 0.2]), np.zeros(3)
    plans = [LatentMPC(3, 1, cfg).plan(z0, zg, linearize, measurement=m, linearize_batch=b)
             for m in (goal, QuadraticCost(goal)) for b in (None, linearize_batch)]
    for p in plans[1:]:
        np.testing.assert_allclose(p.u, plans[0].u, atol=1e-9)
        assert p.cost == pytest.approx(plans[0].cost, rel=1e-9)
        assert p.reason == plans[0].reason


def test_switch_period_candidates_and_their_validation():
    mpc = LatentMPC(2, 1, MPCConfig(horizon=8, u_min=-0.5, u_max=1.0,
                                    initial_plans=2, switch_periods=(4,)))
    plans = mpc._initial_plans(np.full((8, 1), 0.3))
    assert len(plans) == 2 + 4  # warm start, zero; 4 phases of period 4
    np.testing.assert_array_equal(plans[2][:, 0], [1.0, 1.0, -0.5, -0.5, 1.0, 1.0, -0.5, -0.5])
    np.testing.assert_array_equal(plans[3][:, 0], [1.0, -0.5, -0.5, 1.0, 1.0, -0.5, -0.5, 1.0])
    for bad in ((1,), (2.5,), (True,)):
        with pytest.raises(ValueError, match="switch_periods must be integers >= 2"):
            MPCConfig(switch_periods=bad)
    assert MPCConfig(switch_periods=[4, 6]).switch_periods == (4, 6)
    assert dataclasses.asdict(MPCConfig(switch_periods=[4]))["switch_periods"] == (4,)


def test_strided_ranking_keeps_the_full_cost_of_the_kept_plan():
    """score_stride ranks the batched candidates on every s-th plan step; the plan returned
    still carries its full cost (the model's own cost of its rollout), and the stride is
    validated."""
    linearize, linearize_batch = smooth_model()
    goal = MeasurementGoal(np.array([0.5, -1.0]), np.diag([1.0, 2.0]), 1e-3)
    cost = QuadraticCost(goal)
    z0, zg = np.array([1.0, -0.5, 0.2]), np.zeros(3)
    cfg = MPCConfig(horizon=9, u_min=-1, u_max=1, R_mpc=0.05,
                    initial_plans=6, switch_periods=(4, 6), score_stride=3)
    mpc = LatentMPC(3, 1, cfg)
    plan = mpc.plan(z0, zg, linearize, measurement=cost, linearize_batch=linearize_batch)
    A, B, C = linearize(z0, plan.u)
    z = [z0]
    for k in range(9):
        z.append(A[k] @ z[-1] + B[k] @ plan.u[k])
    z = np.stack(z)
    full = cost.value(np.einsum("kij,kj->ki", C, z[1:])) + 1e-3 * (z[1:] ** 2).sum() \
        + 0.05 * (plan.u ** 2).sum()
    assert plan.cost == pytest.approx(full, rel=1e-9)
    with pytest.raises(ValueError, match="score_stride must be an integer >= 1"):
        MPCConfig(score_stride=0)


def test_closest_ranking_keeps_the_candidate_nearest_the_goal_at_any_step():
    """rank="closest" starts the line search from the initial plan whose lowest per-step cost
    is least (brute force over the candidates' own rollouts), batched or not; the image cost's
    step_values sum to its values, and an unknown ranking is refused."""
    linearize, linearize_batch = smooth_model(seed=3)
    goal = MeasurementGoal(np.array([0.5, -1.0]), np.diag([1.0, 2.0]), 1e-3)
    cost = QuadraticCost(goal)
    z0, zg = 2 * np.random.default_rng(0).normal(size=3), np.zeros(3)
    cfg = MPCConfig(horizon=8, u_min=-1, u_max=1, R_mpc=0.05, initial_plans=6,
                    switch_periods=(4, 6), rank="closest", max_iters=1)
    mpc = LatentMPC(3, 1, cfg)
    candidates = mpc._initial_plans(np.zeros((8, 1)))
    closest, whole = [], []
    for u in candidates:
        A, B, C = linearize(z0, u)
        z = [z0]
        for k in range(8):
            z.append(A[k] @ z[-1] + B[k] @ u[k])
        a = np.einsum("kij,kj->ki", C, np.array(z[1:]))
        closest.append(min(cost.value(a[k:k + 1]) for k in range(8)))
        whole.append(cost.value(a) + 0.05 * float((u * u).sum()))
    # the two rankings keep different plans here
    assert np.argmin(closest) != np.argmin(whole)
    kept = candidates[int(np.argmin(closest))]
    for batch in (None, linearize_batch):
        scored = LatentMPC(3, 1, cfg)
        p = scored.plan(z0, zg, linearize, u_init=np.zeros((8, 1)), measurement=cost,
                        linearize_batch=batch)
        # one QP round from the kept plan: its first trial step or the kept plan itself
        ref = LatentMPC(3, 1, dataclasses.replace(cfg, initial_plans=1, switch_periods=()))
        q = ref.plan(z0, zg, linearize, u_init=kept, measurement=cost)
        np.testing.assert_allclose(p.u, q.u, atol=1e-9)
    decode = tiny_decoder()
    with torch.no_grad():
        image_goal = decode(torch.tensor([[0.3, -0.2]], dtype=torch.float64))[0]
    image_cost = ImageGoalCost(decode, image_goal, 2, blur=0.2, scale=10.0)
    a = np.random.default_rng(1).normal(size=(3, 4, 2))
    np.testing.assert_allclose(image_cost.step_values(a).sum(1), image_cost.values(a), rtol=1e-12)
    np.testing.assert_allclose(image_cost.step_values(a)[:, 2],
                               [image_cost.value(x[2:3]) for x in a], rtol=1e-10)
    with pytest.raises(ValueError, match="rank must be one of"):
        MPCConfig(rank="best")
