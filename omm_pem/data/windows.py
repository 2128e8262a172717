"""Windows: fixed-size, table-centred, scaled, slotted, masked views of a recording.

Conventions of the paper's authors (``data_formats.md`` A.10): 10 Hz frames, windows of T1 = 10
observed and T2 = 20 future frames starting every 0.2 s (A.10.3), positions centred on the table at
every frame (A.10.4) and multiplied by 0.1 so that the network works in centimetres (A.10.5), object
slots holding the real objects, then frozen distractors, then padding (A.10.6, A.10.7), the
unimanual masking of one side (A.10.8, A.10.9, via :func:`omm_pem.mask_unimanual`), and an optional
global horizontal shift as augmentation (A.10.14).

A recording is first turned into a :class:`PreparedSequence` (resampled, centred, scaled, with its
per-frame targets) once; :func:`extract_window` then only slices, pads and masks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..masking import mask_unimanual
from ..skeleton import Skeleton
from .resample import resample
from .sequence import Sequence
from .vocab import KIT_OBJECT_CLASSES, class_index

if TYPE_CHECKING:
    from .distractors import DistractorSet

__all__ = [
    "WindowConfig",
    "PreparedSequence",
    "SIDES",
    "window_starts",
    "centre",
    "uncentre",
    "motion_targets",
    "horizontal_shift",
    "prepare_sequence",
    "extract_window",
]

SIDES = ("random", "left", "right", "both")
_CENTRES = ("table", "none")


@dataclass
class WindowConfig:
    """How recordings become windows; defaults reproduce the paper's KIT MoCap setting.

    Args:
        observed (int): T1, observed frames. future (int): T2, future frames.
        rate (float): frames per second after resampling. stride_s (float): seconds between
            window starts; ``stride_s * rate`` must be a whole number of frames.
        scale (float): model units per millimetre (0.1: centimetres).
        centre (str): ``"table"`` subtracts the table position per frame; ``"none"`` keeps the
            recording's frame.
        max_distractors (int): most objects borrowed from another recording (paper: four).
        noise_scale (float), noise_probability (float): global horizontal shift, in model units,
            applied with that probability in training (A.10.14); off by default.
        motion_threshold_mm (float): an object not held by a hand counts as moving (α = 1) when a
            marker moved more than this since the previous frame.
        side (str): side to mask: ``"random"``, ``"left"``, ``"right"`` or ``"both"`` (every
            window twice, left then right, as the evaluation protocol needs).
        num_slots (int): N, padded object slots. classes (tuple[str, ...]): class vocabulary,
            index 0 = padding.
        bps_points (int): P, basis points per object (0 disables BPS). bps_radius (float),
            bps_seed (int), bps_samples (int): the basis and the mesh sampling.
    """

    observed: int = 10
    future: int = 20
    rate: float = 10.0
    stride_s: float = 0.2
    scale: float = 0.1
    centre: str = "table"
    max_distractors: int = 4
    noise_scale: float = 0.0
    noise_probability: float = 0.0
    motion_threshold_mm: float = 2.0
    side: str = "random"
    num_slots: int = 8
    classes: tuple[str, ...] = KIT_OBJECT_CLASSES
    bps_points: int = 512
    bps_radius: float = 250.0
    bps_seed: int = 13
    bps_samples: int = 10000

    def __post_init__(self) -> None:
        self.classes = tuple(self.classes)
        checks = {
            "observed": (self.observed >= 1, ">= 1"), "future": (self.future >= 1, ">= 1"),
            "rate": (self.rate > 0, "> 0"), "stride_s": (self.stride_s > 0, "> 0"),
            "scale": (self.scale > 0, "> 0"), "max_distractors": (self.max_distractors >= 0, ">= 0"),
            "noise_scale": (self.noise_scale >= 0, ">= 0"),
            "noise_probability": (0 <= self.noise_probability <= 1, "in [0, 1]"),
            "motion_threshold_mm": (self.motion_threshold_mm >= 0, ">= 0"),
            "num_slots": (self.num_slots >= 1, ">= 1"), "bps_points": (self.bps_points >= 0, ">= 0"),
            "classes": (len(self.classes) >= 2, "padding and at least one class"),
        }  # fmt: skip
        for name, (ok, expected) in checks.items():
            if not ok:
                raise ValueError(
                    f"WindowConfig.{name}: expected {expected}, got {getattr(self, name)!r}"
                )
        if abs(self.stride_s * self.rate - self.stride_steps) > 1e-9:
            raise ValueError(
                f"WindowConfig.stride_s: expected a whole number of frames at rate {self.rate}, "
                f"got {self.stride_s} s = {self.stride_s * self.rate} frames"
            )
        if self.centre not in _CENTRES:
            raise ValueError(
                f"WindowConfig.centre: expected one of {_CENTRES}, got {self.centre!r}"
            )
        if self.side not in SIDES:
            raise ValueError(f"WindowConfig.side: expected one of {SIDES}, got {self.side!r}")

    @property
    def length(self) -> int:
        """T = T1 + T2 frames per window."""
        return self.observed + self.future

    @property
    def stride_steps(self) -> int:
        """Frames between consecutive window starts."""
        return int(round(self.stride_s * self.rate))


@dataclass(frozen=True, eq=False)
class PreparedSequence:
    """A recording resampled, centred and scaled once, with its targets (F frames, n objects).

    Attributes:
        name (str), task (str): recording and main action ("" when unknown). skeleton (Skeleton).
        human (np.ndarray): (F, J, D) float32 model units. objects (np.ndarray): (F, n, K, D).
        initial (np.ndarray): (n, K, D) objects at the recording's time 0, centred on the table
            at time 0: the pose a held object is frozen at, and the pose of a donated distractor.
        fingers (np.ndarray | None): (F, 2, Fi) float32 radians, not scaled.
        contact (np.ndarray): (F, 2) int64 object index or -1. motion (np.ndarray): (F, n) bool α.
        class_ids (np.ndarray): (n,) int64. names (tuple[str, ...]): object instance names.
        table (np.ndarray): (F, D) float64 mm, the centring origin of every frame.
        bps (np.ndarray | None): (n, P) float32, set by the dataset.
    """

    name: str
    task: str
    skeleton: Skeleton
    human: np.ndarray
    objects: np.ndarray
    initial: np.ndarray
    fingers: np.ndarray | None
    contact: np.ndarray
    motion: np.ndarray
    class_ids: np.ndarray
    names: tuple[str, ...]
    table: np.ndarray
    bps: np.ndarray | None = field(default=None)

    @property
    def num_frames(self) -> int:
        """F, frames after resampling."""
        return self.human.shape[0]


def window_starts(num_frames: int, config: WindowConfig) -> np.ndarray:
    """First frames of all windows of a recording of ``num_frames`` frames (A.10.3).

    Starts advance by ``config.stride_steps``; the last frame of every window lies inside the
    recording. (The authors stop at t0 < last segment end - 3 s, which may lose one more window.)
    """
    last = num_frames - config.length
    return np.arange(0, max(last + 1, 0), config.stride_steps, dtype=np.int64)


def centre(points: np.ndarray, table: np.ndarray, scale: float) -> np.ndarray:
    """Table-centred model units: (p - table_t) * scale at every frame (A.10.4, A.10.5).

    Shape:
        points (T, ..., D), table (T, D) -> (T, ..., D).
    """
    points = np.asarray(points)
    table = np.asarray(table).reshape(table.shape[:1] + (1,) * (points.ndim - 2) + table.shape[1:])
    return (points - table) * scale


def uncentre(points: np.ndarray, table: np.ndarray, scale: float) -> np.ndarray:
    """The inverse of :func:`centre`: p / scale + table_t, back to the recording's millimetres.

    Shape:
        points (T, ..., D), table (T, D) -> (T, ..., D).
    """
    points = np.asarray(points, dtype=np.float64)
    table = np.asarray(table).reshape(table.shape[:1] + (1,) * (points.ndim - 2) + table.shape[1:])
    return points / scale + table


def motion_targets(objects: np.ndarray, contact: np.ndarray, threshold: float) -> np.ndarray:
    """Motion target α per frame and object: held by either hand, or displaced beyond ``threshold``.

    The displacement at frame f is the largest marker distance between frames f - 1 and f (0 at
    the first frame), in the units of ``objects``.

    Shape:
        objects (F, n, K, D), contact (F, 2) -> (F, n) bool.
    """
    F, n = objects.shape[:2]
    moving = np.zeros((F, n), dtype=bool)
    if F > 1:
        step = np.linalg.norm(np.diff(objects, axis=0), axis=-1).max(axis=-1)  # (F-1, n)
        moving[1:] = step > threshold
    frames, hands = np.nonzero(contact >= 0)
    moving[frames, contact[frames, hands]] = True
    return moving


def horizontal_shift(
    rng: np.random.Generator, config: WindowConfig, dims: int
) -> np.ndarray | None:
    """Mod's augmentation (A.10.14): with ``noise_probability``, N(0, 1)·``noise_scale``, z = 0.

    With D = 2 (image keypoints) both coordinates are shifted.
    """
    if config.noise_scale == 0 or rng.random() >= config.noise_probability:
        return None
    shift = rng.standard_normal(dims) * config.noise_scale
    if dims == 3:
        shift[2] = 0.0
    return shift.astype(np.float32)


def prepare_sequence(sequence: Sequence, config: WindowConfig) -> PreparedSequence:
    """Resample, centre and scale a recording and compute its targets, once (A.10.2-A.10.6).

    Raises:
        ValueError: the recording has more objects than slots, an unknown class, or no table
            while ``centre="table"``.
    """
    seq = resample(sequence, config.rate)
    if seq.num_objects > config.num_slots:
        raise ValueError(
            f"Sequence {seq.name!r}: objects: {seq.num_objects} objects do not fit "
            f"WindowConfig.num_slots = {config.num_slots}"
        )
    if config.centre == "table" and seq.table is None:
        raise ValueError(f"Sequence {seq.name!r}: table: missing; use WindowConfig(centre='none')")
    table = seq.table if config.centre == "table" else np.zeros((seq.num_frames, seq.skeleton.dims))
    objects_mm = centre(seq.objects, table, 1.0)
    ids = np.array([class_index(c, config.classes) for c in seq.object_classes], dtype=np.int64)
    task = seq.meta.get("main_action", seq.meta.get("task", ""))
    return PreparedSequence(
        name=seq.name,
        task=str(task or ""),
        skeleton=seq.skeleton,
        human=centre(seq.human, table, config.scale).astype(np.float32),
        objects=(objects_mm * config.scale).astype(np.float32),
        initial=(objects_mm[0] * config.scale).astype(np.float32),
        fingers=None if seq.fingers is None else seq.fingers.astype(np.float32),
        contact=seq.contact,
        motion=motion_targets(objects_mm, seq.contact, config.motion_threshold_mm),
        class_ids=ids,
        names=seq.object_names,
        table=table,
    )


def extract_window(
    prepared: PreparedSequence,
    start: int,
    side: int,
    config: WindowConfig,
    distractors: DistractorSet | None = None,
    shift: np.ndarray | None = None,
) -> dict[str, Any]:
    """One window as numpy arrays named like the fields of :class:`~omm_pem.data.batch.Batch`.

    Slots hold the recording's objects in order, then ``distractors``, then zero padding (A.10.6).
    The observed frames are masked for ``side`` by :func:`omm_pem.mask_unimanual`, with the
    objects at the recording's time 0 as the pose of an object held throughout (A.10.9). Targets
    come from the true data: contact per hand as a slot (N = none), motion α per slot.

    Args:
        prepared (PreparedSequence): from :func:`prepare_sequence`.
        start (int): first frame, one of :func:`window_starts`.
        side (int): masked side, 0 left or 1 right.
        config (WindowConfig): sizes and units.
        distractors (DistractorSet | None): frozen objects to append.
        shift (np.ndarray | None): (D,) global shift in model units (:func:`horizontal_shift`).

    Returns:
        dict: ``observed_human`` (T1, J, D), ``observed_objects`` (T1, N, K, D), ``human``
        (T, J, D), ``objects`` (T, N, K, D), ``object_labels`` (N, C), ``object_mask`` (N,),
        ``side`` (), ``contact`` (T, 2), ``motion`` (T, N), ``observed_fingers`` (T1, 2, F) /
        ``fingers`` (T, 2, F) or None, ``bps`` (N, P) or None, ``is_distractor`` (N,),
        ``masked_object`` (), ``observed_steps``, ``unit_mm`` and ``meta``.
    """
    T, T1, N = config.length, config.observed, config.num_slots
    stop = start + T
    if start < 0 or stop > prepared.num_frames:
        raise ValueError(
            f"start: a window of {T} frames at frame {start} does not fit {prepared.name!r} "
            f"({prepared.num_frames} frames)"
        )
    n = prepared.objects.shape[1]
    m = 0 if distractors is None else len(distractors)
    used = n + m
    if used > N:
        raise ValueError(f"distractors: {n} + {m} objects exceed num_slots = {N}")
    K, D = prepared.objects.shape[2:]
    objects = np.zeros((T, N, K, D), np.float32)  # (T, N, K, D)
    objects[:, :n] = prepared.objects[start:stop]
    initial = np.zeros((N, K, D), np.float32)  # (N, K, D)
    initial[:n] = prepared.initial
    class_ids = np.zeros(N, np.int64)
    class_ids[:n] = prepared.class_ids
    bps = None
    if prepared.bps is not None:
        bps = np.zeros((N, prepared.bps.shape[1]), np.float32)  # (N, P)
        bps[:n] = prepared.bps
    if m:
        objects[:, n:used] = distractors.poses  # one pose repeated over all frames: never moves
        initial[n:used] = distractors.poses
        class_ids[n:used] = distractors.class_ids
        if bps is not None and distractors.bps is not None:
            bps[n:used] = distractors.bps
    human = prepared.human[start:stop].copy()  # (T, J, D)
    if shift is not None:
        human += shift
        objects[:, :used] += shift
        initial[:used] += shift
    contact = prepared.contact[start:stop]  # (T, 2), object index or -1
    fingers = None if prepared.fingers is None else prepared.fingers[start:stop].copy()
    observed = mask_unimanual(
        human[:T1], objects[:T1, :used], contact[:T1], side, prepared.skeleton,
        fingers=None if fingers is None else fingers[:T1], initial_objects=initial[:used],
    )  # fmt: skip
    observed_objects = np.zeros((T1, N, K, D), np.float32)
    observed_objects[:, :used] = observed.objects
    motion = np.zeros((T, N), bool)
    motion[:, :n] = prepared.motion[start:stop]
    labels = np.zeros((N, len(config.classes)), np.float32)
    labels[np.arange(used), class_ids[:used]] = 1.0
    slots = np.arange(N)
    names = list(prepared.names) + ([] if distractors is None else list(distractors.names))
    return {
        "observed_human": observed.human,
        "observed_objects": observed_objects,
        "human": human,
        "objects": objects,
        "object_labels": labels,
        "object_mask": slots < used,
        "side": side,
        "contact": np.where(contact < 0, N, contact).astype(np.int64),
        "motion": motion,
        "observed_fingers": observed.fingers,
        "fingers": fingers,
        "bps": bps,
        "is_distractor": (slots >= n) & (slots < used),
        "masked_object": observed.masked_object,
        "observed_steps": T1,
        "unit_mm": 1.0 / config.scale,
        "meta": {
            "sequence": prepared.name,
            "start": start / config.rate,
            "start_frame": int(start),
            "task": prepared.task,
            "side": ("left", "right")[side],
            "object_names": names,
            "distractor_source": None if distractors is None else distractors.source,
            "table": prepared.table[start:stop].copy(),
        },
    }
