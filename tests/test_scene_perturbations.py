"""Scene perturbations rendered by MuJoCo in the task's own scene (lgssm_ppl.tasks.scene):
every kind on the pendulum and the UR10 changes exactly its scheduled frames, is a function of
its seed, leaves the physics and the clean frames of the unperturbed run as they are, and counts
the system's changed pixels as an independent count does; bad input is one clear error."""
from __future__ import annotations

import json

import numpy as np
import pytest

from lgssm_ppl.mcap_log import CORRUPTION_TOPIC, read_episode
from lgssm_ppl.plugins import TASKS
from lgssm_ppl.rollout import ExplorationPolicy, run_episode
from lgssm_ppl.tasks.base import Coordinate, Task, gaussian_exploration
from lgssm_ppl.tasks.corruptions import IMAGE_KINDS, SCENE_KINDS, Corruption, refuse_scene_data
from lgssm_ppl.tasks.scene.kinds import SCENE_PERTURBATIONS

FRAMES = 7
SEED = 11
# one occurrence of 3 frames from frame 2 on: 3 of the 7 frames perturbed, 4 not
SCHEDULE = "N_o=1,D=3,first=2"
TASK_NAMES = ("pendulum", "ur10")


def _episode(task, path, corruption=None, seed=SEED):
    return run_episode(task, ExplorationPolicy(np.random.SeedSequence([seed, 1])), FRAMES, path,
                       seed, corruption)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Each task's unperturbed episode, from a task built without any scene additions."""
    out = {}
    for name in TASK_NAMES:
        with TASKS.create(name) as task:
            out[name] = _episode(task, tmp_path_factory.mktemp(name) / "clean.mcap")
    return out


@pytest.fixture(scope="module")
def tasks():
    made = {name: TASKS.create(name) for name in TASK_NAMES}
    yield made
    for task in made.values():
        task.close()


def test_registry_holds_every_scene_kind():
    assert set(SCENE_KINDS) <= set(SCENE_PERTURBATIONS.names())


@pytest.mark.parametrize("name", TASK_NAMES)
@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_kind_perturbs_only_its_frames_and_leaves_physics_and_clean_frames(
        kind, name, tasks, reference, tmp_path):
    task, ref = tasks[name], reference[name]
    corruption = Corruption.parse(f"kind={kind},{SCHEDULE}")
    path = tmp_path / "perturbed.mcap"
    run = _episode(task, path, corruption)
    active = run.corrupted
    start = int(np.argmax(active))
    assert active.sum() == 3 and active[start:start + 3].all() and start >= 2
    # the physics are the unperturbed run's, bit for bit
    np.testing.assert_array_equal(run.states, ref.states)
    np.testing.assert_array_equal(run.actions, ref.actions)
    # the clean frames, as logged on /camera/image_clean, are the unperturbed run's frames
    logged = read_episode(path)
    np.testing.assert_array_equal(logged.clean_images, ref.images)
    np.testing.assert_array_equal(logged.images, run.images)
    # inactive frames are the clean ones; every active frame changed
    np.testing.assert_array_equal(run.images[~active], ref.images[~active])
    for k in np.flatnonzero(active):
        assert np.any(run.images[k] != ref.images[k]), f"{kind} left frame {k} unchanged"
    labels = [payload for _, payload in logged.topics[CORRUPTION_TOPIC]]
    assert [lab["kind"] != "none" for lab in labels] == active.tolist()
    for lab in labels:
        if lab["kind"] != "none":
            assert lab["scene"] and lab["system_pixels"] > 0
            assert 0.0 <= lab["system_visible_fraction"] <= lab["system_changed_fraction"] <= 1.0


@pytest.mark.parametrize("name", TASK_NAMES)
@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_kind_is_a_function_of_its_seed(kind, name, tasks):
    task = tasks[name]
    corruption = Corruption.parse(f"kind={kind}")  # every frame, each its own draw
    # the pendulum's blur averages at most its 3 physics steps' renders: a few shutter
    # openings give the same frame, so it takes more frames to tell two seeds apart
    n = 6 if kind == "motion_blur" else 3

    def frames(seed):
        plan = corruption.plan(n, task.image_shape[1:], np.random.default_rng(seed), task=task)
        task.reset(seed=3)
        out = []
        try:
            for k in range(n):
                out.append(plan.apply(k, task.render()))
                plan.before_step()
                task.step(np.full(task.action_dim, 0.3))
        finally:
            plan.close()
        return np.stack(out)

    a, b, c = frames(1), frames(1), frames(2)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)


def _independent_system_mask(task, view):
    """Pixels that change when the system's geoms are not drawn (no segmentation render)."""
    import mujoco

    clean = task.render()
    model = view.model
    groups = model.geom_group.copy()
    try:
        model.geom_group[list(view.system_geoms)] = 5
        option = mujoco.MjvOption() if view.option is None else view.option
        hidden = option.geomgroup[5]
        option.geomgroup[5] = 0
        try:
            without = task.render()
        finally:
            option.geomgroup[5] = hidden
    finally:
        model.geom_group[:] = groups
    return clean != without


@pytest.mark.parametrize("name", TASK_NAMES)
@pytest.mark.parametrize("kind", ("occluder", "lighting", "camera_shake", "sensor_noise"))
def test_changed_fraction_agrees_with_an_independent_count(kind, name, tasks):
    task = tasks[name]
    corruption = Corruption.parse(f"kind={kind}")
    plan = corruption.plan(2, task.image_shape[1:], np.random.default_rng(5), task=task)
    try:
        view = task.scene(SCENE_PERTURBATIONS.create(kind).additions())
        task.reset(seed=4)
        for k in range(2):
            clean = task.render()
            seen = plan.apply(k, clean)
            mask = _independent_system_mask(task, view)
            assert mask.sum() > 20
            changed = np.abs(seen.astype(int) - clean.astype(int))[mask]
            label = plan.labels[k]
            # the masks may differ at the system's outline, where it meets what lies behind
            assert abs(label["system_pixels"] - mask.sum()) <= 0.1 * mask.sum()
            assert label["system_changed_fraction"] == pytest.approx((changed > 0).mean(), abs=0.05)
            assert label["system_visible_fraction"] == pytest.approx((changed >= 16).mean(), abs=0.05)
            plan.before_step()
            task.step(np.zeros(task.action_dim))
    finally:
        plan.close()


def test_spec_round_trips_and_names_its_parameters():
    c = Corruption.parse("kind=occluder,N_o=2,D=4,size_max=1.2,shape=box")
    assert dict(c.scene)["size_max"] == 1.2 and dict(c.scene)["shape"] == "box"
    assert dict(c.scene)["size_min"] == 0.3  # the default
    assert Corruption.parse(str(c)) == c
    assert Corruption.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    assert c.is_scene and not Corruption(kind="obstruction").is_scene


@pytest.mark.parametrize("spec, words", [
    ("kind=smoke", ["unknown corruption kind 'smoke'", "obstruction", "occluder", "sensor_noise"]),
    ("kind=occluder,size_max=5", ["size_max=", "(0, 3]", "occluder"]),
    ("kind=occluder,size_min=0.9,size_max=0.5", ["size_min=0.9 exceeds size_max=0.5"]),
    ("kind=occluder,shape=cone", ["shape=", "one of any, box, cylinder, capsule"]),
    ("kind=distractors,count=2.5", ["count=", "an integer in [1, 8]"]),
    ("kind=sensor_noise,photons=0", ["photons=", "[1, 1e+06]"]),
    ("kind=lighting,flicker=nan", ["flicker=", "[0, 1]"]),
    ("kind=camera_shake,wobble=1", ["no parameter(s) wobble", "jitter_deg"]),
    ("kind=obstruction,size_max=1", ["bad corruption setting", "scene kinds"]),
])
def test_bad_specs_are_one_clear_error(spec, words):
    with pytest.raises(ValueError) as err:
        Corruption.parse(spec)
    for word in words:
        assert word in str(err.value)


def test_scene_kind_refuses_finished_frames():
    frames = np.zeros((4, 64, 64), np.uint8)
    with pytest.raises(ValueError, match="rendered in the task's scene"):
        Corruption.parse("kind=occluder").apply(frames, np.random.default_rng(0))
    from lgssm_ppl.evaluation.episodes import corrupt_frames

    with pytest.raises(ValueError, match="rendered in the task's scene"):
        corrupt_frames(frames, {1: "occluder"}, np.random.default_rng(0))


def test_image_kinds_are_still_known():
    assert set(IMAGE_KINDS) & set(SCENE_KINDS) == set()
    assert Corruption.parse("kind=obstruction,N_o=1,D=2").scene == ()


class _FlatTask(Task):
    """A task that renders no MuJoCo scene: a bright column at the position of a point mass."""

    name = "flat_test"
    action_dim = 1
    coordinates = (Coordinate("position", "m"), Coordinate("velocity", "m/s", position=False))
    control_period = 0.1
    substeps = 1
    episode_length = 8

    def __init__(self, image_size: int = 16, **options):
        super().__init__(image_size, **options)
        self._low, self._high = np.full(1, -1.0), np.full(1, 1.0)
        self._x = np.zeros(2)

    def reset(self, seed=None, state=None):
        self._x = np.zeros(2) if state is None else np.asarray(state, float)

    def step(self, u):
        self._x = self._x + self.control_period * np.array([self._x[1], float(u[0])])

    def render(self):
        frame = np.zeros(self.image_shape[1:], np.uint8)
        frame[:, int(np.clip(8 + 4 * self._x[0], 0, 15))] = 255
        return frame

    def state(self):
        return self._x.copy()

    def exploration_policy(self, rng):
        return gaussian_exploration(rng, np.ones(1), self._low, self._high)

    def goal_state(self):
        return np.zeros(2)


def test_task_without_a_scene_is_named(tmp_path):
    task = _FlatTask()
    with pytest.raises(ValueError, match="kind=occluder: task 'flat_test' has no MuJoCo scene"):
        _episode(task, tmp_path / "e.mcap", Corruption.parse("kind=occluder"))
    assert not list(tmp_path.glob("*.mcap"))


def test_task_lacking_an_element_is_named(tasks, tmp_path):
    with pytest.raises(ValueError, match="task 'pendulum' shows no floor"):
        _episode(tasks["pendulum"], tmp_path / "e.mcap",
                 Corruption.parse("kind=texture,surface=floor"))


def test_scene_data_is_refused_for_training():
    refuse_scene_data({"kind": "obstruction"}, "e.mcap", "training")
    refuse_scene_data(None, "e.mcap", "training")
    with pytest.raises(ValueError, match="kind=lighting, which is for evaluation only"):
        refuse_scene_data(Corruption.parse("kind=lighting").to_dict(), "e.mcap", "training")


def test_training_data_with_a_scene_kind_is_refused(tmp_path):
    from lgssm_ppl.dataset import EpisodeDataset
    from lgssm_ppl.rollout import collect

    collect("pendulum", 2, tmp_path, n_frames=4, task_options={"image_size": 16},
            corruption=Corruption.parse("kind=sensor_noise"), progress=False)
    with pytest.raises(ValueError, match="never used in training or calibration"):
        EpisodeDataset(tmp_path, window=2, split="all")


def test_image_corruption_records_keep_their_keys():
    # logs written before scene kinds existed hold these keys only: a resumed run matches them
    assert "scene" not in Corruption.parse("kind=obstruction,N_o=1,D=2").to_dict()
    assert Corruption.from_dict(Corruption(kind="noise").to_dict()) == Corruption(kind="noise")


def test_evaluate_renders_held_out_episodes_again_and_scores_them(tmp_path, capsys):
    from lgssm_ppl.cli import main
    from lgssm_ppl.rollout import collect

    data, probe, out = tmp_path / "data", tmp_path / "probe", tmp_path / "out"
    collect("pendulum", 2, data, seed=5, n_frames=25, task_options={"image_size": 32},
            progress=False)
    collect("pendulum", 2, probe, seed=7, n_frames=25, task_options={"image_size": 32},
            progress=False)
    assert main(["evaluate", "pendulum", "--data", str(data), "--probe-data", str(probe),
                 "--scene-corrupt", "kind=sensor_noise,photons=20", "--out", str(out)]) == 0
    section = json.loads((out / "results" / "scene.json").read_text())
    assert section["data"]["sensor_noise"]["detection"]["frames"] == 2 * 25
    for i in range(2):
        rendered = read_episode(out / "scene" / "sensor_noise" / f"episode_{i:05d}.mcap")
        original = read_episode(data / f"episode_{i:05d}.mcap")
        np.testing.assert_array_equal(rendered.clean_images, original.images)
        np.testing.assert_array_equal(rendered.states, original.states)
        assert np.any(rendered.images != original.images)
    assert "sensor_noise" in capsys.readouterr().out
    assert main(["evaluate", "pendulum", "--data", str(data), "--probe-data", str(probe),
                 "--scene-corrupt", "kind=noise", "--out", str(out)]) != 0
    assert "--scene-corrupt takes scene kinds; noise is applied to finished frames" in \
        capsys.readouterr().err
