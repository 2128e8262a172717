"""``WindowDataset``: the windows of a set of recordings, and their collation into a ``Batch``.

Construction does the per-recording work once (resampling, centring, scaling, targets, the BPS of
every object, the donors of distractors) and indexes the windows; ``__getitem__`` extracts one
window lazily. Randomness (the masked side for ``side="random"``, the distractors, the noise) comes
from generators seeded by (seed, epoch, item) in training, so :meth:`WindowDataset.set_epoch`
redraws it, and by (seed, window, side) in evaluation, so every evaluation sees the same windows
whatever the loader's order or number of workers.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from .batch import Batch
from .distractors import donor_candidates, draw_distractors
from .sequence import Sequence
from .windows import (
    PreparedSequence,
    WindowConfig,
    extract_window,
    horizontal_shift,
    prepare_sequence,
    window_starts,
)

__all__ = ["WindowDataset", "collate_windows", "make_loader", "set_loader_epoch"]

_SIDES_TO_MASK = {"left": (0,), "right": (1,), "random": (0, 1), "both": (0, 1)}


class WindowDataset(Dataset):
    """All windows of ``sequences``, masked, with distractors, as dicts of numpy arrays.

    Args:
        sequences (Iterable[Sequence]): recordings at any sampling rate (resampled here).
        config (WindowConfig | None): windowing settings; the paper's defaults when omitted.
        train (bool): training draws anew per epoch and applies the noise augmentation;
            evaluation fixes every draw by ``seed`` per (window, side).
        seed (int): base seed of every draw.

    A window in which a hand that may be masked touches two distinct objects over the observed
    frames is skipped (the authors assert, A.10.9); :attr:`skipped` counts them.

    Example:
        >>> ds = WindowDataset(sequences, WindowConfig(bps_points=0), train=False)  # doctest: +SKIP
        >>> batch = collate_windows([ds[0], ds[1]])  # doctest: +SKIP
    """

    def __init__(
        self,
        sequences: Iterable[Sequence],
        config: WindowConfig | None = None,
        train: bool = True,
        seed: int = 0,
    ) -> None:
        if int(seed) < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {seed}")
        self.config = config = config if config is not None else WindowConfig()
        self.train = bool(train)
        self.seed = int(seed)
        self.epoch = 0
        sequences = list(sequences)
        prepared = [prepare_sequence(seq, config) for seq in sequences]
        if config.bps_points > 0:
            prepared = _with_bps(prepared, sequences, config)
        self.prepared: list[PreparedSequence] = prepared
        self._donors = (
            donor_candidates(prepared) if config.max_distractors > 0 else [[] for _ in prepared]
        )
        self.windows, self.skipped = _index_windows(prepared, config)
        if len(self.windows) == 0:
            raise ValueError(
                f"sequences: no window of {config.length} frames at {config.rate} Hz fits any of "
                f"the {len(prepared)} recordings"
            )

    def __len__(self) -> int:
        return len(self.windows) * (2 if self.config.side == "both" else 1)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose draws training uses (call before iterating each epoch)."""
        if int(epoch) < 0:
            raise ValueError(f"epoch: expected a non-negative integer, got {epoch}")
        self.epoch = int(epoch)

    def locate(self, index: int) -> tuple[int, int, int]:
        """(window, recording, start frame) of item ``index``."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: {index} out of range for {len(self)} items")
        window = (index % len(self)) // (2 if self.config.side == "both" else 1)
        recording, start = self.windows[window]
        return window, int(recording), int(start)

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = index % len(self) if index < 0 else index
        window, recording, start = self.locate(index)
        config, scene = self.config, self.prepared[recording]
        if self.train:
            rng = np.random.default_rng([self.seed, 1, self.epoch, index])
            side = self._side(index, rng)
        else:
            side = self._side(index, np.random.default_rng([self.seed, 2, window]))
            rng = np.random.default_rng([self.seed, 0, window, side])
        distractors = draw_distractors(
            self.prepared, self._donors[recording], config.num_slots - scene.class_ids.size,
            config.max_distractors, rng,
        )  # fmt: skip
        shift = horizontal_shift(rng, config, scene.human.shape[-1]) if self.train else None
        item = extract_window(scene, start, side, config, distractors, shift)
        item["meta"].update(index=index, window=window)
        return item

    def _side(self, index: int, rng: np.random.Generator) -> int:
        mode = self.config.side
        if mode == "both":
            return index % 2
        if mode == "random":
            return int(rng.integers(2))
        return 0 if mode == "left" else 1


def _index_windows(
    prepared: list[PreparedSequence], config: WindowConfig
) -> tuple[np.ndarray, int]:
    """(W, 2) int64 rows (recording, start frame) of usable windows, and the number skipped."""
    rows, skipped = [], 0
    T1 = config.observed
    for i, scene in enumerate(prepared):
        starts = window_starts(scene.num_frames, config)
        if starts.size == 0:
            continue
        ok = np.ones(starts.size, dtype=bool)
        for hand in _SIDES_TO_MASK[config.side]:
            held = scene.contact[:, hand]
            top = np.lib.stride_tricks.sliding_window_view(np.where(held >= 0, held, -1), T1)
            low = np.lib.stride_tricks.sliding_window_view(np.where(held >= 0, held, 1 << 40), T1)
            top, low = top[starts].max(axis=1), low[starts].min(axis=1)
            ok &= (top < 0) | (top == low)  # at most one distinct object in the observed frames
        skipped += int((~ok).sum())
        rows.append(np.stack([np.full(int(ok.sum()), i), starts[ok]], axis=1))
    windows = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2), np.int64)
    return windows, skipped


def _with_bps(
    prepared: list[PreparedSequence], sequences: list[Sequence], config: WindowConfig
) -> list[PreparedSequence]:
    """Attach the BPS of every object, computed once per (recording, object)."""
    try:
        from ..bps import BasisPointSet  # a sibling module; imported late to keep import light
    except ImportError as exc:
        raise ValueError(
            f"WindowConfig.bps_points: {config.bps_points} needs omm_pem.bps ({exc}); "
            "use bps_points=0 to disable BPS"
        ) from exc
    basis = BasisPointSet(
        num_points=config.bps_points, radius=config.bps_radius, seed=config.bps_seed
    )
    boxes: dict[tuple[float, ...], np.ndarray] = {}
    result = []
    for scene, seq in zip(prepared, sequences, strict=True):
        codes = []
        for i, name in enumerate(seq.object_names):
            mesh = None if seq.object_meshes is None else seq.object_meshes[i]
            if mesh is not None:
                code = basis.encode_mesh(mesh, num_samples=config.bps_samples, seed=0)
            elif seq.object_extents is not None:
                extents = seq.object_extents[i]
                key = tuple(extents.tolist())
                if key not in boxes:
                    boxes[key] = basis.encode_box(extents, num_samples=config.bps_samples)
                code = boxes[key]
            else:
                raise ValueError(
                    f"Sequence {seq.name!r}: object {name!r} has neither a mesh nor extents for "
                    "its BPS; give object_extents or use WindowConfig(bps_points=0)"
                )
            codes.append(np.asarray(code, dtype=np.float32))
        bps = np.stack(codes) if codes else np.zeros((0, basis.num_points), np.float32)
        result.append(replace(scene, bps=bps))
    return result


# -- collation -------------------------------------------------------------------------------
#: Per-window arrays with an object-slot axis, and where that axis is.
_SLOT_AXIS = {"objects": 1, "observed_objects": 1, "object_labels": 0, "object_mask": 0,
              "motion": 1, "bps": 0, "is_distractor": 0}  # fmt: skip


def _pad_slots(item: dict[str, Any], slots: int) -> dict[str, Any]:
    """Pad an item to ``slots`` object slots; "no contact" moves from index n to ``slots``."""
    n = item["object_mask"].shape[0]
    out = dict(item)
    for key, axis in _SLOT_AXIS.items():
        if item.get(key) is not None:
            width = [(0, 0)] * item[key].ndim
            width[axis] = (0, slots - n)
            out[key] = np.pad(item[key], width)
    out["contact"] = np.where(item["contact"] == n, slots, item["contact"])
    return out


def _stack(items: list[dict[str, Any]], key: str) -> torch.Tensor | None:
    values = [item.get(key) for item in items]
    if all(v is None for v in values):
        return None
    if any(v is None for v in values):
        raise ValueError(f"items: {key} is present in some windows and missing in others")
    try:
        return torch.from_numpy(np.stack(values))
    except ValueError:
        shapes = sorted({np.shape(v) for v in values})
        raise ValueError(f"items: {key} has different shapes across windows: {shapes}") from None


def collate_windows(items: list[dict[str, Any]]) -> Batch:
    """Stack windows from :class:`WindowDataset` into a :class:`~omm_pem.data.batch.Batch`.

    Windows with fewer object slots are padded to the largest (zeros, ``object_mask`` False,
    "no contact" re-indexed to the new N), so padded + mask carries exactly the unpadded windows.

    Shape:
        see :class:`~omm_pem.data.batch.Batch`; floats are float32, masks bool, indices int64.
    """
    items = list(items)
    if not items:
        raise ValueError("items: expected at least one window, got none")
    for key in ("observed_steps", "unit_mm"):
        values = {item[key] for item in items}
        if len(values) != 1:
            raise ValueError(f"items: {key} differs across windows: {sorted(values)}")
    slots = max(item["object_mask"].shape[0] for item in items)
    items = [it if it["object_mask"].shape[0] == slots else _pad_slots(it, slots) for it in items]
    fields = ("observed_human", "observed_objects", "human", "objects", "object_labels",
              "object_mask", "contact", "motion", "observed_fingers", "fingers", "bps",
              "is_distractor")  # fmt: skip
    tensors = {key: _stack(items, key) for key in fields}
    return Batch(
        **tensors,
        side=torch.tensor([item["side"] for item in items], dtype=torch.long),
        masked_object=torch.tensor([item["masked_object"] for item in items], dtype=torch.long),
        observed_steps=int(items[0]["observed_steps"]),
        unit_mm=float(items[0]["unit_mm"]),
        meta=[item["meta"] for item in items],
    )


def make_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool = False,
    num_workers: int = 0,
    distributed: bool = False,
    drop_last: bool = False,
    seed: int = 0,
    pin_memory: bool = False,
    num_replicas: int | None = None,
    rank: int | None = None,
) -> DataLoader:
    """A ``DataLoader`` of :class:`Batch` objects, with a ``DistributedSampler`` when distributed.

    Workers are not persistent, so :func:`set_loader_epoch` before each epoch reaches them.
    ``num_replicas`` and ``rank`` default to those of the initialised process group.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size: expected a positive integer, got {batch_size}")
    sampler, generator = None, None
    if distributed:
        sampler = DistributedSampler(
            dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed,
            drop_last=drop_last,
        )  # fmt: skip
    elif shuffle:
        generator = torch.Generator().manual_seed(seed)
    return DataLoader(
        dataset, batch_size=batch_size, shuffle=shuffle and sampler is None, sampler=sampler,
        num_workers=num_workers, collate_fn=collate_windows, drop_last=drop_last,
        pin_memory=pin_memory, generator=generator,
    )  # fmt: skip


def set_loader_epoch(loader: DataLoader, epoch: int) -> None:
    """Tell the loader's sampler and dataset which epoch starts (reshuffle and redraw)."""
    if hasattr(loader.sampler, "set_epoch"):
        loader.sampler.set_epoch(epoch)
    if hasattr(loader.dataset, "set_epoch"):
        loader.dataset.set_epoch(epoch)
