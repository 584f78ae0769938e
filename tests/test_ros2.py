"""ROS 2 bags in and out: ``lgssm import`` and ``lgssm export-ros2`` on real CDR encodings.

Bags are written by the ecosystem's writers (rosbags' ``Writer`` as a bag directory with
``metadata.yaml``; mcap-ros2-support's ``Writer`` as one ``.mcap``), with the message
definitions of ROS 2 Humble. The importer (rosbags) is checked against the messages as
written: each frame against a numpy reduction of the written pixels, each action against the
command a plain scan of the written commands finds in effect halfway to the next frame, each
state against the nearest written JointState. The export is read back with
mcap-ros2-support, the library that did not write it.
"""
from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from lgssm_ppl.cli import main  # noqa: E402
from lgssm_ppl.mcap_log import read_episode  # noqa: E402
from lgssm_ppl.ros2.importer import ImportSettings, import_bag  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
PERIOD = 0.1
T0 = 1_700_000_000 * 10**9  # a wall-clock start, as a real recording has


def header(ns: int, frame_id: str = "camera"):
    return T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9), frame_id)


def image_msg(ns: int, pixels: np.ndarray, encoding: str):
    h, w = pixels.shape[:2]
    data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
    return T["sensor_msgs/msg/Image"](header(ns), h, w, encoding, 0, data.size // h, data)


def joint_state(ns: int, names, position, velocity=()):
    return T["sensor_msgs/msg/JointState"](header(ns, "base"), list(names), np.asarray(position, float),
                                           np.asarray(velocity, float), np.zeros(0))


def command(values):
    return T["std_msgs/msg/Float64MultiArray"](T["std_msgs/msg/MultiArrayLayout"]([], 0),
                                               np.asarray(values, float))


def write_rosbags(path: Path, streams: dict, storage=StoragePlugin.MCAP) -> Path:
    """A bag directory from ``{topic: (msgtype, [(ns, message), ...])}`` (rosbags' writer)."""
    with Writer(path, version=9, storage_plugin=storage) as w:
        for topic, (msgtype, msgs) in streams.items():
            conn = w.add_connection(topic, msgtype, typestore=TS)
            for ns, msg in msgs:
                w.write(conn, ns, TS.serialize_cdr(msg, msgtype))
    return path


def write_mcap_ros2(path: Path, streams: dict) -> Path:
    """One ``.mcap`` from ``{topic: (msgtype, [(ns, dict message), ...])}`` (mcap-ros2-support's writer)."""
    from mcap_ros2.writer import Writer as McapWriter

    with open(path, "wb") as f:
        w = McapWriter(f)
        schemas = {}
        for topic, (msgtype, msgs) in streams.items():
            if msgtype not in schemas:
                schemas[msgtype] = w.register_msgdef(msgtype, TS.generate_msgdef(msgtype, ros_version=2)[0])
            for ns, msg in msgs:
                w.write_message(topic, schemas[msgtype], msg, log_time=ns, publish_time=ns)
        w.finish()
    return path


def read_with_mcap_ros2(bag: Path) -> dict:
    """``{topic: [(log time ns, message, schema name), ...]}`` of a bag directory's MCAP file,
    decoded by mcap-ros2-support."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    got: dict = {}
    with open(next(bag.glob("*.mcap")), "rb") as f:
        for schema, channel, message, msg in make_reader(
                f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            got.setdefault(channel.topic, []).append((message.log_time, msg, schema.name))
    return got


def reference_frame(rgb: np.ndarray, size: int, rounded: bool = True) -> np.ndarray:
    """Centred square crop, ITU-R 601 gray, block mean, rounded: what a frame should become."""
    h, w = rgb.shape[:2]
    side = min(h, w)
    y, x = (h - side) // 2, (w - side) // 2
    crop = rgb[y:y + side, x:x + side].astype(np.float64)
    gray = crop @ [0.299, 0.587, 0.114] if crop.ndim == 3 else crop
    f = side // size
    mean = gray.reshape(size, f, size, f).mean((1, 3))
    return np.rint(mean) if rounded else mean


# ---- the recording: two stretches of a camera at 10 Hz with jitter, 1 s apart -------------

@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    rng = np.random.default_rng(7)
    images, commands, states = [], [], []
    t = T0
    for segment in range(2):
        for k in range(50):
            ns = t + k * 100_000_000 + int(rng.integers(-3_000_000, 3_000_000))
            images.append((ns, rng.integers(0, 256, (128, 160, 3), dtype=np.uint8)))
        t += 50 * 100_000_000 + 1_000_000_000
    # commands sent 20 ms after each frame, 1 value; joint states at 50 Hz
    for i, (ns, _) in enumerate(images):
        commands.append((ns + 20_000_000, np.array([np.sin(0.3 * i)])))
    for ns in range(T0 - 50_000_000, t, 20_000_000):
        states.append((ns, np.array([ns * 1e-9 - T0 * 1e-9, 0.5]), np.array([1.0, -1.0])))
    bag = write_rosbags(tmp_path_factory.mktemp("rec") / "bag", {
        "/camera/image_raw": ("sensor_msgs/msg/Image", [(ns, image_msg(ns, im, "rgb8")) for ns, im in images]),
        "/arm/command": ("std_msgs/msg/Float64MultiArray", [(ns, command(u)) for ns, u in commands]),
        "/joint_states": ("sensor_msgs/msg/JointState",
                          [(ns, joint_state(ns, ["shoulder", "elbow"], p, v)) for ns, p, v in states]),
    })
    return {"bag": bag, "images": images, "commands": commands, "states": states}


@pytest.fixture(scope="module")
def imported(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("imported") / "episodes"
    rc = main(["import", str(recording["bag"]), "--image-topic", "/camera/image_raw",
               "--action-topic", "/arm/command", "--state-topic", "/joint_states",
               "--period", str(PERIOD), "--frames", "12", "--out", str(out)])
    assert rc == 0
    return out


def test_import_matches_the_messages_written(recording, imported):
    files = sorted(imported.glob("episode_*.mcap"))
    # 50 frames a stretch: 4 episodes of 12 and 2 frames left over, twice
    assert len(files) == 8
    img_t = [ns for ns, _ in recording["images"]]
    for f in files:
        ep = read_episode(f)
        meta = ep.metadata
        assert meta["task"] == "ros2" and meta["image_shape"] == [1, 64, 64]
        assert meta["state_names"] == ["shoulder", "elbow", "shoulder_velocity", "elbow_velocity"]
        assert [c["unit"] for c in meta["state_coordinates"]] == ["rad", "rad", "rad/s", "rad/s"]
        assert [c["position"] for c in meta["state_coordinates"]] == [True, True, False, False]
        assert meta["source"]["image_topic"] == "/camera/image_raw"
        assert meta["source"]["resampling"]["segments"] == 2
        start = meta["source"]["start_ns"]
        for k in range(12):
            grid = start + k * 100_000_000
            nearest = min(range(len(img_t)), key=lambda i: abs(img_t[i] - grid))
            want = reference_frame(recording["images"][nearest][1], 64)
            assert np.abs(ep.images[k].astype(float) - want).max() <= 1
            s_ns, pos, vel = min(recording["states"], key=lambda s: abs(s[0] - grid))
            np.testing.assert_allclose(ep.states[k], np.r_[pos, vel])
            if k < 11:
                held = [u for ns, u in recording["commands"] if ns <= grid + 50_000_000][-1]
                np.testing.assert_array_equal(ep.actions[k], held)


def test_import_reports_the_spread_of_frame_gaps(recording, imported):
    stats = read_episode(next(imported.glob("*.mcap"))).metadata["source"]["resampling"]
    gaps = np.diff([ns for ns, _ in recording["images"]]) * 1e-9
    assert stats["frame_gaps_s"]["max"] == pytest.approx(gaps.max())
    assert stats["frame_gaps_s"]["median"] == pytest.approx(np.median(gaps))
    # a stretch's grid runs from its first frame to its last: 49 or 50 points of 0.1 s
    img = [ns for ns, _ in recording["images"]]
    counts = [(times[-1] - times[0]) // 100_000_000 + 1 for times in (img[:50], img[50:])]
    assert stats["dropped_remainder"] == sum(c % 12 for c in counts)
    assert stats["frames_in_bag"] == 100 and stats["grid_points"] == sum(counts)
    # joint states every 20 ms: the nearest within 10 ms; frames jitter by up to 3 ms about
    # their 0.1 s marks and the grid starts at a stretch's first frame: within 6 ms
    assert stats["state_offset_max_s"] <= 0.010 + 1e-9 and stats["frame_offset_max_s"] <= 0.006


def test_the_smoke_recipe_trains_on_an_import(imported, tmp_path):
    from lgssm_ppl.checkpoint import read_checkpoint

    run = tmp_path / "run"
    rc = main(["train", "smoke", "--data", str(imported), "--out", str(run), "--no-progress",
               "data.task=ros2", "train.max_steps=2", "train.eval_every=2", "train.val_size=4"])
    assert rc == 0
    state = read_checkpoint(run / "checkpoint.pt")
    assert state["step"] == 2 and state["config"]["data"]["task"] == "ros2"
    assert np.isfinite(state["L_train"])


def test_export_is_read_by_the_other_library(imported, tmp_path):
    bag = tmp_path / "export"
    assert main(["export-ros2", str(imported), "--out", str(bag)]) == 0
    assert (bag / "metadata.yaml").is_file()
    episodes = [read_episode(f) for f in sorted(imported.glob("*.mcap"))]
    got = read_with_mcap_ros2(bag)
    assert got["/camera/image"][0][2] == "sensor_msgs/msg/Image"
    assert got["/state"][0][2] == "sensor_msgs/msg/JointState"
    frames = [np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width)
              for _, msg, _ in got["/camera/image"]]
    np.testing.assert_array_equal(np.stack(frames), np.concatenate([ep.images for ep in episodes]))
    states = np.array([list(msg.position) for _, msg, _ in got["/state"]])
    np.testing.assert_allclose(states, np.concatenate([ep.states for ep in episodes]))
    actions = np.array([list(msg.data) for _, msg, _ in got["/action"]])
    np.testing.assert_allclose(actions, np.concatenate([ep.actions for ep in episodes]))
    assert list(got["/state"][0][1].name) == episodes[0].metadata["state_names"]
    first = json.loads(got["/episode"][0][1].data)
    assert first["file"] == "episode_00000.mcap" and first["task"] == "ros2"


def test_an_exported_bag_imports_back_to_its_episodes(imported, tmp_path):
    bag = tmp_path / "export"
    assert main(["export-ros2", str(imported), "--out", str(bag)]) == 0
    again = tmp_path / "again"
    result = import_bag(bag, again, ImportSettings(image_topic="/camera/image", action_topic="/action",
                                                   state_topic="/state", period=PERIOD, frames=12))
    assert len(result["paths"]) == 8
    for a, b in zip(sorted(imported.glob("*.mcap")), sorted(again.glob("*.mcap"))):
        ea, eb = read_episode(a), read_episode(b)
        np.testing.assert_array_equal(ea.images, eb.images)
        np.testing.assert_allclose(ea.actions, eb.actions)
        np.testing.assert_allclose(ea.states, eb.states)


def test_alpha_plan_and_corruption_export_as_standard_messages(tmp_path):
    from lgssm_ppl.mcap_log import ALPHA_TOPIC, CORRUPTION_TOPIC, PLAN_TOPIC, EpisodeWriter
    from lgssm_ppl.ros2.exporter import export_ros2

    meta = {"task": "t", "seed": 0, "policy": "mpc", "n_frames": 3, "image_shape": [1, 8, 8],
            "action_dim": 1, "state_names": ["q"], "control_period": 0.5, "corruption": None}
    with EpisodeWriter(tmp_path / "eps" / "episode_00000.mcap", meta) as w:
        for k in range(3):
            w.log_image("/camera/image", np.full((8, 8), 10 * k, np.uint8), 0.5 * k)
            w.log_vector("/state", k, [0.1 * k], 0.5 * k)
            w.log(ALPHA_TOPIC, {"step": k, "alpha": 0.25 * k, "used": True}, 0.5 * k)
            w.log(CORRUPTION_TOPIC, {"step": k, "kind": "obstruction" if k else "none"}, 0.5 * k)
            if k < 2:
                w.log(PLAN_TOPIC, {"step": k, "u": [[1.0 + k], [2.0]], "z": [[0.0]]}, 0.5 * k)
                w.log_vector("/action", k, [1.0 + k], 0.5 * k + 0.25)
    export_ros2([tmp_path / "eps"], tmp_path / "bag")
    got = read_with_mcap_ros2(tmp_path / "bag")
    assert [msg.data for _, msg, _ in got["/alpha"]] == [0.0, 0.25, 0.5]
    assert got["/alpha"][0][2] == "std_msgs/msg/Float64"
    plan = got["/mpc/plan"][1][1]
    assert [d.label for d in plan.layout.dim] == ["horizon", "control"]
    assert [d.size for d in plan.layout.dim] == [2, 1] and list(plan.data) == [2.0, 2.0]
    labels = [json.loads(msg.data) for _, msg, _ in got["/camera/corruption"]]
    assert [label["kind"] for label in labels] == ["none", "obstruction", "obstruction"]


# ---- encodings, command types, a single .mcap written by mcap-ros2-support ---------------

def _dict_header(ns):
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "cam"}


def _png(pixels: np.ndarray, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format=fmt, **({"quality": 95} if fmt == "JPEG" else {}))
    return buf.getvalue()


ENCODED = {  # name -> (message type, build(pixels uint8 (H, W, 3)) -> dict, reference rgb/gray)
    "mono8": ("sensor_msgs/msg/Image", lambda p: p[..., 0], "mono8", 1),
    "bgr8": ("sensor_msgs/msg/Image", lambda p: p[..., ::-1], "bgr8", 3),
    "16UC1": ("sensor_msgs/msg/Image", lambda p: p[..., 0].astype(np.uint16) * 200, "16UC1", 2),
    "png": ("sensor_msgs/msg/CompressedImage", lambda p: p, "png", 3),
    "jpeg": ("sensor_msgs/msg/CompressedImage", lambda p: p, "jpeg", 3),
}


def _single_mcap(path: Path, kind: str, command_type: str, n: int = 8):
    rng = np.random.default_rng(3)
    msgtype, build, encoding, _ = ENCODED[kind]
    sources, images, cmds = [], [], []
    for k in range(n):
        ns = T0 + k * 100_000_000
        rgb = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
        sources.append(rgb)
        pixels = build(rgb)
        if msgtype.endswith("CompressedImage"):
            data = _png(pixels, "PNG" if kind == "png" else "JPEG")
            images.append((ns, {"header": _dict_header(ns), "format": kind, "data": data}))
        else:
            raw = np.ascontiguousarray(pixels)
            step = raw.shape[1] * raw.itemsize * (raw.shape[2] if raw.ndim == 3 else 1)
            images.append((ns, {"header": _dict_header(ns), "height": 32, "width": 48,
                                "encoding": encoding, "is_bigendian": 0, "step": step,
                                "data": raw.tobytes()}))
        values = [0.1 * k, -0.2 * k, 0.3 * k]
        if command_type == "sensor_msgs/msg/JointState":
            cmds.append((ns + 1_000_000, {"header": _dict_header(ns), "name": ["j1", "j2", "j3"],
                                          "position": [9.0, 9.0, 9.0], "velocity": values, "effort": []}))
        else:
            point = {"positions": values, "velocities": [], "accelerations": [], "effort": [],
                     "time_from_start": {"sec": 0, "nanosec": 0}}
            cmds.append((ns + 1_000_000, {"header": _dict_header(ns), "joint_names": ["j1", "j2", "j3"],
                                          "points": [point]}))
    write_mcap_ros2(path, {"/cam": (msgtype, images), "/cmd": (command_type, cmds)})
    return sources


@pytest.mark.parametrize("kind", sorted(ENCODED))
def test_each_encoding_becomes_the_frame_of_its_pixels(kind, tmp_path):
    from PIL import Image

    sources = _single_mcap(tmp_path / "rec.mcap", kind, "sensor_msgs/msg/JointState")
    field = "velocity"
    result = import_bag(tmp_path / "rec.mcap", tmp_path / "out", ImportSettings(
        image_topic="/cam", action_topic="/cmd", period=PERIOD, frames=8, image_size=16,
        action_field=field, action_joints=("j3", "j1")))
    ep = read_episode(result["paths"][0])
    for k, rgb in enumerate(sources):
        if kind == "mono8" or kind == "16UC1":
            rgb = rgb[..., 0]
        if kind == "jpeg":  # the reference is the JPEG's own decoding
            rgb = np.asarray(Image.open(io.BytesIO(_png(rgb, "JPEG"))))
        want = reference_frame(rgb, 16)
        if kind == "16UC1":  # raw values * 200, the largest of the resized frames drawn white
            top = max(reference_frame(s[..., 0] * 200.0, 16, rounded=False).max() for s in sources)
            want = np.rint(reference_frame(rgb * 200.0, 16, rounded=False) * 255 / top)
        assert np.abs(ep.images[k].astype(float) - want).max() <= 1, kind
    np.testing.assert_allclose(ep.actions, [[0.3 * k, 0.1 * k] for k in range(7)])
    assert ep.metadata["action_names"] == ["j3.velocity", "j1.velocity"]


def test_a_trajectory_command_gives_its_first_point(tmp_path):
    _single_mcap(tmp_path / "rec.mcap", "mono8", "trajectory_msgs/msg/JointTrajectory")
    result = import_bag(tmp_path / "rec.mcap", tmp_path / "out", ImportSettings(
        image_topic="/cam", action_topic="/cmd", period=PERIOD, frames=8, image_size=16,
        action_field="position"))
    ep = read_episode(result["paths"][0])
    np.testing.assert_allclose(ep.actions, [[0.1 * k, -0.2 * k, 0.3 * k] for k in range(7)])


def test_a_sqlite_bag_imports_like_an_mcap_one(tmp_path):
    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 256, (16, 16), dtype=np.uint8) for _ in range(4)]
    times = [T0 + k * 100_000_000 for k in range(4)]
    bag = write_rosbags(tmp_path / "bag", {
        "/cam": ("sensor_msgs/msg/Image", [(ns, image_msg(ns, f, "mono8")) for ns, f in zip(times, frames)]),
        "/cmd": ("std_msgs/msg/Float64MultiArray", [(ns + 1000, command([k])) for k, ns in enumerate(times)]),
    }, storage=StoragePlugin.SQLITE3)
    assert list(bag.glob("*.db3"))
    result = import_bag(bag, tmp_path / "o", _settings(image_topic="/cam", action_topic="/cmd",
                                                       frames=4, image_size=16))
    ep = read_episode(result["paths"][0])
    np.testing.assert_array_equal(ep.images, np.stack(frames))
    np.testing.assert_array_equal(ep.actions[:, 0], [0, 1, 2])


# ---- bad input ---------------------------------------------------------------------------

def _settings(**kw):
    return ImportSettings(**{"image_topic": "/camera/image_raw", "action_topic": "/arm/command",
                             "period": PERIOD, "frames": 12, **kw})


def test_a_missing_topic_lists_the_topics_of_the_bag(recording, tmp_path, capsys):
    rc = main(["import", str(recording["bag"]), "--image-topic", "/camera/image_raw",
               "--action-topic", "/cmd_vel", "--period", "0.1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "/cmd_vel" in err and "no such topic" in err
    assert "/arm/command (std_msgs/msg/Float64MultiArray, 100 messages)" in err
    assert "/camera/image_raw (sensor_msgs/msg/Image, 100 messages)" in err


def test_a_topic_of_the_wrong_type_is_named(recording, tmp_path):
    with pytest.raises(ValueError, match="carries sensor_msgs/msg/JointState; expected"):
        import_bag(recording["bag"], tmp_path / "o", _settings(image_topic="/joint_states"))


def test_an_unsupported_encoding_is_named(tmp_path):
    ns = T0
    bag = write_rosbags(tmp_path / "bag", {
        "/cam": ("sensor_msgs/msg/Image", [(ns + k * 10**8, image_msg(ns + k * 10**8, np.zeros((4, 8), np.uint8), "yuv422"))
                                          for k in range(3)]),
        "/cmd": ("std_msgs/msg/Float64MultiArray", [(ns, command([1.0]))]),
    })
    with pytest.raises(ValueError, match="image encoding 'yuv422' is not supported; supported: mono8"):
        import_bag(bag, tmp_path / "o", _settings(image_topic="/cam", action_topic="/cmd", frames=2,
                                                  image_size=8))


def test_a_bag_without_actions_is_refused(tmp_path):
    ns = T0
    bag = write_rosbags(tmp_path / "bag", {
        "/cam": ("sensor_msgs/msg/Image", [(ns + k * 10**8, image_msg(ns + k * 10**8, np.zeros((8, 8), np.uint8), "mono8"))
                                          for k in range(3)]),
        "/cmd": ("std_msgs/msg/Float64MultiArray", []),
    })
    with pytest.raises(ValueError, match="holds no messages there, so it has no actions to train on"):
        import_bag(bag, tmp_path / "o", _settings(image_topic="/cam", action_topic="/cmd", frames=2,
                                                  image_size=8))


def test_a_truncated_bag_is_a_clear_error(recording, tmp_path):
    bag = tmp_path / "bag"
    shutil.copytree(recording["bag"], bag)
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated, damaged or not a bag"):
        import_bag(bag, tmp_path / "o", _settings())
    assert not (tmp_path / "o").exists()


def test_a_corrupt_bag_is_a_clear_error(tmp_path):
    # mcap-ros2-support's writer stores a CRC with each chunk (rosbags' writer does not)
    mcap = tmp_path / "rec.mcap"
    _single_mcap(mcap, "mono8", "sensor_msgs/msg/JointState", n=40)
    data = bytearray(mcap.read_bytes())
    data[len(data) // 3: len(data) // 3 + 64] = bytes(64)
    mcap.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"rec\.mcap.*(truncated|damaged)"):
        import_bag(mcap, tmp_path / "o", _settings(image_topic="/cam", action_topic="/cmd",
                                                   frames=2, image_size=16, action_field="velocity"))
    assert not list((tmp_path / "o").glob("*.mcap")) if (tmp_path / "o").exists() else True


def test_a_folder_without_metadata_is_not_a_bag(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(ValueError, match="without metadata.yaml"):
        import_bag(tmp_path / "x", tmp_path / "o", _settings())


def test_import_refuses_a_folder_that_holds_episodes(recording, imported):
    with pytest.raises(ValueError, match="already holds episode logs"):
        import_bag(recording["bag"], imported, _settings())
