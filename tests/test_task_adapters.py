"""Tasks by name: ``dmc:DOMAIN-TASK`` and ``gym:ENV_ID`` against the simulators' own readings.

The dm-control adapter is compared with ``suite.load`` stepped with the same controls (state
and reward), the Gymnasium adapter with ``gymnasium.make`` reset with the same seed (its
observation, reward and frame); both go through collect, inspect and a smoke training by name.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from lgssm_ppl.cli import main as cli_main
from lgssm_ppl.plugins import TASKS, UnknownPluginError, observation_task

CARTPOLE = "dmc:cartpole-swingup"
PENDULUM = "gym:Pendulum-v1"


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module")
def cartpole():
    task = TASKS.create(CARTPOLE, image_size=16, action_repeat=2)
    yield task
    task.close()


def test_dmc_steps_as_the_suite_with_its_state_and_reward(cartpole):
    """Same seed, same controls: the adapter's state and summed reward are the suite's own
    environment's, stepped action_repeat control steps per task step."""
    from dm_control import suite

    task = cartpole
    env = suite.load("cartpole", "swingup", task_kwargs={"random": 7})
    try:
        assert task.state_names == ("slider", "hinge_1", "slider_vel", "hinge_1_vel")
        assert [c.unit for c in task.coordinates] == ["m", "rad", "m/s", "rad/s"]
        assert [c.periodic for c in task.coordinates] == [False, True, False, False]
        assert task.control_period == pytest.approx(2 * env.control_timestep())
        task.reset(seed=7)
        env.reset()
        policy = task.exploration_policy(np.random.default_rng(0))
        for k in range(12):
            u = policy(k)
            task.step(u)
            reward = sum(env.step(u).reward for _ in range(2))
            assert task.step_reward() == pytest.approx(reward, abs=1e-12)
            truth = env.physics.get_state()
            np.testing.assert_allclose(task.state()[[0, 2, 3]], truth[[0, 2, 3]], atol=1e-12)
            assert abs(_wrap(task.state()[1] - truth[1])) < 1e-12
            assert -np.pi <= task.state()[1] < np.pi
    finally:
        env.close()


def test_dmc_state_sets_and_camera_chooses_the_view(cartpole):
    """A given state is the physics state afterwards (the control goal is set so); the
    suite's other camera, by name, shows another view of the same state."""
    task = cartpole
    goal = task.goal_state()
    np.testing.assert_array_equal(goal, np.zeros(4))  # upright, centred, at rest
    moved = np.array([0.5, 0.3, 0.0, 0.0])
    task.reset(state=moved)
    np.testing.assert_allclose(task.state(), moved, atol=1e-12)
    frame0 = task.render()
    assert frame0.shape == (16, 16) and frame0.dtype == np.uint8
    task.reset(state=goal)
    assert not np.array_equal(task.render(), frame0)  # the cart and pole show
    other = TASKS.create(CARTPOLE, image_size=16, camera="lookatcart")
    try:
        other.reset(state=moved)
        assert not np.array_equal(other.render(), frame0)
    finally:
        other.close()
    with pytest.raises(ValueError, match="fixed, lookatcart"):
        TASKS.create(CARTPOLE, image_size=16, camera=5)


def test_gym_pendulum_matches_gymnasiums_observation_reward_and_frame():
    """Same seed, same torques: the state (theta, thetadot) is Gymnasium's observation (cos,
    sin, thetadot), the reward its reward; the frame is the area mean of its rgb render in
    BT.601 gray (500 px to 20: 25x25 blocks)."""
    import gymnasium

    from lgssm_ppl.tasks.base import LUMA

    task = TASKS.create(PENDULUM, image_size=20)
    env = gymnasium.make("Pendulum-v1", render_mode="rgb_array")
    try:
        assert (task.action_low.tolist(), task.action_high.tolist()) == ([-2.0], [2.0])
        assert task.control_period == pytest.approx(0.05)
        task.reset(seed=11)
        obs, _ = env.reset(seed=11)
        policy = task.exploration_policy(np.random.default_rng(1))
        for k in range(10):
            theta, thetadot = task.state()
            np.testing.assert_allclose([np.cos(theta), np.sin(theta), thetadot], obs, atol=1e-6)
            u = policy(k)
            task.step(u)
            obs, reward, *_ = env.step(u.astype(np.float32))
            assert task.step_reward() == pytest.approx(reward, rel=1e-6)
        blocks = env.render().astype(np.float64).reshape(20, 25, 20, 25, 3).mean(axis=(1, 3))
        assert np.max(np.abs(task.render() - blocks @ LUMA)) <= 1.0
        task.reset(state=np.array([0.3, -1.0]))
        np.testing.assert_allclose(task.state(), [0.3, -1.0])
        np.testing.assert_allclose(task.goal_state(), [0.0, 0.0])
    finally:
        task.close()
        env.close()


def test_names_membership_and_bad_ids(monkeypatch):
    assert CARTPOLE in TASKS and PENDULUM in TASKS
    assert TASKS.get(CARTPOLE) is TASKS.get(CARTPOLE)  # built once
    assert TASKS.get(CARTPOLE).name == CARTPOLE
    assert observation_task(CARTPOLE) == CARTPOLE
    assert CARTPOLE not in TASKS.names()
    assert "dmc:cartpole-swingup_typo" not in TASKS and "gym:CartPole-v1" not in TASKS
    with pytest.raises(UnknownPluginError, match="close: dmc:cartpole-swingup"):
        TASKS.get("dmc:cartpol-swingup")
    with pytest.raises(UnknownPluginError, match="close: gym:Pendulum-v1"):
        TASKS.get("gym:Pendulm-v1")
    with pytest.raises(UnknownPluginError, match="dmc:DOMAIN-TASK.*gym:ENV_ID"):
        TASKS.get("dmx:cartpole-swingup")
    with pytest.raises(ValueError, match="Discrete.*not a continuous Box"):
        TASKS.get("gym:CartPole-v1")
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # as if it were not installed
    with pytest.raises(UnknownPluginError, match=r'pip install "lgssm-ppl\[gym\]"'):
        TASKS.get("gym:MountainCarContinuous-v0")


def test_bad_ids_are_one_line_cli_errors(tmp_path, capsys):
    for name, expected in (("gym:CartPole-v1", "not a continuous Box"),
                           ("dmc:walker", "close: dmc:walker-run")):
        assert cli_main(["collect", name, "--episodes", "1", "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert expected in err[0] and len(err) == 2, err  # the message and the traceback hint


@pytest.mark.parametrize("name", [CARTPOLE, PENDULUM])
def test_collect_inspect_and_train_smoke_by_name(name, tmp_path, capsys):
    """`lgssm collect NAME --episodes 8 --option image_size=32` writes episodes that inspect
    reads and the smoke recipe trains on (at the episodes' 32x32 frames, data.task=NAME)."""
    from lgssm_ppl.checkpoint import load_checkpoint
    from lgssm_ppl.mcap_log import read_episode

    data = tmp_path / "episodes"
    assert cli_main(["collect", name, "--episodes", "8", "--frames", "8", "--option",
                     "image_size=32", "--out", str(data)]) == 0
    ep = read_episode(data / "episode_00000.mcap")
    task = TASKS.get(name)
    assert ep.metadata["task"] == name and ep.images.shape == (8, 32, 32)
    assert ep.metadata["state_names"] == [c.name for c in task.coordinates]
    assert ep.states.shape == (8, len(task.coordinates)) and ep.actions.shape == (7, 1)
    assert cli_main(["inspect", str(data / "episode_00000.mcap")]) == 0
    assert name in capsys.readouterr().out
    run = tmp_path / "run"
    assert cli_main(["train", "smoke", "--data", str(data), "--out", str(run), "--no-progress",
                     f"data.task={name}", "data.image_size=32", "model.image_size=32",
                     "model.encoder=mlp", "model.decoder=mlp", "data.frames=8", "data.window=4",
                     "train.max_steps=2", "train.dynamics_warmup_steps=1",
                     "train.kl_anneal_steps=1", "train.eval_every=2",
                     "train.checkpoint_every=2"]) == 0
    _, meta = load_checkpoint(run / "checkpoint.pt")
    assert meta["config"].data.task == name


def test_a_prefixed_task_has_its_control_recipe_file(tmp_path, monkeypatch):
    """dmc:cartpole-swingup's control recipe is recipes/control/dmc_cartpole_swingup.py (a
    file name cannot hold ':' or '-' portably, a module name not at all)."""
    import lgssm_ppl.recipes.control as recipes
    from lgssm_ppl.control.config import ControlConfig, control_recipe

    assert control_recipe(CARTPOLE) == ControlConfig()  # none shipped: the paper's settings
    (tmp_path / "dmc_cartpole_swingup.py").write_text(
        "from lgssm_ppl.control.config import ControlConfig\n"
        "CONFIG = ControlConfig(goal_frames=3)\n")
    monkeypatch.setattr(recipes, "__path__", [*recipes.__path__, str(tmp_path)])
    assert control_recipe(CARTPOLE).goal_frames == 3
    sys.modules.pop("lgssm_ppl.recipes.control.dmc_cartpole_swingup", None)


def test_dmc_trial_starts_are_the_suites_seeded_starts(cartpole):
    """The experiment's starts are the suite's own starts (cartpole swing-up: pole hanging,
    cart near the centre), the same for the same seed whatever their number."""
    starts = cartpole.trial_starts(3, seed=4)
    np.testing.assert_array_equal(cartpole.trial_starts(2, seed=4), starts[:2])
    assert not np.array_equal(cartpole.trial_starts(3, seed=5), starts)
    assert np.all(np.abs(np.abs(starts[:, 1]) - np.pi) < 0.1)  # hanging, as the suite draws it


class _NoFrames:
    """A Gymnasium environment that renders nothing (a user's own, registered by id)."""

    def __new__(cls, **kwargs):
        import gymnasium

        class NoFrames(gymnasium.Env):
            metadata = {"render_modes": []}
            action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,))
            observation_space = gymnasium.spaces.Box(-1.0, 1.0, (2,))

        return NoFrames()


def test_an_environment_without_rgb_array_is_refused():
    import gymnasium

    gymnasium.register(id="LgssmNoFrames-v0", entry_point=_NoFrames)
    try:
        with pytest.raises(ValueError, match="renders nothing, not rgb_array"):
            TASKS.get("gym:LgssmNoFrames-v0")
    finally:
        gymnasium.registry.pop("LgssmNoFrames-v0")
