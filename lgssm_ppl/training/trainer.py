"""The training loop: :class:`Trainer` and :func:`train_model` (``lgssm train``).

Adam minimises the negative ELBO (:mod:`.objective`) averaged over the global batch; gradient
norms are clipped per network, and the dynamics (mixing) network stays at its initial weights
for ``train.dynamics_warmup_steps`` steps. The ELBO sample of micro-batch ``m`` at step ``s`` is
seeded by ``(seed, s, m)`` and the data order by ``(seed, epoch)`` (:mod:`.batches`), so a run
resumed from a checkpoint repeats, step for step, the run that was never interrupted.

The loop writes the checkpoint (:mod:`lgssm_ppl.checkpoint`) and ``metrics.jsonl``
(:mod:`.metrics_log`); ``lgssm report RUN`` draws the curves from those metrics.
"""
from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn

from lgssm_ppl.checkpoint import (CHECKPOINT_NAME, calibration_set, load_model_state, measure_L_train,
                                  measure_novelty, read_checkpoint, require_resumable, save_checkpoint,
                                  set_rng_state)
from lgssm_ppl.config import RunConfig
from lgssm_ppl.dataset import collate, data_record, environment_steps, finished_episode_files
from lgssm_ppl.training.batches import (collect_episodes, extra_dataset, micro_batch_size, micro_batches,
                                        train_val_sets)
from lgssm_ppl.training.metrics_log import METRICS_NAME, append_record, start_run
from lgssm_ppl.training.objective import (ELBOLoss, check_mirror, derived_seed, dropout_mask, loss_terms,
                                          mirror_windows, mixing_network_params, network_params)
from lgssm_ppl.training.process import (any_rank, barrier, from_main, mean_over_ranks, param_spread,
                                        setup_process)
from lgssm_ppl.training.run_dir import check_compatible, check_same_data, init_weights, own_run_directory

__all__ = ["Trainer", "train_model"]


class Trainer:
    """One training run of ``config`` into the run folder ``out``.

    Building a trainer lists the data folder once (refusing one that a writer holds), builds
    the datasets and the model; :meth:`fit` runs the loop: :meth:`resume` (with ``resume``),
    then :meth:`step` until ``train.max_steps`` or the time budget, :meth:`validate` every
    ``train.eval_every`` steps and :meth:`save` every ``train.checkpoint_every``, and the α
    calibration with the last save. Arguments as :func:`train_model`'s.
    """

    def __init__(self, config: RunConfig, data_dir, out: Path, *, resume: bool = False,
                 device: str = "cpu", progress: bool = True, init_from=None,
                 extra_data: Sequence = (), collect: bool = False):
        import pyro

        self.t0 = time.perf_counter()
        check_mirror(config)
        if init_from is not None and resume:
            raise ValueError("--init starts a new run from a checkpoint's weights and --resume "
                             "continues a run: pass one of them")
        # The model registers its parameters with pyro.module; a fresh store keeps a previous
        # run's tensors in this process from lingering there.
        pyro.clear_param_store()
        self.proc = setup_process(device)
        self.config, self.t, self.out = config, config.train, Path(out)
        self.root = Path(data_dir) if data_dir is not None else self.out / "episodes"
        self.ckpt_path, self.metrics_path = self.out / CHECKPOINT_NAME, self.out / METRICS_NAME
        self.resuming, self.progress, self.init_from = resume, progress, init_from
        self.global_step, self.saved, self.last_val = 0, None, None
        self.lineage, self.base_steps = None, 0  # the stages before this run (fine-tuning), their steps
        self.stopped_early, self.last_ckpt_step = False, -1
        self._prepare_data([Path(p) for p in extra_data], collect)
        self._build_model()

    # -- setting up --------------------------------------------------------------------------

    def _prepare_data(self, extra_roots: list[Path], collect: bool) -> None:
        """List the data folders once (rank 0, shared with the others), record them, and build
        the training and validation windows."""
        listing, failed = None, None
        if self.proc.main:
            try:
                listing = self._list_data(extra_roots, collect)
            except (ValueError, OSError) as err:
                if not self.proc.distributed:
                    raise
                failed = err  # raised once every rank has heard of it, so none waits on rank 0
        barrier(self.proc)
        listing, message = from_main(self.proc, (listing, None if failed is None else str(failed)))
        if failed is not None:
            raise failed
        if message is not None:
            raise ValueError(f"rank 0: {message}")
        self.files, extra = listing
        self.train_set, self.val_set = train_val_sets(self.config, self.root, self.files)
        if extra_roots:
            self.train_set = torch.utils.data.ConcatDataset(
                [self.train_set, *(extra_dataset(self.config, p, f) for p, f in zip(extra_roots, extra))])
        self.micro = micro_batch_size(self.config, self.proc.world_size)
        self.steps_per_epoch = len(self.train_set) // self.t.batch_size

    def _list_data(self, extra_roots: list[Path], collect: bool) -> tuple[list, list]:
        """Rank 0: ``(files, extra files)``, the one listing of the data folder (collected
        first with ``collect``) and the extra folders, and their record ``data_info``."""
        if self.ckpt_path.exists() and not self.resuming:
            raise ValueError(f"{self.ckpt_path} exists; pass --resume to continue that run, or "
                             "choose another --out")
        if self.resuming and not self.ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {self.ckpt_path}")
        files = finished_episode_files(self.root)
        if not files:
            files = collect_episodes(self.config, self.root, collect, self.progress)
        extra = [finished_episode_files(p, "--extra-data") for p in extra_roots]
        self.data_info = data_record(self.root, files)
        if extra_roots:
            self.data_info["extra"] = [data_record(p, f) for p, f in zip(extra_roots, extra)]
        return files, extra

    def _build_model(self) -> None:
        from lgssm_ppl.model import LatentDynamicsModel

        torch.manual_seed(self.t.seed)
        self.model = LatentDynamicsModel(self.config.model).to(self.proc.device)
        conv = getattr(self.model.encoder, "choice", None) or getattr(self.model.decoder, "choice", None)
        if self.proc.main and conv is not None:
            from lgssm_ppl.precision import describe

            print(f"lgssm train: {describe(conv)}", file=sys.stderr)
        if self.init_from is not None:
            self.lineage, self.base_steps = init_weights(self.model, self.config, self.init_from,
                                                         self.proc.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.t.lr)

    def resume(self) -> bool:
        """Load the run folder's checkpoint: weights, optimiser, RNG states and step, after
        checking that it is this run on the same data. False when it has already reached
        ``train.max_steps`` (nothing is loaded then)."""
        saved = read_checkpoint(self.ckpt_path, map_location=self.proc.device)
        require_resumable(saved, self.ckpt_path)
        check_compatible(saved["config"], self.config, self.ckpt_path)
        self.saved, self.last_val = saved, (saved.get("metrics") or {}).get("val")
        if int(saved["step"]) >= self.t.max_steps:
            if self.proc.main:
                print(f"lgssm train: {self.ckpt_path} already finished at step {int(saved['step'])} "
                      f"(train.max_steps={self.t.max_steps}); nothing to do. Raise train.max_steps "
                      "to train on", file=sys.stderr)
            return False
        load_model_state(self.model, saved["model"], self.ckpt_path)
        self.optimizer.load_state_dict(saved["optimizer"])
        set_rng_state({**saved["rng"], "torch": saved["rng"]["torch"].cpu()})
        self.global_step = self.last_ckpt_step = int(saved["step"])
        if saved.get("fine_tuned_from") is not None:
            self.lineage = saved["fine_tuned_from"]
            self.base_steps = int(saved.get("steps_total", self.global_step)) - self.global_step
        if self.proc.main:
            check_same_data(saved, self.data_info, self.root, self.ckpt_path)
        return True

    def _build_objective(self) -> None:
        self.loss_module = ELBOLoss(self.model, fast=self.t.fast_step, announce=self.proc.main)
        if self.proc.distributed:
            dev = self.proc.device
            self.ddp = nn.parallel.DistributedDataParallel(
                self.loss_module, device_ids=[dev.index] if dev.type == "cuda" else None)
        else:
            self.ddp = self.loss_module
        self.groups = network_params(self.model)
        self.mixing = mixing_network_params(self.model)
        self.parts_per_rank = self.t.batch_size // self.micro // self.proc.world_size
        # Each micro-batch's summed -ELBO times world/batch: DDP's gradient average over ranks
        # then equals the gradient of the mean -ELBO per sequence over the global batch.
        self.scale = self.proc.world_size / self.t.batch_size

    # -- the loop ----------------------------------------------------------------------------

    def step(self, batches) -> dict[str, Any]:
        """One optimiser step on this rank's micro-batches of the global batch (from the
        iterator ``batches``). Returns ``loss`` (the batch's mean -ELBO per sequence, over all
        ranks), ``kl_scale``, the pre-clip gradient ``norms`` and the last micro-batch ``x, u``."""
        t, proc, step = self.t, self.proc, self.global_step
        kl_scale = t.kl_scale(step)
        for group in self.optimizer.param_groups:
            group["lr"] = t.lr_at(step)
        self.optimizer.zero_grad(set_to_none=True)
        local = torch.zeros((), dtype=torch.float64, device=proc.device)
        for j in range(self.parts_per_rank):
            x, u = next(batches)
            x, u = x.to(proc.device, non_blocking=True), u.to(proc.device, non_blocking=True)
            m = proc.rank + j * proc.world_size  # this micro-batch's index in the global batch
            x, u = mirror_windows(t, x, u, step, m)
            torch.manual_seed(derived_seed(t.seed, "elbo", step, m))
            mask = dropout_mask(t, x.shape[0], x.shape[1], step, m)
            mask = None if mask is None else mask.to(proc.device)
            sync = j == self.parts_per_rank - 1 or not proc.distributed
            with contextlib.nullcontext() if sync else self.ddp.no_sync():
                loss = self.ddp(x, u, kl_scale, mask) * self.scale
                loss.backward()
            local += loss.detach().double()
        if not torch.isfinite(local):
            raise ValueError(
                f"the ELBO became {float(local)} at step {step}; lower train.lr or check the data "
                f"(last good checkpoint: {self.ckpt_path if self.last_ckpt_step >= 0 else 'none'})"
            )
        mean_over_ranks(proc, local)
        if step < t.dynamics_warmup_steps:
            # Phase one: the mixing network stays at its initial weights.
            for p in self.mixing:
                p.grad = None
        norms = {f"grad_{name}": float(torch.nn.utils.clip_grad_norm_(params, t.clip_norm))
                 for name, params in self.groups.items() if any(p.grad is not None for p in params)}
        self.optimizer.step()
        self.global_step += 1
        return {"loss": float(local), "kl_scale": kl_scale, "norms": norms, "x": x, "u": u}

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Negative ELBO per sequence (and its parts) over a fixed subset of the validation
        windows, with fixed ELBO samples, so that evaluations at different steps compare."""
        t, model = self.t, self.model
        g = torch.Generator().manual_seed(derived_seed(t.seed, "val"))
        subset = torch.randperm(len(self.val_set), generator=g)[: t.val_size].tolist()
        micro = t.micro_batch_size or t.batch_size
        was_training = model.training
        model.eval()
        sums = {"loss": 0.0, "recon": 0.0, "kl": 0.0}
        for m, start in enumerate(range(0, len(subset), micro)):
            idx = subset[start:start + micro]
            x, u = collate(self.val_set, idx)
            x, u = x.to(self.proc.device), u.to(self.proc.device)
            torch.manual_seed(derived_seed(t.seed, "val", m))
            sums["loss"] += float(self.loss_module(x, u))
            torch.manual_seed(derived_seed(t.seed, "val-terms", m))
            for k, v in loss_terms(model, x, u, 1.0).items():
                sums[k] += v * len(idx)
        model.train(was_training)
        return {k: v / len(subset) for k, v in sums.items()}

    def save(self, L_train=None, novelty=None) -> None:
        """Write the checkpoint (rank 0; and ``checkpoint_stepNNNNNN.pt`` with
        ``train.keep_checkpoints``), after checking that every rank holds the same weights."""
        spread = param_spread(self.model, self.proc)
        if spread != 0.0:
            raise RuntimeError(f"parameters differ between ranks by up to {spread:g}; DDP lost sync")
        if self.proc.main:
            step = self.global_step
            meta = dict(step=step, epoch=step // self.steps_per_epoch, L_train=L_train, data=self.data_info,
                        init_from=None if self.init_from is None else str(self.init_from),
                        metrics={"val": self.last_val}, steps_per_epoch=self.steps_per_epoch,
                        distributed={"world_size": self.proc.world_size, "param_spread": spread})
            if self.lineage is not None:
                meta.update(fine_tuned_from=self.lineage, steps_total=self.base_steps + step)
            meta["environment_steps"] = environment_steps(self.data_info, self.lineage)
            if novelty is not None:  # every novelty score's training quantiles (lgssm calibrate's)
                meta["novelty_calibration"] = novelty.to_dict()
            save_checkpoint(self.ckpt_path, self.model, self.config, optimizer=self.optimizer, **meta)
            if self.t.keep_checkpoints:
                save_checkpoint(self.out / f"checkpoint_step{step:06d}.pt", self.model, self.config,
                                optimizer=self.optimizer, **meta)
        barrier(self.proc)

    def _after_step(self, result: dict, epoch: int, bar) -> bool:
        """Log, validate and checkpoint as the schedule says after a step; True to stop."""
        t, step, main = self.t, self.global_step, self.proc.main
        if main and (step % t.log_every == 0 or step == t.max_steps):
            torch.manual_seed(derived_seed(t.seed, "terms", step))
            terms = loss_terms(self.model, result["x"], result["u"], result["kl_scale"])
            append_record(self.metrics_path, {
                "split": "train", "step": step, "epoch": epoch, "loss": result["loss"], **terms,
                "kl_scale": result["kl_scale"], "lr": t.lr_at(step - 1), **result["norms"],
                "time": time.perf_counter() - self.t0})
            bar.set_postfix(loss=f"{result['loss']:.1f}", recon=f"{terms['recon']:.1f}",
                            kl=f"{terms['kl']:.1f}", refresh=False)
        if main and (step % t.eval_every == 0 or step == t.max_steps):
            self.last_val = {"split": "val", "step": step, "epoch": epoch, **self.validate(),
                             "time": time.perf_counter() - self.t0}
            append_record(self.metrics_path, self.last_val)
            bar.write(f"step {step}: val -ELBO {self.last_val['loss']:.2f} "
                      f"(recon {self.last_val['recon']:.2f}, kl {self.last_val['kl']:.2f})")
        over_time = any_rank(self.proc, t.max_time_s > 0 and time.perf_counter() - self.t0 > t.max_time_s)
        if step % t.checkpoint_every == 0 and step < t.max_steps and not over_time:
            self.save()
            self.last_ckpt_step = step
        self.stopped_early = over_time and step < t.max_steps
        return over_time or step >= t.max_steps

    def fit(self) -> dict[str, Any]:
        """Run the loop to ``train.max_steps`` (or the time budget) and save; returns the
        summary :func:`train_model` describes."""
        from tqdm.auto import tqdm

        if self.resuming and not self.resume():
            return self._summary(int(self.saved["step"]), self.saved.get("L_train"), 0.0, finished=True)
        start_step = self.global_step
        if self.proc.main:
            start_run(self.metrics_path, {
                "step": start_step, "config": self.config.to_dict(), "world_size": self.proc.world_size,
                "resumed": self.resuming, "init_from": None if self.init_from is None else str(self.init_from)})
        self._build_objective()
        t = self.t
        bar = tqdm(total=t.max_steps, initial=self.global_step, desc=f"train {self.config.name}",
                   unit="step", disable=not (self.progress and self.proc.main), dynamic_ncols=True)
        self.model.train()
        stop = False
        while self.global_step < t.max_steps and not stop:
            epoch, loader = micro_batches(self.config, self.train_set, self.proc.rank,
                                          self.proc.world_size, self.global_step)
            batches = iter(loader)
            for _ in range(self.global_step % self.steps_per_epoch, self.steps_per_epoch):
                result = self.step(batches)
                bar.update(1)
                if self._after_step(result, epoch, bar):
                    stop = True
                    break
        bar.close()
        L_train, novelty = self._calibration()
        self.save(L_train, novelty=novelty)
        return self._summary(self.global_step, L_train, time.perf_counter() - self.t0,
                             steps=self.global_step - start_step)

    def _calibration(self):
        """``(L_train, novelty calibration)`` of the trained weights over the training split,
        or ``(None, None)`` (``train.calibrate`` off, another rank, a run stopped by its time
        budget, which stays resumable)."""
        if not (self.t.calibrate and self.proc.main and not self.stopped_early):
            return None, None
        kw = dict(batch_size=self.micro, device=self.proc.device, progress=self.progress)
        L_train = measure_L_train(self.model, calibration_set(self.config, self.root, self.files), **kw)
        # the novelty plugins' calibration too, so a trained model filters with α at once
        return L_train, measure_novelty(self.model, self.config, self.root, files=self.files, **kw)

    def _summary(self, step: int, L_train, seconds: float, steps: int = 0, finished: bool = False) -> dict:
        saved = self.saved if finished else None
        return {
            "checkpoint": str(self.ckpt_path), "step": step,
            "epoch": saved.get("epoch") if finished else step // self.steps_per_epoch,
            "L_train": L_train, "val": self.last_val, "seconds": seconds,
            "seconds_per_step": seconds / steps if steps else math.nan,
            "world_size": self.proc.world_size, "stopped_early": self.stopped_early,
            "rank": self.proc.rank, "finished": finished,
        }


def train_model(config: RunConfig, data_dir: str | os.PathLike | None = None,
                out_dir: str | os.PathLike | None = None, *, resume: bool = False, device: str = "cpu",
                progress: bool = True, init_from: str | os.PathLike | None = None,
                extra_data: Sequence[str | os.PathLike] = (), collect: bool = False) -> dict[str, Any]:
    """Train ``config`` with Pyro SVI on the episodes of ``data_dir``.

    Runs unchanged under ``torchrun --nproc_per_node N`` (DistributedDataParallel; gloo on CPU,
    nccl on CUDA): every rank takes its share of each global batch, rank 0 writes checkpoints,
    metrics and the progress bar.

    Args:
        config: the run (see :mod:`lgssm_ppl.config` and ``recipes/``).
        data_dir: episodes directory; default ``<out_dir>/episodes``. It is listed once; a
            folder a writer holds (its lock, or ``.part`` files) is refused, and the checkpoint
            records the files read (names, sizes, a SHA-256 over names and bytes).
        out_dir: run directory; default ``logs/<config.name>``. Receives ``checkpoint.pt``
            (and ``checkpoint_step%06d.pt`` with ``train.keep_checkpoints``) and
            ``metrics.jsonl`` (:mod:`lgssm_ppl.training.metrics_log`).
        resume: continue from ``<out_dir>/checkpoint.pt``; without it an existing checkpoint is
            an error (nothing is overwritten by accident).
        device: ``"cpu"`` or ``"cuda"``.
        progress: show the tqdm bar (rank 0 only).
        init_from: fine-tune: start from the weights of this checkpoint (a path, or a shipped
            pretrained name such as ``"pendulum"``) instead of a fresh initialisation. Its model
            config must equal ``config.model`` (a ``ValueError`` names what differs); the
            optimiser, the step count and the schedules start afresh. Not with ``resume``.
        extra_data: more episode folders whose windows join the training split (all their
            episodes), e.g. closed-loop control logs collected with the model (on-policy
            data). Their frames and controls must fit the model (a ``ValueError`` says what
            differs); validation and the alpha calibration stay on ``data_dir``.
        collect: when ``data_dir`` holds no episodes, collect ``config.data``'s into it first
            (announced on stderr). Without it an empty folder is a ``ValueError`` naming the
            ``lgssm collect`` command that writes them.

    The run directory belongs to one run at a time (its writer lock, held by rank 0): a second
    ``train_model`` into it is a ``ValueError``. Resuming a run that has reached
    ``train.max_steps`` changes nothing and returns its summary with ``finished`` true.

    Returns:
        summary dict: ``checkpoint`` (path), ``step``, ``epoch``, ``L_train``, ``val`` (last
        validation record), ``seconds``, ``seconds_per_step`` (this invocation), ``world_size``,
        ``stopped_early`` (the time budget ended it), ``rank``, ``finished`` (true when a
        resumed run had nothing left to do).
    """
    out = Path(out_dir) if out_dir is not None else Path("logs") / config.name
    # torchrun's rank is known before its process group is joined
    owner = own_run_directory(out) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext()
    with owner:
        return Trainer(config, data_dir, out, resume=resume, device=device, progress=progress,
                       init_from=init_from, extra_data=tuple(extra_data or ()), collect=collect).fit()
