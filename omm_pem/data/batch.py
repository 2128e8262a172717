"""``Batch``: the padded tensors that the reference model, the backbones and the metrics consume.

A batch holds B windows of T = T1 + T2 frames (T1 observed, T2 future), in *model units*: table-
centred positions multiplied by ``scale`` (0.1 turns the datasets' millimetres into centimetres, as
the authors do). ``unit_mm`` converts model units back to millimetres for the metrics.

Entity order is objects first, human last; padded object slots have ``object_mask`` False, class 0
one-hots of zeros and all-zero coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch

__all__ = ["Batch", "validate_batch"]


@dataclass
class Batch:
    """B padded windows.

    Attributes:
        observed_human (Tensor): ȳ, the unimanual input (masked arm zero), (B, T1, J, D).
        observed_objects (Tensor): x̄, objects with the masked hand's object frozen, (B, T1, N, K, D).
        human (Tensor): y, true bimanual pose over all frames, (B, T, J, D).
        objects (Tensor): x, true object markers over all frames, (B, T, N, K, D).
        object_labels (Tensor): l, class one-hots, (B, N, C) float; zeros for padded slots.
        object_mask (Tensor): (B, N) bool, True for a real object.
        side (Tensor): masked side, (B,) long, 0 left / 1 right.
        contact (Tensor): per-hand contact over all frames, (B, T, 2) long in [0, N]; N = none.
        motion (Tensor): per-object motion target α over all frames, (B, T, N) bool.
        observed_fingers (Tensor | None): masked finger angles, (B, T1, 2, F).
        fingers (Tensor | None): true finger angles over all frames, (B, T, 2, F).
        bps (Tensor | None): Basis Point Set of each object, (B, N, P); zeros for padded slots.
        is_distractor (Tensor | None): (B, N) bool, True for objects drawn from other recordings.
        masked_object (Tensor | None): (B,) long, slot of the frozen object, -1 if none.
        observed_steps (int): T1.
        unit_mm (float): millimetres per model unit (10 for centimetres).
        meta (list[dict]): per-window metadata (sequence name, start time, task, ...).
    """

    observed_human: torch.Tensor
    observed_objects: torch.Tensor
    human: torch.Tensor
    objects: torch.Tensor
    object_labels: torch.Tensor
    object_mask: torch.Tensor
    side: torch.Tensor
    contact: torch.Tensor
    motion: torch.Tensor
    observed_fingers: torch.Tensor | None = None
    fingers: torch.Tensor | None = None
    bps: torch.Tensor | None = None
    is_distractor: torch.Tensor | None = None
    masked_object: torch.Tensor | None = None
    observed_steps: int = 10
    unit_mm: float = 10.0
    meta: list[dict[str, Any]] = field(default_factory=list)

    # -- sizes ------------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        """B."""
        return self.human.shape[0]

    @property
    def future_steps(self) -> int:
        """T2."""
        return self.human.shape[1] - self.observed_steps

    @property
    def num_objects(self) -> int:
        """N, padded object slots."""
        return self.objects.shape[2]

    # -- views ------------------------------------------------------------------------------
    def past(self, name: str) -> torch.Tensor | None:
        """The observed frames [0, T1) of a full-length field (``human``, ``objects``, ...)."""
        value = getattr(self, name)
        return None if value is None else value[:, : self.observed_steps]

    def future(self, name: str) -> torch.Tensor | None:
        """The future frames [T1, T) of a full-length field."""
        value = getattr(self, name)
        return None if value is None else value[:, self.observed_steps :]

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> Batch:
        """A copy on ``device``; floating tensors are cast to ``dtype`` when given."""
        changes: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                if dtype is not None and value.is_floating_point():
                    value = value.to(device=device, dtype=dtype, non_blocking=True)
                else:
                    value = value.to(device=device, non_blocking=True)
                changes[f.name] = value
        return replace(self, **changes)

    def pin_memory(self) -> Batch:
        """Pinned copies of all tensors (called by ``DataLoader(pin_memory=True)``)."""
        return replace(
            self,
            **{
                f.name: getattr(self, f.name).pin_memory()
                for f in fields(self)
                if isinstance(getattr(self, f.name), torch.Tensor)
            },
        )

    def validate(self) -> Batch:
        """Check shapes, dtypes and values; return ``self``. See :func:`validate_batch`."""
        validate_batch(self)
        return self


def _expect(name: str, value: torch.Tensor, shape: tuple[int | None, ...], dtype=None) -> None:
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name}: expected a tensor, got {type(value).__name__}")
    ok = value.dim() == len(shape) and all(s is None or s == v for s, v in zip(shape, value.shape, strict=True))
    if not ok:
        wanted = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {wanted}, got {tuple(value.shape)}")
    if dtype == "float" and not value.is_floating_point():
        raise ValueError(f"{name}: expected a floating tensor, got {value.dtype}")
    if dtype is not None and dtype != "float" and value.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {value.dtype}")


def validate_batch(batch: Batch) -> None:
    """Validate a batch on request: shapes, dtypes, finite values and index ranges.

    Forward passes check shapes only (no device synchronisation); call this where data enters, e.g.
    once per new dataset, to catch NaNs, contact indices out of range or class one-hots on padded
    slots.

    Raises:
        ValueError: naming the first field that is wrong, what it holds and what was expected.
    """
    B, T, J, D = batch.human.shape if batch.human.dim() == 4 else (None,) * 4
    _expect("human", batch.human, (None, None, None, None), "float")
    T1 = batch.observed_steps
    if not 0 < T1 < T:
        raise ValueError(f"observed_steps: expected 0 < T1 < T = {T}, got {T1}")
    _expect("objects", batch.objects, (B, T, None, None, D), "float")
    N, K = batch.objects.shape[2], batch.objects.shape[3]
    _expect("observed_human", batch.observed_human, (B, T1, J, D), "float")
    _expect("observed_objects", batch.observed_objects, (B, T1, N, K, D), "float")
    _expect("object_labels", batch.object_labels, (B, N, None), "float")
    _expect("object_mask", batch.object_mask, (B, N), torch.bool)
    _expect("side", batch.side, (B,), torch.long)
    _expect("contact", batch.contact, (B, T, 2), torch.long)
    _expect("motion", batch.motion, (B, T, N), torch.bool)
    if batch.fingers is not None:
        _expect("fingers", batch.fingers, (B, T, 2, None), "float")
        _expect("observed_fingers", batch.observed_fingers, (B, T1, 2, batch.fingers.shape[-1]), "float")
    if batch.bps is not None:
        _expect("bps", batch.bps, (B, N, None), "float")
    if batch.is_distractor is not None:
        _expect("is_distractor", batch.is_distractor, (B, N), torch.bool)
    if batch.masked_object is not None:
        _expect("masked_object", batch.masked_object, (B,), torch.long)
    for name in ("human", "objects", "observed_human", "observed_objects", "object_labels",
                 "fingers", "observed_fingers", "bps"):
        value = getattr(batch, name)
        if value is not None and not torch.isfinite(value).all():
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
    if ((batch.side != 0) & (batch.side != 1)).any():
        raise ValueError(f"side: expected values 0 or 1, got {batch.side.unique().tolist()}")
    if (batch.contact < 0).any() or (batch.contact > N).any():
        raise ValueError(f"contact: expected values in [0, {N}], got {batch.contact.min()}..{batch.contact.max()}")
    held = batch.contact.clamp(max=N - 1)
    real = torch.gather(batch.object_mask.unsqueeze(1).expand(-1, T, -1), 2, held)
    if ((batch.contact < N) & ~real).any():
        raise ValueError("contact: a hand is in contact with a padded object slot")
    padded = ~batch.object_mask
    if (batch.object_labels[padded] != 0).any() or (batch.objects.transpose(1, 2)[padded] != 0).any():
        raise ValueError("object_labels/objects: padded slots must hold zeros")
    if (batch.motion & padded.unsqueeze(1)).any():
        raise ValueError("motion: a padded object slot is marked as moving")
