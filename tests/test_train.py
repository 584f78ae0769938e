import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from lgssm_ppl.cli import main as cli_main
from lgssm_ppl.config import load_recipe
from lgssm_ppl.dataset import EpisodeDataset, collate
from lgssm_ppl.model import LatentDynamicsModel
from lgssm_ppl.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from lgssm_ppl.training.metrics_log import read_curves
from lgssm_ppl.training.objective import mixing_network_params
from lgssm_ppl.training.trainer import train_model

# Keep every step's own checkpoint so the two phases can be inspected.
CONFIG = load_recipe("smoke", ["train.keep_checkpoints=true"])
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


class _Arbitrary:
    """Any class: unpickling it would run code a checkpoint must not be able to run."""


def _params(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """The smoke recipe end to end through the library: collect (an empty data folder, with
    ``collect``), train, checkpoint, calibrate; one uninterrupted run."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the machine is shared; one intra-op thread is the fastest here
    root = tmp_path_factory.mktemp("smoke")
    data, out = root / "episodes", root / "run"
    t0 = time.perf_counter()
    summary = train_model(CONFIG, data, out, progress=False, collect=True)
    summary["wall"] = time.perf_counter() - t0
    yield {"data": data, "out": out, "summary": summary}
    torch.set_num_threads(threads)


def test_smoke_end_to_end(straight):
    out, s = straight["out"], straight["summary"]
    assert len(list(straight["data"].glob("*.mcap"))) == CONFIG.data.episodes  # collected first
    assert s["step"] == CONFIG.train.max_steps and s["epoch"] == 10
    assert sorted(p.name for p in out.glob("checkpoint*.pt")) == [
        "checkpoint.pt", "checkpoint_step000010.pt", "checkpoint_step000020.pt",
        "checkpoint_step000030.pt"]
    assert not (out / "curves.png").exists()  # lgssm report draws them from metrics.jsonl
    records = read_curves(out)
    train_r = [r for r in records if r["split"] == "train"]
    val_r = [r for r in records if r["split"] == "val"]
    assert [r["step"] for r in train_r] == list(range(1, 31))
    assert [r["step"] for r in val_r] == [10, 20, 30]
    assert all(np.isfinite([r["loss"], r["recon"], r["kl"]]).all() for r in train_r + val_r)
    # SVI makes progress, on training and held-out windows
    assert train_r[-1]["loss"] < train_r[0]["loss"] - 50
    assert val_r[-1]["loss"] < val_r[0]["loss"]
    # KL annealing from 0.1 to 1 over the first 10 steps
    assert train_r[0]["kl_scale"] == pytest.approx(0.1) and train_r[-1]["kl_scale"] == 1.0
    # per-network clipping: the norms logged are the pre-clip norms of separate groups
    assert {"grad_encoder", "grad_decoder", "grad_dynamics"} <= train_r[0].keys()


def test_two_phase_schedule_freezes_the_mixing_network(straight):
    torch.manual_seed(CONFIG.train.seed)
    init = LatentDynamicsModel(CONFIG.model)
    at10, _ = load_checkpoint(straight["out"] / "checkpoint_step000010.pt")
    at30, _ = load_checkpoint(straight["out"] / "checkpoint.pt")
    mixing_init, mixing_10, mixing_30 = (mixing_network_params(m) for m in (init, at10, at30))
    assert mixing_init and all(torch.equal(a, b) for a, b in zip(mixing_init, mixing_10))
    assert not all(torch.equal(a, b) for a, b in zip(mixing_init, mixing_30))
    # the rest, base matrices included, trains from the start
    assert not torch.equal(init.dynamics.B_bases, at10.dynamics.B_bases)
    assert not torch.equal(init.encoder.state_dict()[next(iter(init.encoder.state_dict()))],
                           at10.encoder.state_dict()[next(iter(at10.encoder.state_dict()))])


def test_checkpoint_loads_weights_only_and_holds_everything(straight):
    path = straight["out"] / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    for key in ("model", "optimizer", "config", "step", "epoch", "rng", "versions", "L_train", "data"):
        assert key in state
    assert state["step"] == 30 and state["config"] == CONFIG.to_dict()
    assert state["versions"]["torch"] == str(torch.__version__)
    assert state["data"]["files"] == 8 and len(state["data"]["sha256"]) == 64
    assert isinstance(state["rng"]["torch"], torch.Tensor)
    model, meta = load_checkpoint(path)
    assert meta["config"] == CONFIG and not model.training
    for k, v in model.state_dict().items():
        assert torch.equal(v, state["model"][k])


def test_calibrate_recomputes_L_train(straight, capsys):
    path = straight["out"] / "checkpoint.pt"
    stored = read_checkpoint(path)["L_train"]
    # independent reference: whole training episodes at once, not the windows calibrate uses
    model, _ = load_checkpoint(path)
    episodes = EpisodeDataset(straight["data"], window=CONFIG.data.frames, stride=CONFIG.data.frames,
                              split="train", val_fraction=CONFIG.data.val_fraction,
                              seed=CONFIG.data.split_seed)
    with torch.no_grad():
        x = torch.stack([episodes[i]["x"] for i in range(len(episodes))])  # (6, 12, 1, 64, 64)
        reference = (x - model.decode(model.encode(x)[0])).square().sum((-3, -2, -1)).double().mean()
    assert stored == pytest.approx(float(reference), rel=1e-4)

    broken = straight["out"].parent / "calibrate.pt"
    shutil.copy(path, broken)
    state = read_checkpoint(broken)
    state["L_train"] = None
    torch.save(state, broken)
    assert cli_main(["calibrate", str(broken), "--no-progress"]) == 0
    assert "L_train = " in capsys.readouterr().out
    assert read_checkpoint(broken)["L_train"] == pytest.approx(stored, rel=1e-6)

    # --recon-quantile: the reconstruction threshold is that quantile of the training frames' L
    assert cli_main(["calibrate", str(broken), "--quantile", "0.95", "--recon-quantile", "0.6",
                     "--no-progress"]) == 0
    cal = read_checkpoint(broken)["novelty_calibration"]
    assert cal["quantile"] == 0.95 and cal["recon_quantile"] == 0.6
    with torch.no_grad():
        L = (x - model.decode(model.encode(x)[0])).square().sum((-3, -2, -1)).flatten()
    assert cal["recon"] == pytest.approx(float(torch.quantile(L, 0.6)), rel=1e-4)
    assert cal["recon"] < read_checkpoint(path)["novelty_calibration"]["recon"]
    printed = capsys.readouterr().out  # the thresholds, as stored
    assert f"novelty thresholds: recon {cal['recon']:.3g} (q 0.6), scale {cal['scale']:.3g} (q 0.95)" in printed
    assert f"after: {cal['innovation']:.3g}" in printed
    assert cli_main(["calibrate", str(broken), "--quantile", "1.5", "--no-progress"]) == 2
    assert "--quantile: got 1.5, expected in [0.5, 1)" in capsys.readouterr().err


def test_resume_after_kill_matches_uninterrupted(straight, tmp_path):
    """Kill a CLI run (SIGKILL) after its first checkpoint, resume it: same parameters and
    curves as the run that was never interrupted."""
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "lgssm_ppl", "train", "smoke", "--data", str(straight["data"]),
           "--out", str(out), "--no-progress"]
    # same intra-op thread count as this process, so the kernels sum in the same order
    env = {**ENV, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 90
        while not (out / "checkpoint.pt").exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.time() < deadline, "no checkpoint within 90 s"
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed_at = read_checkpoint(out / "checkpoint.pt")["step"]
    assert 10 <= killed_at < 30
    with pytest.raises(ValueError, match="--resume"):
        train_model(CONFIG, straight["data"], out, progress=False)

    summary = train_model(CONFIG, straight["data"], out, resume=True, progress=False)
    assert summary["step"] == 30
    resumed, _ = load_checkpoint(out / "checkpoint.pt")
    uninterrupted, _ = load_checkpoint(straight["out"] / "checkpoint.pt")
    a, b = _params(resumed), _params(uninterrupted)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    strip = lambda rs: [(r["split"], r["step"], r["loss"]) for r in rs if r["split"] != "meta"]
    assert strip(read_curves(out)) == strip(read_curves(straight["out"]))
    assert read_checkpoint(out / "checkpoint.pt")["L_train"] == read_checkpoint(
        straight["out"] / "checkpoint.pt")["L_train"]


def test_incompatible_checkpoint_is_a_clear_error(straight, tmp_path):
    out = tmp_path / "other"
    out.mkdir()
    shutil.copy(straight["out"] / "checkpoint.pt", out / "checkpoint.pt")
    with pytest.raises(ValueError, match=r"model\.z_dim: checkpoint 3 vs requested 4"):
        train_model(CONFIG.override("model.z_dim=4"), straight["data"], out, resume=True, progress=False)
    with pytest.raises(ValueError, match=r"train\.lr"):
        train_model(CONFIG.override("train.lr=1e-3"), straight["data"], out, resume=True, progress=False)
    with pytest.raises(ValueError, match=r"model\.num_bases: checkpoint 3 vs expected 5"):
        load_checkpoint(out / "checkpoint.pt", config=CONFIG.override("model.num_bases=5"))
    with pytest.raises(FileNotFoundError):
        train_model(CONFIG, straight["data"], tmp_path / "empty_run", resume=True, progress=False)


def test_checkpoint_refuses_pickles_and_foreign_files(straight, tmp_path):
    evil = tmp_path / "evil.pt"
    torch.save({"format": "lgssm-ppl checkpoint", "format_version": 1, "payload": _Arbitrary()}, evil)
    with pytest.raises(ValueError, match="refused: not a plain checkpoint") as info:
        load_checkpoint(evil)
    assert "weights_only=False" not in str(info.value)  # never a hint to unpickle it
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="not an lgssm-ppl checkpoint"):
        load_checkpoint(foreign)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((straight["out"] / "checkpoint.pt").read_bytes()[:1000])
    with pytest.raises(ValueError, match="not a readable"):
        load_checkpoint(truncated)
    # a state that does not fit the architecture its config names
    wrong = tmp_path / "wrong.pt"
    small = LatentDynamicsModel(CONFIG.model.__class__(**{**CONFIG.model.to_dict(), "rnn_hidden": 8,
                                                            "encoder_channels": (4, 8, 8, 8),
                                                            "decoder_channels": (8, 8, 8)}))
    save_checkpoint(wrong, small, CONFIG)
    with pytest.raises(ValueError, match="shapes differ"):
        load_checkpoint(wrong)


def test_time_budget_stops_with_a_checkpoint(straight, tmp_path):
    out = tmp_path / "budget"
    summary = train_model(CONFIG.override("train.max_time_s=1e-9"), straight["data"], out, progress=False)
    assert summary["stopped_early"] and summary["step"] == 1 and summary["L_train"] is None
    state = read_checkpoint(out / "checkpoint.pt")
    assert state["step"] == 1 and state["L_train"] is None


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message shown without a GPU")
def test_cuda_without_gpu_is_a_clear_error(straight, tmp_path):
    with pytest.raises(ValueError, match="no CUDA GPU"):
        train_model(CONFIG, straight["data"], tmp_path / "gpu", device="cuda", progress=False)


def test_a_run_directory_has_one_owner_and_a_finished_run_stays_finished(straight, tmp_path, capsys):
    """A second run into a held run directory is refused; --resume of a finished run writes
    nothing and says so; temp files of a killed checkpoint write are removed."""
    from lgssm_ppl._atomic import folder_lock

    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(straight["out"] / "checkpoint.pt", out / "checkpoint.pt")
    before = (out / "checkpoint.pt").read_bytes()
    (out / ".checkpoint.pt.k1ll3d.tmp").write_bytes(b"half a checkpoint")
    with folder_lock(out):
        with pytest.raises(ValueError, match=f"lgssm train: another lgssm process is writing {out} "
                                             f"\\(pid {os.getpid()}\\)"):
            train_model(CONFIG, straight["data"], out, resume=True, progress=False)
    assert (out / ".checkpoint.pt.k1ll3d.tmp").exists()  # not the refused run's to remove
    args = ["train", "smoke", "train.keep_checkpoints=true", "--data", str(straight["data"]),
            "--out", str(out), "--resume", "--no-progress"]
    assert cli_main(args) == 0
    captured = capsys.readouterr()
    assert "already finished at step 30" in captured.out and "nothing to do" in captured.err
    assert (out / "checkpoint.pt").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.pt"]


def test_incomplete_checkpoints_and_full_disks_are_clear_errors(straight, tmp_path, monkeypatch, capsys):
    bare = tmp_path / "bare.pt"
    torch.save({"format": "lgssm-ppl checkpoint", "format_version": 1}, bare)
    with pytest.raises(ValueError, match="incomplete lgssm-ppl checkpoint: it lacks 'model', 'config'"):
        load_checkpoint(bare)
    assert cli_main(["calibrate", str(bare), "--no-progress"]) == 2
    assert "incomplete lgssm-ppl checkpoint" in capsys.readouterr().err
    from lgssm_ppl.checkpoint import require_resumable

    state = read_checkpoint(straight["out"] / "checkpoint.pt")
    with pytest.raises(ValueError, match="--resume: .* lacks 'optimizer'"):
        require_resumable({**state, "optimizer": None}, "x.pt")
    # a full disk during a checkpoint write: an OSError naming the file, the old file kept
    path = tmp_path / "checkpoint.pt"
    shutil.copy(straight["out"] / "checkpoint.pt", path)
    model, _ = load_checkpoint(path)
    import errno

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as info:
        save_checkpoint(path, model, CONFIG)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)
    assert path.read_bytes() == (straight["out"] / "checkpoint.pt").read_bytes()
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_calibrate_refuses_episodes_of_another_task(straight, tmp_path, capsys):
    from lgssm_ppl.mcap_log import EpisodeWriter

    path = tmp_path / "checkpoint.pt"
    shutil.copy(straight["out"] / "checkpoint.pt", path)
    before = path.read_bytes()
    T = CONFIG.data.frames
    for i in range(8):
        with EpisodeWriter(tmp_path / "ur10" / f"episode_{i:05d}.mcap",
                           {"task": "ur10", "seed": i, "n_frames": T, "image_shape": [1, 64, 64],
                            "action_dim": 1, "state_names": ["q"]}) as w:
            for k in range(T):
                w.log_image("/camera/image", np.zeros((64, 64), np.uint8), k)
                w.log_vector("/state", k, [0.0], k)
                if k < T - 1:
                    w.log_vector("/action", k, [0.0], k + 0.5)
    assert cli_main(["calibrate", str(path), "--data", str(tmp_path / "ur10"), "--no-progress"]) == 2
    assert "task 'ur10' (checkpoint: 'pendulum')" in capsys.readouterr().err
    assert path.read_bytes() == before


def test_init_fine_tunes_from_a_checkpoints_weights(straight, tmp_path):
    src = straight["out"] / "checkpoint.pt"
    source = read_checkpoint(src)["model"]
    # a step of Adam at lr 1e-9 moves each weight by ~1e-9: the run starts from the source's
    tuned = train_model(CONFIG.override("train.max_steps=1", "train.lr=1e-9"), straight["data"],
                        tmp_path / "tuned", progress=False, init_from=src)
    assert tuned["step"] == 1  # a new run: its own step count
    state = read_checkpoint(tmp_path / "tuned" / "checkpoint.pt")
    weights = state["model"]
    # its lineage: the source's steps and data, and the steps of both stages together
    (stage,) = state["fine_tuned_from"]
    assert stage["step"] == CONFIG.train.max_steps and stage["checkpoint"] == str(src)
    assert stage["data"]["sha256"] == read_checkpoint(src)["data"]["sha256"]
    assert state["steps_total"] == CONFIG.train.max_steps + 1
    fresh = LatentDynamicsModel(CONFIG.model).state_dict()
    for k, v in source.items():
        assert (weights[k] - v).abs().max() < 1e-6, k
    assert max(float((fresh[k] - v).abs().max()) for k, v in source.items()) > 1e-2
    # a cosine schedule: every step's learning rate is logged and the optimiser follows it
    cos = train_model(CONFIG.override("train.max_steps=4", "train.lr_schedule=cosine",
                                      "train.lr=1e-3", "train.lr_final=1e-4", "train.log_every=1"),
                      straight["data"], tmp_path / "cosine", progress=False, init_from=src)
    assert cos["step"] == 4
    logged = [r["lr"] for r in read_curves(tmp_path / "cosine") if r["split"] == "train"]
    assert logged == pytest.approx([1e-3, 1e-4 + 9e-4 * 0.5 * (1 + np.cos(np.pi / 4)), 5.5e-4,
                                    1e-4 + 9e-4 * 0.5 * (1 + np.cos(3 * np.pi / 4))])
    saved = read_checkpoint(tmp_path / "cosine" / "checkpoint.pt")
    assert saved["optimizer"]["param_groups"][0]["lr"] == pytest.approx(logged[-1])
    # a second fine-tune from the first: two stages before it
    # (how filter_images re-linearises is not the model: --init takes other settings of it)
    twice = train_model(CONFIG.override("train.max_steps=2", "model.relinearize_passes=3"),
                        straight["data"], tmp_path / "twice",
                        progress=False, init_from=tmp_path / "tuned" / "checkpoint.pt")
    state = read_checkpoint(tmp_path / "twice" / "checkpoint.pt")
    assert state["config"]["model"]["relinearize_passes"] == 3
    assert twice["step"] == 2 and [s["step"] for s in state["fine_tuned_from"]] == [
        CONFIG.train.max_steps, 1]
    assert state["steps_total"] == CONFIG.train.max_steps + 1 + 2
    # resumed, a fine-tune keeps its lineage and counts on
    train_model(CONFIG.override("train.max_steps=3", "model.relinearize_passes=3",
                                "model.relinearize_damping=0.25"), straight["data"],
                tmp_path / "twice", resume=True, progress=False)
    resumed = read_checkpoint(tmp_path / "twice" / "checkpoint.pt")
    assert resumed["fine_tuned_from"] == state["fine_tuned_from"]
    assert resumed["steps_total"] == CONFIG.train.max_steps + 1 + 3
    with pytest.raises(ValueError, match=r"--init .*model\.z_dim: checkpoint 3 vs recipe 4"):
        train_model(CONFIG.override("model.z_dim=4"), straight["data"], tmp_path / "other",
                    progress=False, init_from=src)
    with pytest.raises(ValueError, match="pass one of them"):
        train_model(CONFIG, straight["data"], tmp_path / "tuned", resume=True, progress=False,
                    init_from=src)


def test_frame_dropout_leaves_frames_out_of_the_bound(straight, tmp_path):
    from lgssm_ppl.config import TrainConfig
    from lgssm_ppl.training.objective import ELBOLoss, dropout_mask

    assert dropout_mask(TrainConfig(), 4, 8, 0, 0) is None  # off by default
    t = TrainConfig(frame_dropout=0.3, seed=5)
    m = dropout_mask(t, 2000, 10, 7, 1)
    assert m.dtype == torch.bool and m[:, 0].all()  # the first frame is always kept
    assert abs(float((~m[:, 1:]).float().mean()) - 0.3) < 0.02
    assert torch.equal(m, dropout_mask(t, 2000, 10, 7, 1))  # a resumed run draws the same
    assert not torch.equal(m, dropout_mask(t, 2000, 10, 8, 1))
    head = dropout_mask(TrainConfig(frame_dropout=0.3, frame_dropout_span=4, seed=5), 2000, 10, 7, 1)
    assert head[:, 0].all() and head[:, 4:].all()  # only frames 1-3 are dropped
    assert abs(float((~head[:, 1:4]).float().mean()) - 0.3) < 0.03
    with pytest.raises(ValueError, match="frame_dropout_span must be an int >= 0"):
        CONFIG.override("train.frame_dropout_span=-2")
    with pytest.raises(ValueError, match=r"frame_dropout must be in \[0, 1\)"):
        CONFIG.override("train.frame_dropout=1.0")
    # a dropped frame neither is reconstructed nor measures: changing it leaves the loss alone
    model, _ = load_checkpoint(straight["out"] / "checkpoint.pt")
    x, u = collate(EpisodeDataset(straight["data"], window=6, stride=6), [0])
    mask = torch.ones(1, 6, dtype=torch.bool)
    mask[0, 3] = False
    other = x.clone()
    other[0, 3] = 1.0 - other[0, 3]
    loss = ELBOLoss(model)

    def at(images, mask):
        torch.manual_seed(0)
        return float(loss(images, u, 1.0, mask).detach())

    assert at(other, mask) == pytest.approx(at(x, mask), rel=1e-6)
    assert at(other, None) != pytest.approx(at(x, None), rel=1e-3)
    run = train_model(CONFIG.override("train.max_steps=2", "train.frame_dropout=0.5"),
                      straight["data"], tmp_path / "dropout", progress=False)
    assert run["step"] == 2
    assert all(np.isfinite(r["loss"]) for r in read_curves(tmp_path / "dropout") if "loss" in r)


def test_mirror_trains_on_each_window_or_its_mirror_image(straight, tmp_path):
    """train.mirror: a window is either itself or flipped left-right with its controls
    negated, half of them flipped, drawn from the seed and step; refused for the UR10."""
    from lgssm_ppl.config import TrainConfig
    from lgssm_ppl.training.objective import mirror_windows

    x, u = collate(EpisodeDataset(straight["data"], window=6, stride=6), list(range(14)))
    assert mirror_windows(TrainConfig(), x, u, 5, 0) == (x, u)  # off by default
    t = TrainConfig(mirror=True, seed=3)
    xm, um = mirror_windows(t, x, u, 5, 0)
    flipped = [torch.equal(xm[i], x[i].flip(-1)) and torch.equal(um[i], -u[i]) for i in range(14)]
    kept = [torch.equal(xm[i], x[i]) and torch.equal(um[i], u[i]) for i in range(14)]
    assert all(a != b for a, b in zip(flipped, kept)) and any(flipped) and any(kept)
    again = mirror_windows(t, x, u, 5, 0)  # a resumed run draws the same
    assert torch.equal(again[0], xm) and torch.equal(again[1], um)
    ones = torch.ones(4000, 1, 1)
    share = float((mirror_windows(t, torch.zeros(4000, 2, 1, 2, 2), ones, 6, 0)[1] < 0).float().mean())
    assert abs(share - 0.5) < 0.03
    run = train_model(CONFIG.override("train.max_steps=2", "train.mirror=true"),
                      straight["data"], tmp_path / "mirror", progress=False)
    assert run["step"] == 2
    assert all(np.isfinite(r["loss"]) for r in read_curves(tmp_path / "mirror") if "loss" in r)
    with pytest.raises(ValueError, match="train.mirror=true needs a task .* 'ur10' does not"):
        train_model(CONFIG.override("data.task=ur10", "train.mirror=true"), tmp_path / "none",
                    tmp_path / "ur10", progress=False)


def test_extra_data_joins_the_training_windows_and_is_checked(straight, tmp_path):
    """--extra-data: every window of another collection (here swing-up episodes, a task with
    the pendulum's frames) joins the training split; the checkpoint records the folder; a
    folder of other images is refused with what differs."""
    from lgssm_ppl.mcap_log import EpisodeWriter
    from lgssm_ppl.rollout import collect

    extra = tmp_path / "swingup"
    collect("pendulum_swingup", 2, extra, seed=7, n_frames=CONFIG.data.frames,
            task_options={"image_size": CONFIG.model.image_size}, progress=False)
    steps = 6  # smoke: 24 training windows, batch 8: 3 steps an epoch; with 8 more, 4
    plain = train_model(CONFIG.override(f"train.max_steps={steps}"), straight["data"],
                        tmp_path / "plain", progress=False)
    both = train_model(CONFIG.override(f"train.max_steps={steps}"), straight["data"],
                       tmp_path / "both", progress=False, extra_data=[extra])
    assert (plain["epoch"], both["epoch"]) == (2, 1)
    (info,) = read_checkpoint(tmp_path / "both" / "checkpoint.pt")["data"]["extra"]
    assert info["files"] == 2 and info["root"] == str(extra.resolve())
    with pytest.raises(ValueError, match="--extra-data folders differ"):
        train_model(CONFIG.override(f"train.max_steps={steps + 1}"), straight["data"],
                    tmp_path / "both", resume=True, progress=False)
    small = tmp_path / "small"
    for i in range(2):
        with EpisodeWriter(small / f"episode_{i:05d}.mcap",
                           {"task": "pendulum", "seed": i, "n_frames": 8, "image_shape": [1, 32, 32],
                            "action_dim": 1, "state_names": ["angle", "angular_velocity"]}) as w:
            for k in range(8):
                w.log_image("/camera/image", np.zeros((32, 32), np.uint8), k)
                w.log_vector("/state", k, [0.0, 0.0], k)
                if k < 7:
                    w.log_vector("/action", k, [0.0], k + 0.5)
    with pytest.raises(ValueError, match=r"images \[1, 32, 32\] .* expects 'pendulum' .* images "
                                         r"\[1, 64, 64\]"):
        train_model(CONFIG, straight["data"], tmp_path / "bad", progress=False, extra_data=[small])
    with pytest.raises(FileNotFoundError, match="no folder of episode logs"):
        train_model(CONFIG, straight["data"], tmp_path / "none", progress=False,
                    extra_data=[tmp_path / "missing"])


def test_checkpoints_count_the_environment_steps_of_their_data(straight, tmp_path, capsys):
    """meta["environment_steps"]: every episode's controls times its task's simulator steps
    per control, counted here from the episodes themselves; lgssm export --data records the
    count for a checkpoint written without it, once the folder is shown to be its data."""
    from lgssm_ppl.mcap_log import read_episode
    from lgssm_ppl.plugins import TASKS

    files = sorted(straight["data"].glob("*.mcap"))
    expected = 0
    for f in files:
        ep = read_episode(f)
        expected += len(ep.actions) * TASKS.get(ep.metadata["task"]).substeps
    src = straight["out"] / "checkpoint.pt"
    meta = read_checkpoint(src)
    assert expected > 0 and meta["environment_steps"] == expected
    assert meta["data"]["environment_steps"] == expected
    assert meta["data"]["control_steps"] == sum(len(read_episode(f).actions) for f in files)
    # a checkpoint from before the count: export --data takes it from its own data only
    raw = torch.load(src, weights_only=True)
    raw.pop("environment_steps")
    for key in ("control_steps", "environment_steps"):
        raw["data"].pop(key)
    old = tmp_path / "old.pt"
    torch.save(raw, old)
    out = tmp_path / "exported.pt"
    assert cli_main(["export", str(old), str(out), "--data", str(straight["data"])]) == 0
    assert read_checkpoint(out)["environment_steps"] == expected
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(files[0], other / files[0].name)
    capsys.readouterr()
    assert cli_main(["export", str(old), str(tmp_path / "bad.pt"), "--data", str(other)]) == 2
    assert "episodes" in capsys.readouterr().err and not (tmp_path / "bad.pt").exists()


def test_episodes_of_another_shape_name_the_overrides_that_fit_them(straight, tmp_path):
    """A recipe whose model takes other frames than the data's is refused before training, and
    the message names the overrides that would train on the data (here 64-px frames, which the
    conv nets take: no net change is named)."""
    small = CONFIG.override("data.image_size=32", "model.image_size=32", "model.encoder=mlp",
                            "model.decoder=mlp")
    with pytest.raises(ValueError, match=r"images \(1, 64, 64\).*train on these with "
                                         r"data.image_size=64 model.image_size=64$"):
        train_model(small, straight["data"], tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_an_empty_data_folder_names_the_collect_command(tmp_path, capsys):
    """Training never collects unasked: an empty folder is one line with the command that
    fills it (the same episodes --collect would have collected)."""
    empty = tmp_path / "episodes"
    assert cli_main(["train", "smoke", "--data", str(empty), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert (f"{empty} holds no episode logs (*.mcap); collect them first with `lgssm collect "
            f"pendulum --episodes 8 --frames 12 --seed 0 --option image_size=64 --out {empty}`, "
            "or pass --collect") in err
    assert not empty.exists() or not any(empty.iterdir())


def test_train_refuses_a_folder_being_written(straight, tmp_path):
    """--data while a collection writes it: a held writer lock or a .part file is refused,
    naming the writer's pid or the unfinished file."""
    from lgssm_ppl._atomic import folder_lock

    data = tmp_path / "episodes"
    shutil.copytree(straight["data"], data)
    with folder_lock(data):
        with pytest.raises(ValueError, match=f"another lgssm process is writing {data} "
                                             f"\\(pid {os.getpid()}\\)"):
            train_model(CONFIG, data, tmp_path / "locked", progress=False)
    (data / "episode_00008.1234-abcd.mcap.part").write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(ValueError, match=r"holds 1 unfinished \.part file\(s\) \(episode_00008"):
        train_model(CONFIG, data, tmp_path / "part", progress=False)
    assert not (tmp_path / "locked" / "checkpoint.pt").exists()
    assert not (tmp_path / "part" / "checkpoint.pt").exists()
    if hasattr(os, "mkfifo"):  # a FIFO named like an episode would block the first read forever
        (data / "episode_00008.1234-abcd.mcap.part").unlink()
        os.mkfifo(data / "episode_00008.mcap")
        with pytest.raises(ValueError, match="episode_00008.mcap is not a regular file"):
            train_model(CONFIG, data, tmp_path / "fifo", progress=False)


def test_the_checkpoint_records_the_one_listing_training_read(straight, tmp_path, monkeypatch):
    """The folder is listed once: an episode that appears after the listing (a collection
    resumed meanwhile) is neither trained on nor recorded, and the record lists exactly the
    files read, with their sizes and one SHA-256 over their names and bytes."""
    import hashlib

    import lgssm_ppl.training.trainer as trainer
    from lgssm_ppl.rollout import collect

    data = tmp_path / "episodes"
    shutil.copytree(straight["data"], data)
    real = trainer.train_val_sets

    def listed_then_grown(config, root, files):
        # the ninth episode of the same collection lands between the listing and the datasets
        collect(CONFIG.data.task, CONFIG.data.episodes + 1, data, seed=CONFIG.data.collect_seed,
                n_frames=CONFIG.data.frames, task_options={"image_size": 64}, progress=False)
        return real(config, root, files)

    monkeypatch.setattr(trainer, "train_val_sets", listed_then_grown)
    train_model(CONFIG.override("train.max_steps=1"), data, tmp_path / "run", progress=False)
    assert (data / "episode_00008.mcap").is_file()
    record = read_checkpoint(tmp_path / "run" / "checkpoint.pt")["data"]
    read = sorted(straight["data"].glob("*.mcap"))
    assert record["listing"] == [[p.name, p.stat().st_size] for p in read]
    assert record["files"] == 8 and record["root"] == str(data.resolve())
    h = hashlib.sha256()
    for p in read:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    assert record["sha256"] == h.hexdigest()
    # 24 training windows of the 8 episodes at batch 8 (9 episodes would split differently)
    assert read_checkpoint(tmp_path / "run" / "checkpoint.pt")["steps_per_epoch"] == 3


def test_calibrate_holds_the_run_lock_and_keeps_a_newer_checkpoint(straight, tmp_path, monkeypatch, capsys):
    """lgssm calibrate waits for no one: a folder a training run holds is refused; a checkpoint
    replaced while it measured is left as its writer wrote it, and nothing is written."""
    from lgssm_ppl._atomic import folder_lock
    import lgssm_ppl.training.calibrate as calibration

    run = tmp_path / "run"
    run.mkdir()
    path = run / "checkpoint.pt"
    shutil.copy(straight["out"] / "checkpoint.pt", path)
    before = path.read_bytes()
    with folder_lock(run):
        assert cli_main(["calibrate", str(path), "--no-progress"]) == 2
    assert f"lgssm calibrate: another lgssm process is writing {run} (pid {os.getpid()})" in \
        capsys.readouterr().err
    assert path.read_bytes() == before

    newer = read_checkpoint(path)
    newer["step"] = 31  # what a training run (or a copy) writes meanwhile
    real = calibration.measure_L_train

    def measured_while_replaced(*args, **kwargs):
        value = real(*args, **kwargs)
        torch.save(newer, path)
        return value

    monkeypatch.setattr(calibration, "measure_L_train", measured_while_replaced)
    assert cli_main(["calibrate", str(path), "--no-progress"]) == 2
    assert f"{path} changed while it was being calibrated" in capsys.readouterr().err
    assert read_checkpoint(path)["step"] == 31


def test_calibrate_refuses_a_folder_other_than_the_one_trained_on(straight, tmp_path, capsys):
    """The training split is a permutation of the folder's files: calibrating on a folder with
    an episode more, or one fewer, would measure validation episodes; both are refused."""
    from lgssm_ppl.rollout import collect

    path = tmp_path / "checkpoint.pt"
    shutil.copy(straight["out"] / "checkpoint.pt", path)
    before = path.read_bytes()
    grown, shrunk = tmp_path / "grown", tmp_path / "shrunk"
    shutil.copytree(straight["data"], grown)
    collect(CONFIG.data.task, CONFIG.data.episodes + 1, grown, seed=CONFIG.data.collect_seed,
            n_frames=CONFIG.data.frames, task_options={"image_size": 64}, progress=False)
    shutil.copytree(straight["data"], shrunk)
    (shrunk / "episode_00007.mcap").unlink()
    assert cli_main(["calibrate", str(path), "--data", str(grown), "--no-progress"]) == 2
    assert f"lgssm calibrate: {path}: --data {grown}: the data folder does not hold the 8 episodes " \
           "the checkpoint was trained on: 1 added (episode_00008.mcap)" in capsys.readouterr().err
    assert cli_main(["calibrate", str(path), "--data", str(shrunk), "--no-progress"]) == 2
    assert "1 missing (episode_00007.mcap)" in capsys.readouterr().err
    assert path.read_bytes() == before
    # a copy of the very folder is the same data
    same = tmp_path / "same"
    shutil.copytree(straight["data"], same)
    assert cli_main(["calibrate", str(path), "--data", str(same), "--no-progress"]) == 0


def test_export_embeds_only_the_evaluation_of_this_checkpoint(straight, tmp_path, capsys):
    """export --eval: results whose evaluate.json names another checkpoint file (by SHA-256)
    are refused; those of this file are embedded as its metrics_eval."""
    from lgssm_ppl.checkpoint import file_sha256
    from lgssm_ppl.report import write_section

    src = straight["out"] / "checkpoint.pt"
    other = tmp_path / "other.pt"
    state = read_checkpoint(src)
    state["L_train"] *= 2  # the same weights, calibrated otherwise: another file
    torch.save(state, other)
    for ckpt, run in ((other, tmp_path / "eval_other"), (src, tmp_path / "eval_src")):
        write_section(run, "evaluate", "Evaluation", data={"checkpoint": str(ckpt), "L_train": 1.0,
                                                           "checkpoint_sha256": file_sha256(ckpt)})
        write_section(run, "skill", "Skill", data={"model": {"mean": [0.1]}})
    out = tmp_path / "shipped.pt"
    assert cli_main(["export", str(src), str(out), "--eval", str(tmp_path / "eval_other")]) == 2
    err = capsys.readouterr().err
    assert f"its results are of {str(other)!r}" in err and f"not of {src} as it is now" in err
    assert not out.exists()
    assert cli_main(["export", str(src), str(out), "--eval", str(tmp_path / "eval_src")]) == 0
    assert read_checkpoint(out)["metrics_eval"] == {"skill": {"model": {"mean": [0.1]}},
                                                    "checkpoint": str(src), "L_train": 1.0,
                                                    "checkpoint_sha256": file_sha256(src)}


def test_report_draws_the_training_curves_from_the_metrics(straight, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(straight["out"], run)
    assert cli_main(["report", str(run)]) == 0
    assert (run / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![curves.png](curves.png)" in (run / "report.md").read_text()
    # lines that are no records (a number, no step, a torn last line) are skipped, not fatal
    with open(run / "metrics.jsonl", "a") as f:
        f.write('5\n{"split": "train"}\n{"split": "meta", "step": 30, "config": "x"}\n{"spl')
    assert len(read_curves(run)) == len(read_curves(straight["out"])) + 1
    assert cli_main(["report", str(run)]) == 0
