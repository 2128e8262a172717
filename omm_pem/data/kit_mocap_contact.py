"""Per-hand contact of a KIT MoCap recording: from its annotations, or estimated without them.

:func:`contact_from_segments` applies the authors' clean-up rules to the ``Segment`` annotations
(``data_formats.md`` A.7, A.10.1); :func:`estimate_contact` stands in when a file has none.
"""

from __future__ import annotations

import numpy as np

from ..skeleton import Skeleton
from .kit_mocap_streams import resample_linear
from .mmm_document import MMMDocument, MMMFormatError
from .mmm_writer import KIT_ACTION_LABELS
from .vocab import KIT_TABLE_NAMES, NO_CONTACT_ACTIONS

__all__ = ["contact_from_segments", "estimate_contact"]

_HANDS = ("left", "right")


def contact_from_segments(doc: MMMDocument, times: np.ndarray, names: tuple[str, ...],
                          max_objects: int | None, log: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame contact and actions from the two Segmentations (A.7, A.10.1).

    Args:
        doc (MMMDocument): the parsed file; its first Segmentation is the left hand.
        times (np.ndarray): (T,) frame times, s; a frame belongs to the segment with
            start <= t < end.
        names (tuple[str, ...]): the recording's object names, in Sequence order.
        max_objects (int | None): distinct objects one hand may hold; None for no limit.
        log (list[str]): receives the warnings (unknown labels, ``main`` naming no object).

    Returns:
        tuple: contact (T, 2) int (object index or -1) and actions (T, 2) str (``""`` where no
        segment covers the frame, ``"unknown"`` for a label outside the KIT vocabulary).
    """
    segmentations = doc.segmentations or ()
    if len(segmentations) < 2:
        raise MMMFormatError(doc.path, f"Segment holds {len(segmentations)} Segmentation; "
                             "expected 2 (left hand, then right hand)")
    if len(segmentations) > 2:
        log.append(f"Segment holds {len(segmentations)} Segmentations; the first two are used")
    index = {n: i for i, n in enumerate(names)}
    contact = np.full((times.size, 2), -1, dtype=np.int64)
    actions = np.full((times.size, 2), "", dtype=object)
    unknown: set[str] = set()
    for side, segments in enumerate(segmentations[:2]):
        held, labels, previous = [], [], -1  # previous: the object the segment before named
        for k, seg in enumerate(segments):
            named = index.get(seg.main, -1) if seg.main is not None else -1
            if seg.main is not None and named < 0 and seg.main not in KIT_TABLE_NAMES:
                log.append(f"{_HANDS[side]} hand segment {k + 1}: main={seg.main!r} is no object "
                           "of the recording")
            label, obj = seg.label, named
            if label and label not in KIT_ACTION_LABELS:
                unknown.add(label)
                label = "unknown"  # holds what it names, nothing else
            elif label in NO_CONTACT_ACTIONS:
                obj = -1  # whatever main says; the name may still be carried forward
            elif label and obj < 0:  # holds something but names nothing: carry forward
                if previous < 0:
                    raise MMMFormatError(doc.path, f"{_HANDS[side]} hand segment {k + 1} "
                                         f"({label!r}, {seg.start}-{seg.end} s) holds an object "
                                         "but names none, and the segment before names none "
                                         "(A.10.1)", element=f"Segment/Segmentation #{side + 1}")
                obj = previous
            held.append(obj)
            labels.append(label)
            previous = named if label in NO_CONTACT_ACTIONS else obj
        if segments:
            starts = np.array([s.start for s in segments])
            ends = np.array([s.end for s in segments])
            order = np.argsort(starts, kind="stable")
            k = np.searchsorted(starts[order], times, side="right") - 1
            seg_of = order[np.clip(k, 0, None)]
            inside = (k >= 0) & (times < ends[seg_of])
            contact[inside, side] = np.array(held)[seg_of[inside]]
            actions[inside, side] = np.array(labels, dtype=object)[seg_of[inside]]
        distinct = np.unique(contact[:, side][contact[:, side] >= 0])
        if max_objects is not None and distinct.size > max_objects:
            raise MMMFormatError(doc.path, f"the {_HANDS[side]} hand holds {distinct.size} "
                                 f"objects {[names[i] for i in distinct]} in one recording; at "
                                 f"most max_objects_per_hand={max_objects} (A.10.1)")
    if unknown:
        log.append(f"unknown action labels {sorted(unknown)} read as 'unknown'")
    return contact, actions.astype(str)


def estimate_contact(times: np.ndarray, human: np.ndarray, objects: np.ndarray,
                     skeleton: Skeleton, *, distance_mm: float = 150.0,
                     speed_mm_s: float = 20.0, window_s: float = 0.1) -> np.ndarray:
    """Contact from proximity and motion, for recordings without annotations.

    An object is held by the nearer hand while it moves (its centroid faster than
    ``speed_mm_s``, measured over ±``window_s``) and some marker of that hand's
    :attr:`~omm_pem.skeleton.Skeleton.hand_joints` is within ``distance_mm`` of one of its
    markers; a hand with several such objects takes the nearest. A held object stays held
    through pauses while the hand stays within ``distance_mm`` of it and does not move without
    it, and so it does before the first motion (the grasp): passes forward and backward in time.

    Args:
        times (np.ndarray): (T,) s.
        human (np.ndarray): (T, J, 3) mm.
        objects (np.ndarray): (T, N, K, 3) mm.
        skeleton (Skeleton): names the hand markers.
        distance_mm (float): hand-to-object marker distance that counts as near. Default: 150.
        speed_mm_s (float): centroid speed above which an object or hand moves. Default: 20.
        window_s (float): half-width of the speed's central difference. Default: 0.1.

    Returns:
        np.ndarray: (T, 2) int, per hand the object index or -1.
    """
    T, N = objects.shape[:2]
    contact = np.full((T, 2), -1, dtype=np.int64)
    if N == 0:
        return contact
    hands = human[:, skeleton.hand_index.numpy()]  # (T, 2, H, 3)
    gaps = hands[:, :, :, None, None] - objects[:, None, None]  # (T, 2, H, N, K, 3)
    dist = np.sqrt((gaps**2).sum(-1)).min(axis=(2, 4))  # (T, 2, N)
    speed = _speed(times, objects.mean(2), window_s) > speed_mm_s  # (T, N)
    hand_moves = _speed(times, hands.mean(2), window_s) > speed_mm_s  # (T, 2)
    near = dist < distance_mm
    nearer = dist.argmin(1)  # (T, N)
    for side in (0, 1):
        candidate = speed & near[:, side] & (nearer == side)
        best = np.where(candidate, dist[:, side], np.inf).argmin(1)
        held = np.where(candidate.any(1), best, -1)
        for frames in (range(1, T), range(T - 2, -1, -1)):  # keep through pauses and the grasp
            step = 1 if frames.step > 0 else -1
            for t in frames:
                n = held[t - step]
                if held[t] < 0 <= n and near[t, side, n] and not (hand_moves[t, side]
                                                                   and not speed[t, n]):
                    held[t] = n
        contact[:, side] = held
    both = (contact[:, 0] >= 0) & (contact[:, 0] == contact[:, 1])  # one object, two hands
    keep = dist[both, 0, contact[both, 0]] <= dist[both, 1, contact[both, 1]]
    contact[np.flatnonzero(both)[~keep], 0] = -1
    contact[np.flatnonzero(both)[keep], 1] = -1
    return contact


def _speed(times: np.ndarray, points: np.ndarray, window_s: float) -> np.ndarray:
    """|x(t + w) - x(t - w)| / 2w with clamped ends: speed of (T, ..., 3) points, (T, ...)."""
    lo, hi = np.maximum(times - window_s, times[0]), np.minimum(times + window_s, times[-1])
    span = np.maximum(hi - lo, 1e-9).reshape((-1,) + (1,) * (points.ndim - 2))
    moved = resample_linear(times, points, hi) - resample_linear(times, points, lo)
    return np.linalg.norm(moved, axis=-1) / span
