"""Closed-loop latent MPC (lgssm_ppl/control/: policy, runner, the CLI) on the real pendulum task,
real MCAP logs, real OSQP solves, with small randomly initialised models (the smoke recipe's
sizes)."""
import dataclasses
import hashlib
import json
import warnings

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from lgssm_ppl import kalman
from lgssm_ppl.checkpoint import save_checkpoint
from lgssm_ppl.cli import main
from lgssm_ppl.control.config import CatchConfig, ControlConfig, ViewConfig, control_recipe
from lgssm_ppl.control.image_cost import ImageGoalCost
from lgssm_ppl.control.planner.config import MPCConfig
from lgssm_ppl.control.planner.search import LatentMPC
from lgssm_ppl.control.policy import MPCPolicy
from lgssm_ppl.control.runner import (ExperimentSpec, RunSpec, goal_images, run_control,
                                      run_control_experiment)
from lgssm_ppl.control.tables import format_experiment, format_table
from lgssm_ppl.dynamics import filter_step
from lgssm_ppl.evaluation.control import controlled_prediction
from lgssm_ppl.mcap_log import ALPHA_TOPIC, read_episode
from lgssm_ppl.metrics import cost_spec, tracking_cost
from lgssm_ppl.model import LatentDynamicsModel
from lgssm_ppl.plugins import TASKS
from lgssm_ppl.recipes.smoke import CONFIG as SMOKE
from lgssm_ppl.rollout import run_episode
from lgssm_ppl.tasks.base import ActionClipWarning
from lgssm_ppl.tasks.corruptions import Corruption

L_TRAIN = 40.0


def _model(dynamics="gru_filtered", seed=0, novelty="paper"):
    # these tests check the paper's eq.-13 weights against model.alpha; the gated default
    # plugin has its own test below
    torch.manual_seed(seed)
    return LatentDynamicsModel(dataclasses.replace(SMOKE.model, dynamics=dynamics, novelty=novelty))


@pytest.fixture(scope="module")
def task():
    t = TASKS.create("pendulum", image_size=SMOKE.model.image_size)
    yield t
    t.close()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "checkpoint.pt"
    paper = dataclasses.replace(SMOKE, model=dataclasses.replace(SMOKE.model, novelty="paper"))
    save_checkpoint(path, _model(), paper, step=0, epoch=0, L_train=L_TRAIN)
    return path


def _settings(task_name, horizon=3, **settings):
    """The task's control recipe with ``planner.horizon`` and ``settings`` (``__`` for ``.`` in
    the keys: ``views__mirror=True`` is ``views.mirror=true``)."""
    return control_recipe(task_name).override(
        {"planner.horizon": horizon, **{k.replace("__", "."): v for k, v in settings.items()}})


def _config(task, horizon=3, **settings):
    """:func:`_settings` resolved for the task instance (its bounds, its lead-in)."""
    return _settings(task.name, horizon, **settings).for_task(task)


def _policy(task, model=None, horizon=3, use_alpha=True, config=None, **settings):
    model = _model() if model is None else model
    config = config or _config(task, horizon, **settings)
    policy = MPCPolicy(model, L_TRAIN, config, use_alpha=use_alpha)
    policy.set_goal(goal_images(task, task.goal_state(), 3))
    return policy


def _episode(task, policy, tmp_path, n_frames=7, seed=0, corruption=None, name="ep.mcap"):
    with warnings.catch_warnings():
        warnings.simplefilter("error", ActionClipWarning)  # a control outside the bounds fails
        rollout = run_episode(task, policy, n_frames, tmp_path / name, seed, corruption,
                              start_state=np.array([2.5, 0.0]))
    return rollout, read_episode(rollout.path)


def _payloads(ep, topic):
    return [p for _, p in ep.topics[topic]]


def _measurements(model, ep):
    """Encoder means and eq.-13 weights of the frames the policy saw, recomputed from the log."""
    x = torch.as_tensor(ep.images[:-1, None].astype(np.float32) / 255.0)
    with torch.no_grad():
        return model.encode(x)[0], model.alpha(x, L_TRAIN)


# --------------------------------------------------------------------------- episodes and logs


def test_cli_episode_logs_every_topic(checkpoint, tmp_path, capsys):
    """``lgssm control`` writes an MCAP per episode that reads back with all topics, the
    checkpoint's hash and settings, and prints the tracking cost of the logged ground truth."""
    threads = torch.get_num_threads()
    try:
        rc = main(["control", str(checkpoint), "--task", "pendulum", "--steps", "5",
                   "planner.horizon=3", "--corrupt", "N_o=1,D=2", "--out", str(tmp_path),
                   "--seed", "3"])
    finally:
        torch.set_num_threads(threads)  # the command sets one thread for its process
    assert rc == 0
    ep = read_episode(tmp_path / "control" / "episode_00000.mcap")
    assert ep.complete and ep.n_frames == 6 and ep.actions.shape == (5, 1)
    assert ep.clean_images is not None and (ep.images != ep.clean_images).any()
    for topic in ("/latent", "/alpha", "/mpc/plan"):
        assert [p["step"] for p in _payloads(ep, topic)] == list(range(5)), topic
    plan = _payloads(ep, "/mpc/plan")[0]
    assert np.shape(plan["u"]) == (3, 1) and np.shape(plan["z"]) == (4, SMOKE.model.z_dim)
    assert plan["reason"] in ("converged", "stationary", "max_iters") and plan["iterations"] >= 1
    assert plan["timing_ms"]["step"] > 0 and plan["qp_time_s"] > 0
    meta = ep.metadata
    assert meta["checkpoint_sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert meta["use_alpha"] is True and meta["corruption"]["N_o"] == 1
    planner = meta["control"]["planner"]
    assert planner["horizon"] == 3 and planner["backend"] == "osqp"
    dims, periodic = cost_spec(meta["state_coordinates"])
    cost = float(tracking_cost(ep.states, meta["goal_state"], dims, periodic))
    captured = capsys.readouterr()
    out = captured.out
    assert f"{cost:.4f}" in out and "episode_00000.mcap" in out
    # where it wrote: the logs and the strip of the first episode as the model predicted it
    assert "figures: " in captured.err and str(tmp_path / "prediction_strip.png") in captured.err
    assert (tmp_path / "prediction_strip.png").stat().st_size > 0
    # the reference columns: holding the start for every frame, and the closest approach
    hold = np.repeat(ep.states[:1], ep.n_frames, axis=0)
    assert f"{float(tracking_cost(hold, meta['goal_state'], dims, periodic)):.4f}" in out
    per_frame = [float(np.sqrt(tracking_cost(s[None], meta["goal_state"], dims, periodic)))
                 for s in ep.states]
    k = int(np.argmin(per_frame))
    assert f"{per_frame[k]:.4f} ({k})" in out and "holding start" in out


def test_controls_within_bounds_when_active(task, tmp_path):
    """Tight bounds (a quarter of the torque range) are active, yet no applied or planned
    control leaves them (the rollout would warn on a clip)."""
    config = _config(task, 3, planner__u_min=[-0.25], planner__u_max=[0.25],
                     planner__R_mpc=1e-4, cost="latent")
    # the latent cost of this untrained model pushes against the bound
    _, ep = _episode(task, _policy(task, config=config), tmp_path, n_frames=9)
    planned = np.array([p["u"] for p in _payloads(ep, "/mpc/plan")])
    assert np.all(np.abs(ep.actions) <= 0.25) and np.all(np.abs(planned) <= 0.25)
    assert np.isclose(np.abs(planned).max(), 0.25)  # the bound was active


def test_bounds_wider_than_task_rejected(task):
    policy = _policy(task, planner__u_min=[-5.0], planner__u_max=[5.0])
    with pytest.raises(ValueError, match="exceed the task"):
        policy.reset(task)


def test_policy_runs_bf16_trained_nets_in_fp32(task):
    """A model configured for bf16 training is put in eval mode by the policy, so its goal
    latent is that of an fp32 model with the same weights, to the bit."""
    torch.manual_seed(0)
    model = LatentDynamicsModel(dataclasses.replace(SMOKE.model, conv_bf16="true", novelty="paper"))
    assert model.config.conv_bf16 == "true" and model.training
    twin = LatentDynamicsModel(dataclasses.replace(model.config, conv_bf16="false"))
    twin.load_state_dict(model.state_dict())
    z_goal = _policy(task, model).z_goal
    assert not model.training
    np.testing.assert_array_equal(z_goal, _policy(task, twin).z_goal)


@pytest.mark.parametrize("dynamics", ["gru_filtered", "gru_measurement", "constant"])
@pytest.mark.parametrize("use_alpha", [True, False], ids=["alpha", "no_alpha"])
def test_incremental_filter_equals_model_filter(task, tmp_path, dynamics, use_alpha):
    """The policy's one-step-per-frame filter equals ``model.filter`` over the logged frames,
    applied controls and weights (frames 0..T-2, the ones the policy acted on)."""
    model = _model(dynamics)
    corruption = Corruption(kind="obstruction", N_o=1, D=2)
    _, ep = _episode(task, _policy(task, model, use_alpha=use_alpha), tmp_path, n_frames=8,
                     corruption=corruption)
    a, alpha = _measurements(model, ep)
    logged_alpha = torch.tensor([p["alpha"] for p in _payloads(ep, "/alpha")])
    assert torch.allclose(logged_alpha, alpha if use_alpha else torch.ones_like(alpha), rtol=1e-5)
    u = torch.as_tensor(ep.actions[:-1], dtype=torch.float32)
    with torch.no_grad():
        post = model.filter(a[None], u[None], logged_alpha[None])
    means = torch.tensor([p["mean"] for p in _payloads(ep, "/latent")])
    cov_diag = torch.tensor([p["cov_diag"] for p in _payloads(ep, "/latent")])
    assert torch.allclose(means, post.means[0], rtol=1e-4, atol=1e-5)
    assert torch.allclose(cov_diag, post.covs[0].diagonal(dim1=-2, dim2=-1), rtol=1e-4,
                          atol=1e-6)


def test_constant_dynamics_matches_filterpy(task, tmp_path):
    """With constant dynamics the latents and the goal latent are an ordinary Kalman filter:
    compare with filterpy on the same measurements, controls and R / alpha."""
    model = _model("constant")
    policy = _policy(task, model)
    _, ep = _episode(task, policy, tmp_path, n_frames=7)
    d = model.dynamics
    A, B, C = (M[0].double().detach().numpy() for M in (d.A_bases, d.B_bases, d.C_bases))

    def filterpy_means(a, alpha, u):
        kf = KalmanFilter(dim_x=A.shape[0], dim_z=C.shape[0], dim_u=B.shape[1])
        kf.F, kf.B, kf.H, kf.Q = A, B, C, d.Q.double().numpy()
        kf.x, kf.P = np.zeros(A.shape[0]), d.init_cov.double().numpy()
        out = []
        for k in range(len(a)):
            if k:
                kf.predict(u=u[k - 1])
            kf.update(a[k], R=d.R.double().numpy() / alpha[k])
            out.append(kf.x.copy())
        return np.array(out)

    a, alpha = _measurements(model, ep)
    ref = filterpy_means(a.double().numpy(), alpha.double().numpy(), ep.actions)
    means = np.array([p["mean"] for p in _payloads(ep, "/latent")])
    np.testing.assert_allclose(means, ref, rtol=1e-3, atol=1e-4)
    # goal latent: the goal images filtered with zero controls
    x_goal = torch.as_tensor(goal_images(task, task.goal_state(), 3))
    with torch.no_grad():
        a_g, alpha_g = model.encode(x_goal)[0], model.alpha(x_goal, L_TRAIN)
    ref_goal = filterpy_means(a_g.double().numpy(), alpha_g.double().numpy(), np.zeros((2, 1)))
    np.testing.assert_allclose(policy.z_goal, ref_goal[-1], rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("batch_shape", [(), (4,), (3, 2)], ids=str)
def test_filter_step_sequence_equals_model_filter(batch_shape):
    """filter_step frame by frame over a batch equals model.filter over the whole sequence,
    alpha = 0 frames included."""
    torch.manual_seed(2)
    model = _model()
    T, d = 6, model.dynamics
    a = torch.randn(*batch_shape, T, d.a_dim)
    u = torch.randn(*batch_shape, T - 1, d.u_dim)
    alpha = torch.rand(*batch_shape, T)
    alpha[..., 2] = 0.0
    with torch.no_grad():
        post = model.filter(a, u, alpha)
        s = None
        for k in range(T):
            s = filter_step(d, s, a[..., k, :], u[..., k - 1, :] if k else None, alpha[..., k])
            torch.testing.assert_close(s.mean, post.means[..., k, :])
            torch.testing.assert_close(s.cov, post.covs[..., k, :, :])
    torch.testing.assert_close(s.h, post.state.h)


@pytest.mark.parametrize("batch_shape", [(), (4,), (3, 2)], ids=str)
def test_alpha_zero_leaves_prediction(batch_shape):
    """A frame with alpha = 0 does not move the state: the result is the prediction alone,
    while alpha = 1 moves it."""
    torch.manual_seed(1)
    d = _model().dynamics
    Dz, Da, Du = d.z_dim, d.a_dim, d.u_dim
    with torch.no_grad():
        s = filter_step(d, None, torch.randn(*batch_shape, Da), None, None)
        u, a = torch.randn(*batch_shape, Du), 5 * torch.randn(*batch_shape, Da)
        A, B, _, _ = d.step(s.mean, s.a, u, s.h)
        pred_mean, pred_cov = kalman.predict_step(s.mean, s.cov, A, B, u, d.Q)
        skipped = filter_step(d, s, a, u, torch.zeros(batch_shape))
        used = filter_step(d, s, a, u, torch.ones(batch_shape))
    assert skipped.mean.shape == (*batch_shape, Dz)
    torch.testing.assert_close(skipped.mean, pred_mean)
    torch.testing.assert_close(skipped.cov, pred_cov)
    assert (used.mean - pred_mean).abs().amax() > 1e-3


def test_no_alpha_same_schedule(task, tmp_path):
    """With and without alpha under one seed see the same corrupted frames; only the weights
    differ (1 without, eq. 13 with, the score still logged)."""
    corruption = Corruption(kind="drop", N_o=1, D=2)
    model = _model()
    r1, with_ = _episode(task, _policy(task, model), tmp_path, 8, 5, corruption, "with.mcap")
    r0, without = _episode(task, _policy(task, model, use_alpha=False), tmp_path, 8, 5,
                           corruption, "without.mcap")
    np.testing.assert_array_equal(r1.corrupted, r0.corrupted)
    assert r1.corrupted.sum() == 2
    np.testing.assert_array_equal(with_.images[0], without.images[0])
    a0 = [p for p in _payloads(without, "/alpha")]
    assert all(p["alpha"] == 1.0 and p["used"] is False for p in a0)
    assert all(p["score"] > 0 for p in a0)
    a1 = np.array([p["alpha"] for p in _payloads(with_, "/alpha")])
    dropped = r1.corrupted[:-1]
    assert a1[dropped].max() < a1[~dropped].min()  # black frames are novel: smaller weight


def test_action_repeat_holds_plan(task, tmp_path):
    """action_repeat = 2: a plan every 2 frames, its first control held for both."""
    config = _config(task, 2, planner__action_repeat=2)
    _, ep = _episode(task, _policy(task, config=config), tmp_path, n_frames=7)
    plans = _payloads(ep, "/mpc/plan")
    assert [p["step"] for p in plans] == [0, 2, 4]
    np.testing.assert_array_equal(ep.actions[0::2], ep.actions[1::2])
    np.testing.assert_allclose(ep.actions[0::2, 0], [p["u"][0][0] for p in plans])


def test_history_delays_first_plan(task, tmp_path):
    _, ep = _episode(task, _policy(task, history=3), tmp_path, n_frames=6)
    assert [p["step"] for p in _payloads(ep, "/mpc/plan")][0] == 2
    np.testing.assert_array_equal(ep.actions[:2], 0.0)


def test_solver_failure_is_logged_fallback(task):
    """A QP the solver fails on (OSQP capped at one iteration: status "maximum iterations
    reached") gives a logged fallback: zeros before any plan, then the last plan shifted."""
    config = _config(task, 3)
    failing = LatentMPC(SMOKE.model.z_dim, 1,
                        dataclasses.replace(config.planner, solver_max_iter=1))
    policy = _policy(task, config=config)
    task.reset(state=np.array([2.5, 0.0]))
    policy.reset(task)
    good = policy.mpc
    policy.mpc = failing
    with pytest.warns(RuntimeWarning, match="MPC solve failed"):
        u0, extra0 = policy.act(0, task.observe(), task.observe())
    assert extra0["/mpc/plan"]["reason"] == "solver_error" and u0.tolist() == [0.0]
    assert "status" in extra0["/mpc/plan"]["error"]
    policy.mpc = good
    task.step(u0)
    u1, extra1 = policy.act(1, task.observe(), task.observe())
    assert extra1["/mpc/plan"]["reason"] in ("converged", "stationary", "max_iters")
    policy.mpc = failing
    task.step(u1)
    with pytest.warns(RuntimeWarning, match="MPC solve failed"):
        u2, extra2 = policy.act(2, task.observe(), task.observe())
    previous = np.asarray(extra1["/mpc/plan"]["u"])
    np.testing.assert_array_equal(extra2["/mpc/plan"]["u"], np.concatenate([previous[1:],
                                                                             previous[-1:]]))
    np.testing.assert_array_equal(u2, previous[1])


def test_bad_inputs(task):
    policy = MPCPolicy(_model(), L_TRAIN, _config(task))
    with pytest.raises(ValueError, match="no goal"):
        policy.reset(task)
    policy.set_goal(goal_images(task, task.goal_state(), 2))
    policy.reset(task)
    x = task.observe()
    with pytest.raises(ValueError, match="expected finite"):
        policy.act(0, np.full_like(x, np.nan), x)
    with pytest.raises(ValueError, match="expected \\(T, 1, 64, 64\\)"):
        policy.act(0, x[:, :32], x)
    with pytest.raises(ValueError, match="uint8"):
        policy.act(0, (x * 255).astype(np.uint8), x)
    with pytest.raises(ValueError, match="needs L_train"):
        MPCPolicy(_model(), None, _config(task))
    with pytest.raises(ValueError, match="resolve the config for the task"):
        MPCPolicy(_model(), L_TRAIN, ControlConfig())


def test_cli_bounds_the_plan(checkpoint, tmp_path, capsys):
    """``planner.u_min`` / ``planner.u_max`` narrow the plan's bounds (logged and obeyed, the
    swing-up's catch planner within the same); a bad setting or a bound wider than the task's
    is a one-line error."""
    threads = torch.get_num_threads()
    try:
        assert main(["control", str(checkpoint), "--task", "pendulum", "--steps", "4",
                     "planner.horizon=3", "planner.u_min=-0.05", "planner.u_max=0.05",
                     "--out", str(tmp_path)]) == 0
        assert main(["control", str(checkpoint), "--task", "pendulum", "planner.horizon=0"]) == 2
        assert "planner.horizon must be an integer >= 1, got 0" in capsys.readouterr().err
        assert main(["control", str(checkpoint), "--task", "pendulum", "--steps", "2",
                     "planner.u_min=-5", "planner.u_max=5", "--out", str(tmp_path / "wide")]) == 2
        assert "exceed the task's" in capsys.readouterr().err
    finally:
        torch.set_num_threads(threads)
    ep = read_episode(tmp_path / "control" / "episode_00000.mcap")
    assert ep.metadata["control"]["planner"]["u_max"] == 0.05
    assert np.all(np.abs(ep.actions) <= 0.05 + 1e-9)
    assert all(np.all(np.abs(p["u"]) <= 0.05 + 1e-6) for p in _payloads(ep, "/mpc/plan"))
    # the swing-up's catch planner plans within the same bounds
    assert ep.metadata["control"]["catch"]["planner"]["u_max"] == 0.05


def test_checkpoint_of_other_task_rejected(checkpoint, capsys):
    assert main(["control", str(checkpoint), "--task", "ur10"]) == 2
    assert "trained on task 'pendulum'" in capsys.readouterr().err


# --------------------------------------------------------------------------- experiment, cost


def test_control_experiment_pairs_runs(checkpoint, tmp_path):
    rows = run_control_experiment(
        RunSpec(checkpoint, "pendulum", tmp_path, steps=4, seed=1, progress=False),
        ExperimentSpec(trials=np.array([[2.5, 0.0]]), classes=((1, 2),), repeats=2),
        _settings("pendulum"))
    assert len(rows) == 4 and [r["use_alpha"] for r in rows] == [True, False, True, False]
    assert rows[0]["seed"] == rows[1]["seed"] != rows[2]["seed"]
    eps = [read_episode(r["path"]) for r in rows]
    for i in (0, 2):
        assert eps[i].metadata["use_alpha"] and not eps[i + 1].metadata["use_alpha"]
        np.testing.assert_array_equal(eps[i].images[0], eps[i + 1].images[0])
        labels = [[p["kind"], p["rect"]] for p in _payloads(eps[i], "/camera/corruption")]
        assert labels == [[p["kind"], p["rect"]] for p in _payloads(eps[i + 1],
                                                                    "/camera/corruption")]
    for r, ep in zip(rows, eps):
        assert r["cost"] == pytest.approx(float(tracking_cost(ep.states, [0.0, 0.0], [0], [0])))
    assert (tmp_path / "control" / "experiment.json").exists()
    assert (tmp_path / "figures" / "tracking_costs.png").stat().st_size > 0
    section = json.loads((tmp_path / "results" / "control.json").read_text())
    (row,) = section["tables"][0]["rows"]
    with_, without = ([r["cost"] for r in rows if r["use_alpha"] is flag] for flag in (True, False))
    assert row[0] == "N_o=1, D=2" and row[1] == 2
    assert row[2] == pytest.approx(np.mean(with_)) and row[4] == pytest.approx(np.mean(without))


def test_tracking_cost_against_loop():
    rng = np.random.default_rng(0)
    states, goal = rng.normal(size=(3, 7, 4)), rng.normal(size=(3, 4))
    ref = np.array([sum(np.sum((goal[b, :2] - states[b, k, :2]) ** 2) for k in range(7))
                    for b in range(3)])
    np.testing.assert_allclose(tracking_cost(states, goal, dims=[0, 1]), ref)
    coords = [{"position": True, "periodic": False}] * 2 + [{"position": False, "periodic": False}] * 2
    assert cost_spec(coords) == ([0, 1], [])


def test_tracking_cost_wraps_angles():
    dims, periodic = cost_spec([{"position": True, "periodic": True},
                                {"position": False, "periodic": False}])
    assert (dims, periodic) == ([0], [0])
    states = np.array([[np.pi - 0.1, 3.0], [-np.pi + 0.1, 0.0]])
    cost = tracking_cost(states, [-np.pi + 0.05, 0.0], dims, periodic)
    assert float(cost) == pytest.approx(0.15 ** 2 + 0.05 ** 2)
    with pytest.raises(ValueError, match="same Ds"):
        tracking_cost(states, [0.0], dims)


# --------------------------------------------------------------------------- closed loop


class _PixelRegression(torch.nn.Module):
    """A linear encoder ``a = W^T vec(x) + b`` fitted by ridge regression from UR10 renders to
    the joint angles: a known measurement model, so the loop's behaviour is predictable."""

    def __init__(self, task, n=300, seed=0):
        from lgssm_ppl.tasks.ur10 import WORKSPACE_HIGH, WORKSPACE_LOW

        super().__init__()
        q = np.random.default_rng(seed).uniform(WORKSPACE_LOW, WORKSPACE_HIGH, size=(n, 2))
        X = []
        for qi in q:
            task.reset(state=np.r_[qi, 0.0, 0.0])
            X.append(task.observe().ravel())
        X = np.asarray(X, np.float64)
        mx, mq = X.mean(0), q.mean(0)
        Xc = X - mx
        # dual ridge solution W = Xc^T (Xc Xc^T + lam I)^{-1} (q - mq), n << pixels
        K = Xc @ Xc.T
        W = Xc.T @ np.linalg.solve(K + 1e-2 * np.trace(K) / n * np.eye(n), q - mq)
        self.W = torch.nn.Parameter(torch.tensor(W, dtype=torch.float32))
        self.b = torch.nn.Parameter(torch.tensor(mq - mx @ W, dtype=torch.float32))

    def forward(self, x):
        a = x.flatten(-3) @ self.W + self.b
        return a, torch.full_like(a, 1e-2)


@pytest.mark.parametrize("cost", ["measurement", "latent"])
def test_closed_loop_reaches_goal_ur10(tmp_path, cost):
    """UR10 from pixels with a known latent system: z = (q2, q3) measured by a pixel
    regression, z_{k+1} = z_k + 0.5 s * u_k (velocity commands held 0.5 s). From start
    configurations around the goal the loop reaches the goal image's pose and stays there."""
    task = TASKS.create("ur10")
    try:
        config = dataclasses.replace(SMOKE.model, z_dim=2, a_dim=2, u_dim=2, dynamics="constant",
                                     encoder="mlp", decoder="mlp", Q_init=1e-4, R_init=1e-3)
        model = LatentDynamicsModel(config, encoder=_PixelRegression(task, n=200))
        with torch.no_grad():
            d = model.dynamics
            d.A_bases[0], d.B_bases[0] = torch.eye(2), task.control_period * torch.eye(2)
            d.C_bases[0] = torch.eye(2)
        policy = MPCPolicy(model, None, control_recipe("ur10").override([f"cost={cost}"])
                           .for_task(task), use_alpha=False)
        goal = task.goal_state()
        dims, _ = cost_spec([c.to_dict() for c in task.coordinates])
        for i, start in enumerate(task.start_configurations()[::2]):
            policy.set_goal(goal_images(task, goal, 3))
            with warnings.catch_warnings():
                warnings.simplefilter("error", ActionClipWarning)
                r = run_episode(task, policy, 25, tmp_path / f"{i}.mcap", i, start_state=start)
            idle = float(tracking_cost(np.repeat(start[None], 25, 0), goal, dims))
            assert float(tracking_cost(r.states, goal, dims)) < 0.2 * idle
            assert np.abs(r.states[-5:, :2] - goal[:2]).max() < 0.03
    finally:
        task.close()


def test_pendulum_experiment_runs_balance_trials_with_and_without_alpha(checkpoint, tmp_path,
                                                                        capsys):
    threads = torch.get_num_threads()
    try:
        assert main(["control", str(checkpoint), "--task", "pendulum", "--experiment",
                     "--trials", "2", "--repeats", "1", "--classes", "1x1", "--steps", "3",
                     "planner.horizon=3", "planner.initial_plans=1", "--out", str(tmp_path)]) == 0
    finally:
        torch.set_num_threads(threads)
    out, err = capsys.readouterr()
    assert "--experiment runs task pendulum_balance (task pendulum's experiment_task)" in err
    assert f"box plots: {tmp_path / 'figures' / 'tracking_costs.png'}" in err
    rows = json.loads((tmp_path / "control" / "experiment.json").read_text())["rows"]
    assert len(rows) == 4 and {r["trial"] for r in rows} == {0, 1}
    balance = TASKS.create("pendulum_balance", image_size=SMOKE.model.image_size)
    try:
        starts = balance.trial_starts(2, seed=0)
    finally:
        balance.close()
    for r in rows:  # each trial starts from its drawn lead-in state, with and without alpha
        ep = read_episode(r["path"])
        np.testing.assert_allclose(ep.states[0], starts[r["trial"]], atol=1e-9)
        assert ep.metadata["use_alpha"] is r["use_alpha"]
    falls = out.splitlines()[out.splitlines().index("") + 2].split()
    assert falls[:2] == ["1", "1"]
    assert [int(v) for v in falls[2:4]] == [sum(r["fell"] for r in rows if r["use_alpha"] is f)
                                            for f in (True, False)]
    # a task option reaches the task: a longer lead-in starts each trial further back
    capsys.readouterr()
    assert main(["control", str(checkpoint), "--task", "pendulum_balance", "--experiment",
                 "--trials", "1", "--repeats", "1", "--classes", "1x1", "--steps", "2",
                 "planner.horizon=3", "planner.initial_plans=1", "--option", "lead_in=5",
                 "--out", str(tmp_path / "lead5")]) == 0
    longer = json.loads((tmp_path / "lead5" / "control" / "experiment.json").read_text())["rows"]
    balance5 = TASKS.create("pendulum_balance", image_size=SMOKE.model.image_size, lead_in=5)
    try:
        ep = read_episode(longer[0]["path"])
        np.testing.assert_allclose(ep.states[0], balance5.trial_starts(1)[0], atol=1e-9)
        assert ep.metadata["task_options"] == {"lead_in": 5} and ep.metadata["control"]["history"] == 6
    finally:
        balance5.close()
    assert main(["control", str(checkpoint), "--task", "pendulum_balance", "--episodes", "1",
                 "--option", "image_size=32", "--out", str(tmp_path / "bad")]) == 2
    assert "task option image_size=32: the model sees 64x64 frames" in capsys.readouterr().err
    with pytest.raises(ValueError, match="neither start_configurations"):
        run_control_experiment(RunSpec(checkpoint, "pendulum", tmp_path, progress=False))


def test_cli_experiment_table(checkpoint, tmp_path, capsys):
    threads = torch.get_num_threads()
    try:
        assert main(["control", str(checkpoint), "--task", "pendulum", "--experiment",
                     "--classes", "2-2"]) == 2
    finally:
        torch.set_num_threads(threads)
    assert "N_oxD pairs" in capsys.readouterr().err
    rows = [{"N_o": 1, "D": 2, "use_alpha": flag, "cost": cost, "hold_cost": hold,
             "position_units": ["rad"]}
            for flag, cost, hold in ((True, 1.0, 5.0), (False, 3.0, 5.0), (True, 4.0, 7.0),
                                     (False, 2.5, 7.0))]
    table = format_experiment(rows).splitlines()
    # medians 2.5 / 2.75, means 2.5 / 2.75, one win of two, holding the start 6
    assert table[1].split() == ["1", "2", "2", "2.5000", "2.7500", "2.5000", "2.7500", "0.50",
                                "6.0000"]
    assert table[-1] == "units: tracking costs in rad^2"


def test_measurement_cost_weighs_the_goal_measurement(task):
    """cost='measurement' plans on a = C_g z: its QP cost of a plan equals the latent QP's with
    Q = C_g^T C_g + 1e-3 I, which is what a direct LatentMPC with that Q returns."""
    model = _model()
    policy = _policy(task, model=model, cost="measurement")
    x = torch.tensor(goal_images(task, task.goal_state(), 3))[None]
    with torch.no_grad():
        a, _ = model.encode(x)
        alpha = model.alpha(x, L_TRAIN)  # the goal frames are weighed like observations
        C = model.filter(a, torch.zeros(1, 2, model.config.u_dim), alpha).C[0, -1]
        C = C.double().numpy()
    np.testing.assert_allclose(policy.mpc.Q, C.T @ C + 1e-3 * np.eye(C.shape[1]), rtol=1e-6)
    latent = _policy(task, model=model, cost="latent")
    np.testing.assert_array_equal(latent.mpc.Q, np.eye(model.config.z_dim))
    with pytest.raises(ValueError, match="cost: expected one of latent, measurement"):
        _policy(task, model=model, cost="pixels")


def test_gated_novelty_in_the_loop_matches_filter_images(task, tmp_path):
    """With the default gated plugin (``combined``: per-frame scores and the innovation gate),
    the α the controller logs frame by frame equals :meth:`filter_images` on the same frames and
    controls: the online filter judges each frame against the same one-step prediction."""
    from lgssm_ppl.novelty import NoveltyCalibration

    model = _model(novelty="combined")
    Da = model.config.a_dim
    model.novelty_calibration = NoveltyCalibration(
        L_train=L_TRAIN, quantile=0.99, recon=L_TRAIN, scale=4.0, scale_mean=[0.0] * Da,
        scale_precision=np.eye(Da).tolist(), innovation=0.05, innovation_first=0.05, frames=1)
    policy = _policy(task, model)
    rollout = run_episode(task, policy, 6, tmp_path / "gated.mcap", 3, None, start_state=np.array([2.5, 0.0]))
    ep = read_episode(rollout.path)
    logged = np.array([p["alpha"] for p in _payloads(ep, ALPHA_TOPIC)])
    x = torch.as_tensor(ep.images[None, : len(logged), None].astype(np.float32) / 255.0)
    u = torch.as_tensor(ep.actions[None, : len(logged) - 1].astype(np.float32))
    with torch.no_grad():
        _, alpha = model.filter_images(x, u)
    np.testing.assert_allclose(logged, alpha[0].numpy(), rtol=1e-4, atol=1e-6)
    assert (logged < 1).any(), "a tight gate must down-weight some frame, or the test checks nothing"


def test_control_rows_say_whether_the_start_could_be_balanced(checkpoint, task, tmp_path, capsys):
    """An upright goal from a start outside the recoverable set is reported as infeasible, judged
    on the logged first state; the printed table says so for balance rows, and prints the
    swing-up return instead for the plain task (a swing-up starts outside the set)."""
    rows = run_control(RunSpec(checkpoint, "pendulum", tmp_path, episodes=2, steps=2, seed=3,
                               progress=False), _settings("pendulum", history=1))
    for r in rows:
        first = read_episode(r["path"]).states[0]
        assert r["start_recoverable"] is task.recoverable(first)
        assert r["control_kind"] == "swingup" and r["return_max"] == 6
    table = format_table(rows)
    assert ("swing-up: return (dm-control's reward: physics steps within 8 deg of upright)"
            in table and "of at most 6" in table and "infeasible start" not in table)
    balance = [dict(r, control_kind="balance") for r in rows]
    table = format_table(balance)
    n_bad = sum(not r["start_recoverable"] for r in rows)
    assert f"{n_bad} of 2 starts cannot be recovered" in table
    assert table.count("infeasible start") == n_bad
    # the falls come with their Wilson interval, the time upright with a bootstrap one
    from lgssm_ppl.metrics import proportion_ci

    fell = sum(bool(r["fell"]) for r in balance)
    ci = proportion_ci(fell, 2)
    assert (f"{fell} of 2 episodes fell (|angle| > pi/2; {100 * ci.mean:.0f} %, 95 % CI "
            f"{100 * ci.low:.0f}-{100 * ci.high:.0f} %)") in table


def test_controlled_prediction_filters_what_was_seen_and_predicts_under_the_applied_controls(
        checkpoint, tmp_path):
    from lgssm_ppl.checkpoint import load_checkpoint
    rows = run_control(RunSpec(checkpoint, "pendulum", tmp_path, episodes=1, steps=6, seed=2,
                               corruption=Corruption(kind="obstruction", N_o=1, D=1),
                               progress=False), _settings("pendulum", history=2))
    assert (tmp_path / "prediction_strip.png").stat().st_size > 0
    ep = read_episode(rows[0]["path"])
    model, _ = load_checkpoint(checkpoint)
    truth, frames, alpha = controlled_prediction(model, ep, n_init=2, horizon=4)
    np.testing.assert_array_equal(truth, ep.clean_images[:6] / 255.0)  # the clean frames
    assert frames.shape == truth.shape and alpha.shape == (2,)
    # the reference: the eq.-13 weights of the seen frames, the plain filter, the model's rollout
    x = torch.from_numpy(ep.images[:2].astype(np.float32) / 255.0)[None, :, None]
    u = torch.from_numpy(ep.actions[:5].astype(np.float32))[None]
    with torch.no_grad():
        a, _ = model.encode(x)
        want_alpha = model.alpha(x, L_TRAIN)
        post = model.filter(a, u[:, :1], want_alpha)
        want = model.predict(post, u[:, 1:]).images[0, :, 0].clamp(0, 1).numpy()
    np.testing.assert_allclose(alpha, want_alpha[0].numpy(), rtol=1e-5)
    np.testing.assert_allclose(frames[2:], want, atol=1e-5)
    # other controls after the filtered frames change the prediction, not the filtered part
    ep.actions[1:] = -ep.actions[1:] + 0.5
    _, other, _ = controlled_prediction(model, ep, n_init=2, horizon=4)
    np.testing.assert_allclose(other[:2], frames[:2], atol=1e-6)
    assert np.abs(other[2:] - frames[2:]).max() > 1e-4
    with pytest.raises(ValueError, match="cannot hold 2 filtered \\+ 9 predicted"):
        controlled_prediction(model, ep, n_init=2, horizon=9)


def test_a_torque_limit_the_model_was_not_trained_with_is_rejected(checkpoint, tmp_path, capsys):
    """The training data's torque limit is recorded in the checkpoint (from its episodes'
    metadata); controlling a task with another limit is a clear error (the model has never seen
    those controls), the same limit runs, and the CLI says the setting is not the benchmark's."""
    from lgssm_ppl.dataset import data_record, episode_files
    from lgssm_ppl.rollout import collect

    collect("pendulum", 1, tmp_path / "strong", n_frames=3, workers=1,
            task_options={"image_size": 16, "torque_limit": 2})
    record = data_record(tmp_path / "strong", episode_files(tmp_path / "strong"))
    assert record["task_options"] == {"image_size": 16, "torque_limit": 2} and record["files"] == 1
    # a checkpoint with no data record (trained before the option existed) counts as 1 N m
    with pytest.raises(ValueError, match="trained on data collected with torque_limit=1, but "
                                         "this task has 2"):
        run_control(RunSpec(checkpoint, "pendulum_balance", tmp_path / "a", episodes=1, steps=1,
                            task_options={"torque_limit": 2}, progress=False))
    strong = tmp_path / "strong.pt"
    paper = dataclasses.replace(SMOKE, model=dataclasses.replace(SMOKE.model, novelty="paper"))
    save_checkpoint(strong, _model(), paper, step=0, epoch=0, L_train=L_TRAIN, data=record)
    rows = run_control(RunSpec(strong, "pendulum_balance", tmp_path / "b", episodes=1, steps=2,
                               task_options={"torque_limit": 2}, progress=False),
                       _settings("pendulum_balance", planner__initial_plans=1))
    assert read_episode(rows[0]["path"]).metadata["task_options"] == {"torque_limit": 2}
    assert main(["control", str(strong), "--task", "pendulum_balance", "--episodes", "1",
                 "--steps", "1", "--out", str(tmp_path / "c")]) == 2
    assert "trained on data collected with torque_limit=2, but this task has 1" in \
        capsys.readouterr().err
    assert main(["control", str(strong), "--task", "pendulum_balance", "--episodes", "1",
                 "--steps", "1", "planner.horizon=3", "--option", "torque_limit=2",
                 "--out", str(tmp_path / "d")]) == 0
    assert "is not task pendulum_balance's own bound (1)" in capsys.readouterr().err


@pytest.mark.parametrize("ratio, floor", [
    (ViewConfig().manifold_ratio, ViewConfig().manifold_floor), (1.0, 0.0), (0.0, 0.0)])
def test_mirror_policy_is_equivariant_and_plans_in_the_view_the_model_explains_better(
        task, ratio, floor):
    """views.mirror=true: fed the mirrored frames, the policy applies exactly the negated controls (each
    view's filter sees what the other view's saw before); it plans in the view whose last 4
    log-likelihood terms sum higher, each frame k's predicted open loop from frame k - 3 (one
    step before frame 3; both from model.filter on the whole prefix, alpha 0 between), unless
    that view's frames predicted 10 ahead at zero control reconstruct ``ratio`` times worse
    than the other's and ``floor`` times worse than L_train (largest eq.-13 error; ratio 0: no
    such check); it is refused for a task that is not mirror-symmetric."""
    from lgssm_ppl.mcap_log import PLAN_TOPIC

    model = _model()
    policies = [_policy(task, model=model, history=2, views__mirror=True, use_alpha=False,
                        views__manifold_ratio=ratio, views__manifold_floor=floor)
                for _ in range(2)]
    rng = np.random.default_rng(0)
    task.reset(state=np.array([0.4, 1.0]))
    frames, pushes = [], rng.uniform(-1.0, 1.0, 9)
    for p in pushes:
        frames.append(task.observe())
        task.step(np.array([p]))
    runs = []
    for flip, policy in zip((False, True), policies):
        policy.reset(task)
        us, views, recs = [], [], []
        for k, f in enumerate(frames):
            x = np.ascontiguousarray(f[..., ::-1]) if flip else f
            u, extra = policy.act(k, x, x)
            us.append(u)
            if PLAN_TOPIC in extra:
                views.append(extra[PLAN_TOPIC]["view"])
                recs.append(extra[PLAN_TOPIC].get("view_rec"))
        runs.append((np.array(us), views, recs))
    np.testing.assert_array_equal(runs[1][0], -runs[0][0])
    assert runs[1][1] == [-v for v in runs[0][1]] and len(runs[0][1]) == len(frames) - 1
    assert set(runs[0][1]) == {1.0, -1.0}  # this sequence switches view: the warm start follows

    # the view of each plan of the first run, from the batch filter's log-marginals
    x = torch.as_tensor(np.stack(frames))
    u = torch.as_tensor(runs[0][0][:-1, None, :].astype(np.float32)).squeeze(1)[None]

    def log_marginal(view, n, skip=()):
        if n <= 0:
            return 0.0
        xs = x[:n].flip(-1) if view < 0 else x[:n]
        alpha = torch.ones(1, n)
        alpha[0, list(skip)] = 0.0  # alpha = 0: the frame's term is 0, the state only predicted
        with torch.no_grad():
            a = model.encode(xs)[0]
            return float(model.filter(a[None], view * u[:, :n - 1], alpha).log_marginal[0])

    def open_loop(view, j, m=ViewConfig().lookahead):
        # frame j's log-likelihood predicted from the filter at frame j - m
        return log_marginal(view, j + 1, range(j - m + 1, j)) - log_marginal(view, j - m + 1)

    def predicted_reconstruction(view, n, horizon=ViewConfig().manifold_horizon):
        # the largest reconstruction error of the frames predicted at zero control after frame n-1
        xs = x[:n].flip(-1) if view < 0 else x[:n]
        with torch.no_grad():
            post = model.filter(model.encode(xs)[0][None], view * u[:, :n - 1])
            images = model.predict(post, torch.zeros(1, horizon, 1)).images
            return float(model.reconstruction_error(images).max())

    m = ViewConfig().lookahead
    assert m == 3
    checked = 0
    for k in range(1, len(frames)):
        if k < m:  # the one-step terms of the last 4 frames
            recent = {v: log_marginal(v, k + 1) - log_marginal(v, k + 1 - 4) for v in (1.0, -1.0)}
        else:
            recent = {v: sum(open_loop(v, j) for j in range(max(m, k - 3), k + 1))
                      for v in (1.0, -1.0)}
        view = 1.0 if recent[1.0] >= recent[-1.0] else -1.0
        rec = runs[0][2][k - 1]
        if ratio:
            want = [predicted_reconstruction(v, k + 1) for v in (1.0, -1.0)]
            np.testing.assert_allclose(rec, want, rtol=1e-4)
            mine, other = (want[0], want[1]) if view > 0 else (want[1], want[0])
            if mine > ratio * other and mine > floor * L_TRAIN:
                view, checked = -view, checked + 1
        else:
            assert rec is None  # no check, nothing logged
        assert runs[0][1][k - 1] == view, k
    if (ratio, floor) == (1.0, 0.0):  # strict enough to decide some plans of this sequence
        assert checked > 0

    ur10 = TASKS.create("ur10", image_size=SMOKE.model.image_size)
    try:
        with pytest.raises(ValueError, match="views.mirror=true needs a task whose mirror"):
            arm = LatentDynamicsModel(dataclasses.replace(SMOKE.model, u_dim=ur10.action_dim,
                                                          novelty="paper"))
            _policy(ur10, model=arm, views__mirror=True).reset(ur10)
    finally:
        ur10.close()


def test_cli_mirror_logs_the_view_and_applies_what_it_logs(checkpoint, tmp_path):
    """``lgssm control``: on pendulum_balance the mirror policy is the default
    (``views.mirror=false`` turns it off; the swing-up's default is off, ``views.mirror=true``
    turns it on);
    the episode says which; every plan carries its view, and the logged plan is in the applied
    controls' frame (its first control is the one applied)."""
    threads = torch.get_num_threads()
    balance = ["control", str(checkpoint), "--task", "pendulum_balance", "planner.horizon=3"]
    swing = ["control", str(checkpoint), "--task", "pendulum", "--steps", "2", "planner.horizon=3"]
    try:
        assert main([*balance, "--steps", "8", "--out", str(tmp_path)]) == 0
        assert main([*balance, "--steps", "4", "views.mirror=false",
                     "--out", str(tmp_path / "plain")]) == 0
        assert main([*swing, "--out", str(tmp_path / "swing")]) == 0
        assert main([*swing, "views.mirror=true", "--out", str(tmp_path / "swing_m")]) == 0
    finally:
        torch.set_num_threads(threads)
    mirror = lambda ep: ep.metadata["control"]["views"]["mirror"]  # noqa: E731
    assert mirror(read_episode(tmp_path / "swing_m" / "control" / "episode_00000.mcap"))
    for sub in ("plain", "swing"):
        plain = read_episode(tmp_path / sub / "control" / "episode_00000.mcap")
        assert mirror(plain) is False
        assert all(p["view"] == 1.0 for p in _payloads(plain, "/mpc/plan"))
    ep = read_episode(tmp_path / "control" / "episode_00000.mcap")
    assert mirror(ep) is True
    plans = _payloads(ep, "/mpc/plan")
    assert len(plans) == 8 - 3 and all(p["view"] in (1.0, -1.0) for p in plans)  # lead-in 3
    for p in plans:
        np.testing.assert_allclose(ep.actions[p["step"]], np.asarray(p["u"])[0], atol=1e-6)


def _pushed_frames(task, start, n, seed):
    """``n`` frames of ``task`` from ``start`` under uniform random pushes in [-1, 1]."""
    rng = np.random.default_rng(seed)
    task.reset(state=np.array(start, dtype=float))
    frames = []
    for p in rng.uniform(-1.0, 1.0, n):
        frames.append(task.observe())
        task.step(np.array([p]))
    return frames


def _gate_distances(model, task, frames):
    """Each frame's catch gate, recomputed: the blurred image distance (ImageGoalCost) of its
    encoder mean's decoded frame to the goal frame; and the goal window."""
    goal = goal_images(task, task.goal_state(), 3)
    with torch.no_grad():
        a = model.encode(torch.as_tensor(np.stack(frames)))[0].double().numpy()
    gate = ImageGoalCost(model.decode, torch.as_tensor(goal[-1]), a.shape[1])
    return np.array([gate.value(ai[None]) for ai in a])


@pytest.mark.parametrize("mirror", [False, True])
def test_filter_window_plans_from_the_batch_filter_over_the_last_frames(task, mirror):
    """``filter_window=W``: every plan starts from ``model.filter`` over the last W frames the
    policy saw (their encoder means, the weights the online filter used, the controls between
    them), from the initial prior, in the view it plans in; a window longer than the episode
    gives the plans of the full filter exactly; the online filter still runs on every frame
    (``/latent`` is the full filter's)."""
    from lgssm_ppl.mcap_log import LATENT_TOPIC, PLAN_TOPIC

    model = _model()
    W = 3
    frames = _pushed_frames(task, [0.4, 1.0], 8, seed=1)

    def run(window):
        policy = _policy(task, model=model, history=2, use_alpha=True, views__mirror=mirror,
                         filter_window=window)
        policy.reset(task)
        us, plans, latents, alphas = [], [], [], []
        for k, f in enumerate(frames):
            u, extra = policy.act(k, f, f)
            us.append(u)
            latents.append(extra[LATENT_TOPIC]["mean"])
            alphas.append(extra[ALPHA_TOPIC]["alpha"])
            if PLAN_TOPIC in extra:
                plans.append(extra[PLAN_TOPIC])
        return np.array(us), plans, np.array(latents), np.array(alphas)

    full, long_window, short = run(None), run(len(frames) + 2), run(W)
    np.testing.assert_array_equal(long_window[0], full[0])
    np.testing.assert_array_equal(short[2][:2], full[2][:2])  # the same online filter until
    # the controls differ
    assert not np.allclose(short[0], full[0])  # a window of 3 frames plans otherwise
    x = torch.as_tensor(np.stack(frames))
    u_applied = torch.as_tensor(short[0].astype(np.float32))
    for plan in short[1]:
        k = plan["step"]
        view = plan["view"]
        lo = max(0, k - W + 1)
        xs = x[lo:k + 1].flip(-1) if view < 0 else x[lo:k + 1]
        with torch.no_grad():
            a = model.encode(xs)[0]
            # the weights the online filter used: the logged alpha of the seen view; the
            # mirrored view's own eq.-13 weights (this model's "paper" novelty has no gate)
            w = (torch.as_tensor(short[3][lo:k + 1], dtype=torch.float32) if view > 0
                 else model.alpha(xs, L_TRAIN))
            post = model.filter(a[None], view * u_applied[None, lo:k], w[None])
        np.testing.assert_allclose(plan["z"][0], post.means[0, -1].numpy(), rtol=1e-4,
                                   atol=1e-5)


@pytest.mark.parametrize("window", [0, -2, 2.5, True, "20"])
def test_filter_window_that_cannot_work_is_refused(window):
    with pytest.raises(ValueError, match="filter_window: expected none \\(every frame\\) or an"):
        ControlConfig(filter_window=window)


def test_catch_hands_the_plan_to_the_balancing_planner_near_the_goal_frame(task):
    """``catch``: a plan is the catch planner's exactly while the frame just seen is near the
    goal frame (the blurred image distance of its encoder mean's decoded frame below
    ``enter``, until above ``leave``), recomputed here with ImageGoalCost from the frames;
    catch plans have the catch config's horizon, main plans the main config's; the episode's
    controls stay in bounds; bad settings are refused."""
    from lgssm_ppl.mcap_log import PLAN_TOPIC

    model = _model()
    frames = _pushed_frames(task, [0.6, -2.0], 12, seed=2)
    d = _gate_distances(model, task, frames)
    enter, leave = np.quantile(d, 0.4), np.quantile(d, 0.7)
    policy = _policy(task, model=model, horizon=4, history=2, use_alpha=False,
                     catch__enabled=True, catch__enter=float(enter), catch__leave=float(leave),
                     catch__filter_window=2, catch__planner__horizon=2,
                     catch__planner__R_mpc=0.5, catch__planner__initial_plans=6)
    policy.reset(task)
    modes, lengths, us = [], [], []
    for k, f in enumerate(frames):
        u, extra = policy.act(k, f, f)
        us.append(u)
        assert task.action_low[0] <= u[0] <= task.action_high[0]
        if PLAN_TOPIC in extra:
            plan = extra[PLAN_TOPIC]
            np.testing.assert_allclose(plan["gate"], d[k], rtol=1e-5)
            modes.append(plan["mode"])
            lengths.append(len(plan["u"]))
            # main plans from the filter over every frame, catch plans over the last 2
            lo = k - 1 if plan["mode"] == "catch" else 0
            x_k = torch.as_tensor(np.stack(frames[lo:k + 1]))
            u_k = torch.as_tensor(np.array(us[lo:k], dtype=np.float32))[None]
            with torch.no_grad():
                post = model.filter(model.encode(x_k)[0][None], u_k)
            np.testing.assert_allclose(plan["z"][0], post.means[0, -1].numpy(), rtol=1e-4,
                                       atol=1e-5)
    want, catching = [], False
    for k in range(1, len(frames)):
        catching = d[k] <= leave if catching else d[k] < enter
        want.append("catch" if catching else "main")
    assert modes == want and {"catch", "main"} <= set(modes)
    assert lengths == [2 if m == "catch" else 4 for m in modes]

    with pytest.raises(ValueError, match="catch.leave: expected a distance >= catch.enter"):
        CatchConfig(enabled=True, enter=5.0, leave=1.0)
    with pytest.raises(ValueError, match="catch.enter: expected a positive number"):
        CatchConfig(enabled=True, enter=-1.0, leave=1.0)
    with pytest.raises(ValueError, match="catch.enter: expected a positive number"):
        CatchConfig(enabled=True, leave=1.0)  # an enabled catch needs both distances
    with pytest.raises(ValueError, match="catch.filter_window: expected none or an integer"):
        CatchConfig(enter=1.0, leave=2.0, filter_window=0)
    with pytest.raises(ValueError, match="catch.planner: expected an MPCConfig"):
        CatchConfig(planner={"horizon": 3})
    with pytest.raises(ValueError, match="catch.planner.Q_mpc: expected a scalar"):
        CatchConfig(planner=MPCConfig(Q_mpc=(1.0, 2.0)))
    # its bounds are the main planner's: others are refused when an episode starts
    narrow = _config(task, 4, history=2, catch__enabled=True, catch__enter=1.0,
                     catch__leave=2.0, catch__planner__u_max=0.5, catch__planner__u_min=-0.5)
    with pytest.raises(ValueError, match="catch.planner: its bounds .* must be the main"):
        _policy(task, model=model, config=narrow).reset(task)


def test_cli_swingup_catches_by_default_and_the_balance_task_has_no_catch(checkpoint, tmp_path,
                                                                           capsys):
    """``lgssm control --task pendulum`` (the swing-up) plans from the last 16 frames with the
    catch planner on (the episode's metadata says so; every plan logs its mode);
    ``catch.enabled=false filter_window=none`` is the swing-up planner over every frame;
    ``catch.enabled=true`` on a task whose recipe has no catch distances is a clear error."""
    threads = torch.get_num_threads()
    swing = ["control", str(checkpoint), "--task", "pendulum", "--steps", "3",
             "planner.horizon=3"]
    try:
        assert main([*swing, "--out", str(tmp_path / "on")]) == 0
        assert main([*swing, "catch.enabled=false", "filter_window=none",
                     "--out", str(tmp_path / "off")]) == 0
        rc = main(["control", str(checkpoint), "--task", "pendulum_balance", "--steps", "3",
                   "catch.enabled=true", "--out", str(tmp_path / "bal")])
    finally:
        torch.set_num_threads(threads)
    on = read_episode(tmp_path / "on" / "control" / "episode_00000.mcap")
    off = read_episode(tmp_path / "off" / "control" / "episode_00000.mcap")
    on_c, off_c = (ep.metadata["control"] for ep in (on, off))
    assert on_c["filter_window"] == 16 and on_c["catch"]["enter"] == 7.2
    assert on_c["catch"]["planner"]["horizon"] == 15 and on_c["catch"]["enabled"] is True
    assert on_c["catch"]["filter_window"] == 4
    assert all(p["mode"] in ("catch", "main") for p in _payloads(on, "/mpc/plan"))
    assert off_c["filter_window"] is None and off_c["catch"]["enabled"] is False
    assert all("mode" not in p for p in _payloads(off, "/mpc/plan"))
    assert rc == 2 and "catch.enter: expected a positive number" in capsys.readouterr().err
    try:
        rc = main([*swing, "filter_window=-3", "--out", str(tmp_path / "neg")])
    finally:
        torch.set_num_threads(threads)
    assert rc == 2 and "filter_window: expected none (every frame)" in capsys.readouterr().err
