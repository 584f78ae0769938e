"""The training objective: the negative ELBO (eq. 8), its seeded augmentations, and the
parameter groups the optimiser clips and schedules.

Per sequence the ELBO is

    E_q(a|x) [ log p(x | a) + log p(a | u) - log q(a | x) ]

with ``log p(a | u)`` the exact Kalman marginal (eq. 9), estimated by Pyro's ``Trace_ELBO``
from one reparameterised sample of ``a``, or by the same sum computed directly
(:mod:`lgssm_ppl.training.fast_step`, ``train.fast_step``). Every random draw here comes from a generator seeded
by the run's seed and the step, so a resumed run draws what the uninterrupted one drew.
"""
from __future__ import annotations

import hashlib
import sys
from typing import Any, Optional

import torch
from torch import nn

__all__ = ["ELBOLoss", "derived_seed", "dropout_mask", "mirror_windows", "check_mirror",
           "loss_terms", "network_params", "mixing_network_params"]


class ELBOLoss(nn.Module):
    """``forward(x, u, kl_scale) -> -ELBO`` summed over the batch (eq. 8).

    Args:
        model: a :class:`~lgssm_ppl.model.LatentDynamicsModel`; its ``model`` and ``guide`` are
            the Pyro program pair, and ``Trace_ELBO`` on them is the definition.
        fast: compute the same loss directly (:func:`~lgssm_ppl.training.fast_step.direct_loss`)
            where :func:`~lgssm_ppl.training.fast_step.fast_step_reason` finds the model's
            plugins covered; false (``train.fast_step=false``) always runs ``Trace_ELBO``.
        announce: say on stderr why the reference runs where ``fast`` was asked for.

    ``reason`` says why the reference runs (None on the fast path). ``forward`` takes
    ``x (B, T, C, H, W)`` in [0, 1] and ``u (B, T-1, Du)`` and returns a scalar. A module, so
    that DistributedDataParallel can wrap it.
    """

    def __init__(self, model: nn.Module, fast: bool = False, announce: bool = False):
        super().__init__()
        self.model = model
        import pyro.infer

        from lgssm_ppl.training.fast_step import fast_step_reason

        self.elbo = pyro.infer.Trace_ELBO()
        self.reason: Optional[str] = fast_step_reason(model) if fast else "train.fast_step=false"
        if fast and announce and self.reason is not None:
            print(f"lgssm train: the reference Trace_ELBO step runs: {self.reason}", file=sys.stderr)

    def forward(self, x: torch.Tensor, u: torch.Tensor, kl_scale: float = 1.0,
                mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        if self.reason is None:
            from lgssm_ppl.training.fast_step import direct_loss

            return direct_loss(self.model, x, u, kl_scale, mask)
        return self.elbo.differentiable_loss(self.model.model, self.model.guide, x, u,
                                             mask=mask, kl_scale=kl_scale)


def derived_seed(*parts: Any) -> int:
    """A 63-bit seed that is a fixed function of ``parts`` (stable across processes and runs)."""
    digest = hashlib.sha256(":".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def dropout_mask(t, batch: int, frames: int, *seed_parts) -> Optional[torch.Tensor]:
    """The training mask ``(batch, frames)`` bool of ``t.frame_dropout`` (a :class:`TrainConfig`;
    None when it is 0): frame 0 always kept, each later frame dropped with probability
    ``frame_dropout`` (only frames ``< frame_dropout_span`` where that is > 0), from a
    generator seeded by ``(t.seed, "dropout", *seed_parts)`` so that a resumed run draws the
    same masks."""
    if t.frame_dropout == 0.0:
        return None
    g = torch.Generator().manual_seed(derived_seed(t.seed, "dropout", *seed_parts))
    keep = torch.rand(batch, frames, generator=g) >= t.frame_dropout
    keep[:, 0] = True
    if t.frame_dropout_span:
        keep[:, t.frame_dropout_span:] = True
    return keep


def mirror_windows(t, x: torch.Tensor, u: torch.Tensor, *seed_parts):
    """``train.mirror``: each window of ``x (B, T, C, H, W)``, ``u (B, T - 1, Du)`` replaced by
    its left-right mirror image (frames flipped along the width, controls negated) with
    probability 1/2, from a generator seeded by ``(t.seed, "mirror", *seed_parts)`` so that a
    resumed run draws the same. Returns ``(x, u)``, unchanged when ``t.mirror`` is false."""
    if not t.mirror:
        return x, u
    g = torch.Generator().manual_seed(derived_seed(t.seed, "mirror", *seed_parts))
    flip = (torch.rand(x.shape[0], generator=g) < 0.5).to(x.device)
    x = torch.where(flip.view(-1, *([1] * (x.dim() - 1))), x.flip(-1), x)
    u = torch.where(flip.view(-1, *([1] * (u.dim() - 1))), -u, u)
    return x, u


def check_mirror(config) -> None:
    """``train.mirror`` only where the task says its mirror image is an episode of it."""
    if not config.train.mirror:
        return
    from lgssm_ppl.tasks.base import require_mirror_symmetric

    require_mirror_symmetric(config.data.task, "train.mirror=true", repr(config.data.task),
                             fix="leave train.mirror=false for this task")


def loss_terms(model: nn.Module, x: torch.Tensor, u: torch.Tensor, kl_scale: float) -> dict[str, float]:
    """Per-sequence ELBO parts for the progress bar and the curves: ``recon = -log p(x|a)`` and
    ``kl = log q(a|x) - log p(a|u)`` (one-sample estimates, ``model.loss_terms``)."""
    with torch.no_grad():
        t = model.loss_terms(x, u, kl_scale=kl_scale)
    return {"recon": -float(t["recon"]), "kl": float(t["kl"])}


def network_params(model: nn.Module) -> dict[str, list[nn.Parameter]]:
    """Parameters grouped by network (encoder, decoder, dynamics, rest) for per-network clipping."""
    groups: dict[str, list[nn.Parameter]] = {}
    seen: set[int] = set()
    for name in ("encoder", "decoder", "dynamics"):
        params = [p for p in getattr(model, name).parameters() if p.requires_grad]
        groups[name] = params
        seen.update(id(p) for p in params)
    groups["rest"] = [p for p in model.parameters() if p.requires_grad and id(p) not in seen]
    return {k: v for k, v in groups.items() if v}


def mixing_network_params(model: nn.Module) -> list[nn.Parameter]:
    """The dynamics network's own parameters: everything in ``model.dynamics`` except the base
    matrices and noise parameters every dynamics plugin shares (``LinearGaussianDynamics``).
    They stay at their initial weights for ``train.dynamics_warmup_steps`` steps."""
    from lgssm_ppl.dynamics import LinearGaussianDynamics

    with torch.device("meta"):  # names only; a meta build draws nothing from the RNG
        shared = {n for n, _ in LinearGaussianDynamics(model.config).named_parameters()}
    return [p for n, p in model.dynamics.named_parameters() if n not in shared]
