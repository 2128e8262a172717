r"""The backbone protocol: what a forecaster exposes so that the OMM and the PEM can plug in.

Razali & Demiris, AAAI 2024, replace a backbone's final object decoder by the OMM (eqs. 2–4,
10–12) and wrap its final human decoder Ψ inside the PEM (eqs. 5–8, 13–17). For that a backbone
needs to expose only three things (``backbones.md`` §2):

- whether it is **autoregressive** (one future step at a time, fed back its own outputs) or
  one-shot (all T2 steps at once);
- per entity and step, the **features** g_j^t that its final heads read (objects first, human
  last);
- what its native **object and human heads** output: absolute poses while reconstructing the
  observed window, displacements from the frame fed last while forecasting.

A backbone is an ``nn.Module`` with:

- ``autoregressive: bool`` and ``feature_dim: int`` (F);
- ``start(batch, human, fingers, objects, memory=None) -> (BackboneOutput, state)``: encode a
  bimanual past (B, T1, ...) and return the first future step's outputs (autoregressive) or all
  T2 steps (one-shot), plus any state;
- ``step(state, human, fingers, objects) -> (BackboneOutput, state)``: autoregressive only; take
  the frame the modules produced (refined pose, gated objects), return the next step's outputs;
- optionally ``reconstruct(batch) -> BackboneOutput``: the bimanual past over the T1 observed
  frames from the unimanual observation (absolute poses); its ``memory`` is handed to ``start``
  when the forecast continues from this reconstruction;
- optionally ``samples: int`` (evaluation averages that many stochastic runs) and
  ``teacher_forcing: float`` (training feeds the true frame with that probability per window).

:func:`check_backbone` enforces the protocol at wrap time, on a probe batch, with messages that
name what is missing or mis-shaped.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

from omm_pem.data.batch import Batch
from omm_pem.data.random_batch import random_batch
from omm_pem.model.config import ForecasterConfig
from omm_pem.model.output import StageOutput

__all__ = ["Backbone", "BackboneOutput", "BackboneError", "check_backbone", "check_output", "attach_loss",
           "tile_batch", "mean_of_runs"]  # fmt: skip

_EXACT_MEAN = ("human", "objects", "human_base", "object_proposal", "fingers", "fingers_base")


class BackboneError(ValueError):
    """A backbone does not implement the protocol: a member is missing or an output is mis-shaped."""


@dataclass
class BackboneOutput:
    """What a backbone's final heads produce, and the features they read.

    Leading dimensions are (B, T) for ``reconstruct`` and one-shot ``start``, (B,) for
    autoregressive ``start`` and ``step``.

    Attributes:
        objects (Tensor): the native object head, x̂_φ before gating, (..., N, K, D): absolute in
            reconstruction, the displacement from the frame fed last in forecasting.
        human (Tensor): the native human head, ŷ_Ψ, (..., J, D), same convention.
        fingers (Tensor | None): finger angles, (..., 2, F_h), same convention; None without.
        features (Tensor | None): g, (..., N+1, F), objects first, human last; None only for a
            backbone that was built without exposing features (it cannot carry the modules).
        memory (Any): ``reconstruct`` only: what ``start`` may reuse when forecasting from this
            reconstruction (a backbone whose forecast reuses its reconstruction pass); None otherwise.
        auxiliary_loss (Tensor | None): a weighted scalar the backbone also minimises (Mod's KL);
            the wrapper adds its gradient in the backward pass of the stage it belongs to.
    """

    objects: torch.Tensor
    human: torch.Tensor
    fingers: torch.Tensor | None = None
    features: torch.Tensor | None = None
    memory: Any = None
    auxiliary_loss: torch.Tensor | None = None


@runtime_checkable
class Backbone(Protocol):
    """The members a backbone must have (see the module docstring for the optional ones)."""

    autoregressive: bool
    feature_dim: int

    def start(
        self,
        batch: Batch,
        human: torch.Tensor,
        fingers: torch.Tensor | None,
        objects: torch.Tensor,
        memory: Any = None,
    ) -> tuple[BackboneOutput, Any]: ...

    def step(
        self,
        state: Any,
        human: torch.Tensor,
        fingers: torch.Tensor | None,
        objects: torch.Tensor,
    ) -> tuple[BackboneOutput, Any]: ...


def check_output(
    where: str,
    out: Any,
    lead: tuple[int, ...],
    config: ForecasterConfig,
    feature_dim: int | None,
) -> None:
    """Check one :class:`BackboneOutput` against the sizes of ``config``.

    Args:
        where (str): the call that produced it, for the message (e.g. ``"reconstruct(batch)"``).
        out (Any): the value to check.
        lead (tuple[int, ...]): expected leading dimensions, (B, T) or (B,).
        config (ForecasterConfig): J, D, N, K, fingers.
        feature_dim (int | None): F when features are required, None when they may be absent.

    Raises:
        BackboneError: naming the field, the shape received and the one expected.
    """
    if not isinstance(out, BackboneOutput):
        raise BackboneError(f"backbone.{where}: expected a BackboneOutput, got {type(out).__name__}")
    c = config
    names = "(B, T, " if len(lead) == 2 else "(B, "
    expected = {
        "objects": (c.num_objects, c.markers, c.dims, "N, K, D)"),
        "human": (c.num_joints, c.dims, "J, D)"),
        "fingers": (2, c.fingers, "2, F_h)") if c.fingers else None,
    }
    if feature_dim is not None:
        expected["features"] = (c.num_objects + 1, feature_dim, "N+1, F) with objects first, human last")
    for name, spec in expected.items():
        value = getattr(out, name)
        if spec is None:
            if value is not None:
                raise BackboneError(f"backbone.{where}.{name}: the config has no fingers, expected None, "
                                    f"got shape {tuple(value.shape)}")  # fmt: skip
            continue
        want = (*lead, *spec[:-1])
        if value is None:
            raise BackboneError(f"backbone.{where}.{name}: missing (None); expected a tensor of shape "
                                f"{want} {names}{spec[-1]}")  # fmt: skip
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != want:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise BackboneError(f"backbone.{where}.{name}: expected shape {want} {names}{spec[-1]}, got {got}")
    aux = out.auxiliary_loss
    if aux is not None and (not isinstance(aux, torch.Tensor) or aux.dim() != 0):
        raise BackboneError(f"backbone.{where}.auxiliary_loss: expected a scalar tensor or None, got {aux!r}")


def _members(backbone: nn.Module, need_features: bool) -> None:
    if not isinstance(backbone, nn.Module):
        raise BackboneError(f"backbone: expected an nn.Module implementing the Backbone protocol, "
                            f"got {type(backbone).__name__}")  # fmt: skip
    name = type(backbone).__name__
    missing = []
    if not isinstance(getattr(backbone, "autoregressive", None), bool):
        missing.append("autoregressive (bool)")
    if not callable(getattr(backbone, "start", None)):
        missing.append("start(batch, human, fingers, objects, memory=None)")
    if getattr(backbone, "autoregressive", False) and not callable(getattr(backbone, "step", None)):
        missing.append("step(state, human, fingers, objects), required when autoregressive")
    width = getattr(backbone, "feature_dim", None)
    if need_features and (isinstance(width, bool) or not isinstance(width, int) or width < 1):
        missing.append(f"feature_dim (a positive int, needed by the OMM and the PEM; got {width!r})")
    if missing:
        raise BackboneError(f"backbone: {name} lacks {'; '.join(missing)}")
    for attr, kind in (("samples", int), ("teacher_forcing", (int, float))):
        value = getattr(backbone, attr, None)
        if value is not None and (isinstance(value, bool) or not isinstance(value, kind)):
            raise BackboneError(f"backbone.{attr}: expected {kind}, got {value!r}")


def check_backbone(backbone: nn.Module, config: ForecasterConfig, need_features: bool) -> None:
    """Check the protocol's members, then run a probe batch through every call and check shapes.

    The probe runs in evaluation mode without gradients and with the random state restored, so
    it changes neither the weights, nor normalisation statistics, nor later random draws.

    Args:
        backbone (nn.Module): the backbone to check.
        config (ForecasterConfig): the data sizes the backbone is meant for.
        need_features (bool): the OMM or the PEM will read the features, so they must be there.

    Raises:
        BackboneError: naming the missing member or the mis-shaped output.
    """
    _members(backbone, need_features)
    c = config
    width = backbone.feature_dim if need_features else None
    param = next(iter(backbone.parameters()), None)
    device = param.device if param is not None else torch.device("cpu")
    batch = random_batch(
        2, num_joints=c.num_joints, dims=c.dims, fingers=c.fingers, num_objects=c.num_objects,
        markers=c.markers, num_classes=c.num_classes, bps_size=c.bps_size, observed=c.observed,
        future=c.future, arm_index=torch.tensor(c.arm_index), seed=0,
    ).to(device)  # fmt: skip
    B, T1, T2 = 2, c.observed, c.future
    cuda = [device.index or 0] if device.type == "cuda" else []
    was_training = backbone.training
    backbone.eval()
    try:
        with torch.no_grad(), torch.random.fork_rng(devices=cuda):
            memory = None
            if callable(getattr(backbone, "reconstruct", None)):
                rec = backbone.reconstruct(batch)
                check_output("reconstruct(batch)", rec, (B, T1), c, width)
                memory = rec.memory
            past = (batch.past("human"), batch.past("fingers"), batch.past("objects"))
            lead = (B,) if backbone.autoregressive else (B, T2)
            for mem in (memory, None) if memory is not None else (None,):
                out, state = _pair("start(batch, human, fingers, objects, memory)",
                                   backbone.start(batch, *past, memory=mem))  # fmt: skip
                check_output("start(batch, human, fingers, objects, memory)", out, lead, c, width)
            if backbone.autoregressive:
                frame = (batch.human[:, T1], None if batch.fingers is None else batch.fingers[:, T1],
                         batch.objects[:, T1])  # fmt: skip
                out, _ = _pair("step(state, human, fingers, objects)", backbone.step(state, *frame))
                check_output("step(state, human, fingers, objects)", out, lead, c, width)
    finally:
        backbone.train(was_training)


def _pair(where: str, value: Any) -> tuple[BackboneOutput, Any]:
    if not isinstance(value, tuple) or len(value) != 2:
        raise BackboneError(f"backbone.{where}: expected a pair (BackboneOutput, state), got {type(value).__name__}")
    return value


# -- mechanics of the optional members: auxiliary_loss and samples -------------------------------
class _AttachLoss(torch.autograd.Function):
    """Identity on ``x`` whose backward also sends gradient 1 to the scalar ``loss``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, loss: torch.Tensor) -> torch.Tensor:
        ctx.loss_meta = (loss.dtype, loss.device)
        return x.clone()

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dtype, device = ctx.loss_meta
        return grad, torch.ones((), dtype=dtype, device=device)


def attach_loss(x: torch.Tensor, loss: torch.Tensor) -> torch.Tensor:
    """``x`` unchanged; back-propagating anything computed from it also minimises ``loss``.

    This is how a backbone's own extra objective (Mod's KL) reaches the optimiser while
    ``ForecastLoss`` stays unchanged; the reported loss total does not include it.
    """
    return _AttachLoss.apply(x, loss)


def tile_batch(batch: Batch, samples: int) -> Batch:
    """The batch repeated ``samples`` times along B (sample-major), for one batched call."""
    changes: dict[str, Any] = {}
    for f in fields(batch):
        value = getattr(batch, f.name)
        if isinstance(value, torch.Tensor):
            changes[f.name] = value.repeat(samples, *([1] * (value.dim() - 1)))
    return replace(batch, meta=list(batch.meta) * samples, **changes)


def mean_of_runs(stage: StageOutput, samples: int) -> StageOutput:
    """Mean over the runs; where every run agrees, that value exactly (stationary objects stay still)."""
    values: dict[str, Any] = {}
    for f in fields(StageOutput):
        value = getattr(stage, f.name)
        if value is None or f.name == "sides":
            values[f.name] = None if value is None else value[: value.shape[0] // samples]
            continue
        runs = value.view(samples, -1, *value.shape[1:])  # (S, B, ...)
        mean = runs.float().mean(0).to(value.dtype) if not value.is_floating_point() else runs.mean(0)
        if f.name in _EXACT_MEAN:
            mean = torch.where((runs == runs[0]).all(0), runs[0], mean)
        values[f.name] = mean
    return StageOutput(**values)

