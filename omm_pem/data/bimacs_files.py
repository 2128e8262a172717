"""Readers of the bimacs derived-data JSON and ground-truth actions (``data_formats.md`` B.2–B.4).

``parse_*`` functions check one frame's parsed JSON against the documented schema; ``read_*``
functions read a recording's frames into arrays. Anything else (a missing field, a value that is
not a finite number, an inverted box) raises :class:`BimacsFormatError` naming the file: a bad file
is never read as a partial one.
"""

from __future__ import annotations

import math
import os
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..skeleton import BIMACS_JOINTS
from .bimacs_geometry import BimacsFormatError, read_json

__all__ = [
    "BIMACS_TASKS", "RecordingId", "frame_files", "Detection", "parse_body_pose", "parse_hand_pose",
    "parse_3d_objects", "read_ground_truth", "read_body_pose", "read_hand_pose", "ObjectTracks",
    "read_object_tracks",
]  # fmt: skip

#: The nine task folders (B.1); task t is ``BIMACS_TASKS[t - 1]``.
BIMACS_TASKS: tuple[str, ...] = (
    "task_1_k_cooking", "task_2_k_cooking_with_bowls", "task_3_k_pouring", "task_4_k_wiping",
    "task_5_k_cereals", "task_6_w_hard_drive", "task_7_w_free_hard_drive", "task_8_w_hammering",
    "task_9_w_sawing",
)  # fmt: skip
_NUM_ACTIONS = 14
_HAND_KEYPOINTS = 21


@dataclass(frozen=True, order=True)
class RecordingId:
    """One recording: subject 1–6, task folder (or number 1–9), take 0–9."""

    subject: int
    task: str
    take: int

    def __post_init__(self) -> None:
        task = self.task
        if isinstance(task, int) and not isinstance(task, bool) and 1 <= task <= 9:
            object.__setattr__(self, "task", BIMACS_TASKS[task - 1])
        elif task not in BIMACS_TASKS:
            raise ValueError(f"task: expected a number 1–9 or one of {BIMACS_TASKS}, got {task!r}")
        if not (1 <= self.subject <= 6 and 0 <= self.take <= 9):
            raise ValueError(
                f"subject, take: expected 1–6 and 0–9, got {self.subject}, {self.take}"
            )

    @property
    def task_number(self) -> int:
        """t, 1–9."""
        return BIMACS_TASKS.index(self.task) + 1

    @property
    def relpath(self) -> str:
        """``subject_<s>/<task>/take_<k>``, the recording's path below each top-level folder."""
        return f"subject_{self.subject}/{self.task}/take_{self.take}"

    @classmethod
    def parse(cls, value: RecordingId | str | tuple) -> RecordingId:
        """From a RecordingId, ``(subject, task, take)`` or a path ending in ``subject_1/<task>/take_0``.

        Raises:
            ValueError: naming the value and the accepted forms.
        """
        if isinstance(value, RecordingId):
            return value
        if isinstance(value, tuple) and len(value) == 3:
            return cls(int(value[0]), value[1], int(value[2]))
        text = Path(value).as_posix() if isinstance(value, os.PathLike) else str(value)
        match = re.search(r"(?:^|/)subject_(\d+)/(task_\d+\w*)/take_(\d+)/?$", text)
        if match is None:
            raise ValueError(
                f"recording: expected 'subject_<s>/<task>/take_<k>' or (s, t, k), got {value!r}"
            )
        return cls(int(match[1]), match[2], int(match[3]))


def frame_files(folder: str | os.PathLike, count: int) -> list[Path]:
    """``frame_0.json`` … ``frame_<count-1>.json`` of a derived-data folder, in numeric order.

    Raises:
        BimacsFormatError: if the folder is missing, or its frames are not exactly 0 … count − 1
            (the derived data has as many frames as the ground truth, B.3).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise BimacsFormatError(folder, "derived-data folder not found")
    frames: dict[int, Path] = {}
    for path in folder.iterdir():
        match = re.fullmatch(r"frame_(\d+)\.json", path.name)
        if match:
            if int(match[1]) in frames:
                raise BimacsFormatError(path, f"frame {int(match[1])} appears twice")
            frames[int(match[1])] = path
    missing = sorted(set(range(count)) - frames.keys())
    extra = sorted(frames.keys() - set(range(count)))
    if missing or extra:
        raise BimacsFormatError(
            folder,
            f"expected frames 0–{count - 1} (the ground truth's length), found {len(frames)} "
            f"files; missing {missing[:5]}, unexpected {extra[:5]}",
        )
    return [frames[i] for i in range(count)]


def _number(value: Any, path: Path, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BimacsFormatError(path, f"{what}: expected a finite number, got {value!r}")
    return float(value)


def _keypoints(entry: Any, names: tuple[str, ...], path: Path, what: str):
    """x, y, confidence of one candidate's keypoints; an absent keypoint counts as not found."""
    if not isinstance(entry, dict):
        raise BimacsFormatError(path, f"{what}: expected an object of keypoints, got {entry!r}")
    if not any(name in entry for name in names):
        raise BimacsFormatError(path, f"{what}: none of the keypoints {names[0]}…{names[-1]} found")
    xy, confidence = np.zeros((len(names), 2)), np.zeros(len(names))
    for j, name in enumerate(names):
        if name in entry:
            point = entry[name]
            if not isinstance(point, dict):
                raise BimacsFormatError(path, f"{what} {name}: expected {{x, y, confidence}}")
            xy[j] = [_number(point.get(k), path, f"{what} {name}.{k}") for k in ("x", "y")]
            confidence[j] = _number(point.get("confidence"), path, f"{what} {name}.confidence")
            if confidence[j] < 0:
                raise BimacsFormatError(path, f"{what} {name}.confidence: expected >= 0")
    return xy, confidence


def _best_candidate(data: Any, names: tuple[str, ...], path: Path, kind: str):
    """The candidate with the largest summed confidence (B.3); all-zero when the list is empty."""
    if not isinstance(data, list):
        got = type(data).__name__
        raise BimacsFormatError(path, f"expected a list of {kind} candidates, got {got}")
    best = (np.zeros((len(names), 2)), np.zeros(len(names)))
    for i, entry in enumerate(data):
        xy, confidence = _keypoints(entry, names, path, f"{kind} {i}")
        if i == 0 or confidence.sum() > best[1].sum():
            best = (xy, confidence)
    xy, confidence = best
    return np.where(confidence[:, None] > 0, xy, 0.0), confidence


def parse_body_pose(data: Any, path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """A ``body_pose/frame_i.json``: the most confident person's 15 joints (B.3, B.8.1).

    Returns:
        tuple[np.ndarray, np.ndarray]: pixels (15, 2) (0 where not found) and confidences (15,),
        in the order of :data:`~omm_pem.skeleton.BIMACS_JOINTS`; zeros when nobody was detected.
    """
    return _best_candidate(data, BIMACS_JOINTS, Path(path), "person")


def parse_hand_pose(data: Any, path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """A ``hand_pose/frame_i.json``: the most confident candidate, keypoints in numeric order.

    Returns:
        tuple[np.ndarray, np.ndarray]: fractions of the image size (2, 21, 2), [left, right], and
        confidences (2, 21).
    """
    names = tuple(f"{h}Hand_{k}" for h in "LR" for k in range(_HAND_KEYPOINTS))
    xy, confidence = _best_candidate(data, names, Path(path), "hand candidate")
    return xy.reshape(2, _HAND_KEYPOINTS, 2), confidence.reshape(2, _HAND_KEYPOINTS)


@dataclass(frozen=True)
class Detection:
    """One entry of a ``3d_objects`` frame: a tracked instance and its box corners (mm)."""

    instance: str
    cls: str
    lo: np.ndarray  # (3,) x0, y0, z0
    hi: np.ndarray  # (3,) x1, y1, z1
    certainty: float


def parse_3d_objects(data: Any, path: str | os.PathLike) -> list[Detection]:
    """A ``3d_objects/frame_i.json`` (B.3): instance name, class name and box of each object."""
    path = Path(path)
    if not isinstance(data, list):
        raise BimacsFormatError(path, f"expected a list of objects, got {type(data).__name__}")
    out = []
    for i, entry in enumerate(data):
        entry = entry if isinstance(entry, dict) else {"": entry}
        box = entry.get("bounding_box")
        names = [entry.get("instance_name"), entry.get("class_name")]
        if not isinstance(box, dict) or not all(isinstance(n, str) and n for n in names):
            expected = "instance_name, class_name and bounding_box"
            raise BimacsFormatError(path, f"object {i}: expected {expected}, got {entry!r}")
        corner = {k: _number(box.get(k), path, f"object {i} ({names[0]}) bounding_box.{k}")
                  for k in ("x0", "x1", "y0", "y1", "z0", "z1")}  # fmt: skip
        lo = np.array([corner["x0"], corner["y0"], corner["z0"]])
        hi = np.array([corner["x1"], corner["y1"], corner["z1"]])
        if np.any(lo > hi):
            raise BimacsFormatError(path, f"object {i} ({names[0]}): box corners are not min ≤ max")
        certainty = entry.get("certainty", 0.0)
        certainty = _number(certainty, path, f"object {i} certainty")
        out.append(Detection(names[0], names[1], lo, hi, certainty))
    return out


def read_ground_truth(path: str | os.PathLike) -> np.ndarray:
    """A ``take_k.json`` of per-hand key frames and labels (B.4), expanded to one id per frame.

    Returns:
        np.ndarray: (T, 2) int action ids (B.5), [left, right]; -1 where the label is ``null`` or
        before the first key frame. T is the end marker + 1, the same for both hands.
    """
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise BimacsFormatError(path, "expected an object with 'left_hand' and 'right_hand'")
    columns = []
    for hand in ("left_hand", "right_hand"):
        seq = data.get(hand)
        if not isinstance(seq, list) or len(seq) < 3 or len(seq) % 2 == 0:
            expected = "[f0, a0, f1, …, f_n] of odd length ≥ 3"
            raise BimacsFormatError(path, f"{hand}: expected {expected}, got {seq!r}")
        frames, labels = seq[0::2], seq[1::2]
        if not all(type(f) is int for f in frames) or frames[0] < 0 or any(
            a >= b for a, b in zip(frames, frames[1:], strict=False)
        ):
            raise BimacsFormatError(path, f"{hand}: key frames must be increasing integers ≥ 0")
        if not all(a is None or (type(a) is int and 0 <= a < _NUM_ACTIONS) for a in labels):
            problem = f"{hand}: labels must be action ids 0–13 or null, got {labels}"
            raise BimacsFormatError(path, problem)
        ids = np.full(frames[-1] + 1, -1, dtype=np.int64)
        for start, stop, label in zip(frames, frames[1:], labels, strict=False):
            ids[start:stop] = -1 if label is None else label
        ids[frames[-1]] = -1 if labels[-1] is None else labels[-1]  # the end marker's frame
        columns.append(ids)
    if columns[0].shape != columns[1].shape:
        ends = f"{columns[0].size - 1} and {columns[1].size - 1}"
        raise BimacsFormatError(path, f"left_hand and right_hand end at frames {ends}")
    return np.stack(columns, axis=1)


# -- a recording's frames ------------------------------------------------------------------------
def read_body_pose(files: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """Body keypoints of every frame: pixels (T, 15, 2) and confidences (T, 15).

    Raises:
        BimacsFormatError: for a bad file, or when no frame has any detected keypoint.
    """
    parsed = [parse_body_pose(read_json(path), path) for path in files]
    xy, confidence = np.stack([p[0] for p in parsed]), np.stack([p[1] for p in parsed])
    if not np.any(confidence > 0):
        raise BimacsFormatError(files[0].parent, "no body keypoint was detected in any frame")
    return xy, confidence


def read_hand_pose(files: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """Hand keypoints of every frame: fractions (T, 2, 21, 2) and confidences (T, 2, 21)."""
    parsed = [parse_hand_pose(read_json(path), path) for path in files]
    return np.stack([p[0] for p in parsed]), np.stack([p[1] for p in parsed])


@dataclass(frozen=True)
class ObjectTracks:
    """The ``3d_objects`` of a recording as per-instance centroid tracks (B.3, B.8.3).

    Attributes:
        names (tuple[str, ...]): the N instance names, naturally sorted (hands excluded).
        classes (tuple[str, ...]): each instance's most frequent ``class_name``.
        centroids (np.ndarray): (T, N, 3) mm; a frame without a detection holds the previous one
            (before the first detection, the first).
        first (np.ndarray): (N, 3) the centroid at each instance's first detection.
        extents (np.ndarray): (N, 3) the mean box size, mm.
        hands (np.ndarray): (T, 2, 3) centroids of the left/right hand boxes, held the same way;
            NaN for a hand that is never detected.
        hand_detections (tuple[int, int]): frames in which each hand box was found.
    """

    names: tuple[str, ...]
    classes: tuple[str, ...]
    centroids: np.ndarray
    first: np.ndarray
    extents: np.ndarray
    hands: np.ndarray
    hand_detections: tuple[int, int]


def _natural(name: str) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _hold(frames: list[int], values: np.ndarray, T: int) -> np.ndarray:
    """Spread detections over T frames: hold the last one; before the first, the first."""
    index = np.searchsorted(np.asarray(frames), np.arange(T), side="right") - 1
    return values[np.maximum(index, 0)]


def read_object_tracks(files: list[Path]) -> ObjectTracks:
    """Track the 3-D boxes by ``instance_name``; names with ``LeftHand``/``RightHand`` are hands."""
    T = len(files)
    seen: dict[str, dict[str, Any]] = {}
    hand_seen: list[dict[int, tuple[float, np.ndarray]]] = [{}, {}]
    for t, path in enumerate(files):
        for det in parse_3d_objects(read_json(path), path):
            centroid = (det.lo + det.hi) / 2.0
            side = 0 if "LeftHand" in det.instance else 1 if "RightHand" in det.instance else None
            if side is not None:  # a hand seen twice: keep the more certain box
                if t not in hand_seen[side] or det.certainty > hand_seen[side][t][0]:
                    hand_seen[side][t] = (det.certainty, centroid)
                continue
            track = seen.setdefault(det.instance, {"t": [], "c": [], "size": [], "cls": Counter()})
            if track["t"] and track["t"][-1] == t:
                raise BimacsFormatError(path, f"instance {det.instance!r} appears twice")
            track["t"].append(t)
            track["c"].append(centroid)
            track["size"].append(det.hi - det.lo)
            track["cls"][det.cls] += 1
    names = sorted(seen, key=_natural)
    centroids = np.zeros((T, len(names), 3))
    for i, name in enumerate(names):
        centroids[:, i] = _hold(seen[name]["t"], np.array(seen[name]["c"]), T)
    hands = np.full((T, 2, 3), np.nan)
    for side, found in enumerate(hand_seen):
        if found:
            frames = sorted(found)
            hands[:, side] = _hold(frames, np.array([found[f][1] for f in frames]), T)
    return ObjectTracks(
        names=tuple(names),
        classes=tuple(seen[n]["cls"].most_common(1)[0][0] for n in names),
        centroids=centroids,
        first=np.array([seen[n]["c"][0] for n in names]).reshape(-1, 3),
        extents=np.array([np.mean(seen[n]["size"], axis=0) for n in names]).reshape(-1, 3),
        hands=hands,
        hand_detections=(len(hand_seen[0]), len(hand_seen[1])),
    )
