"""Loader of the KIT Bimanual Manipulation dataset (KIT MoCap, MMM 2.0 XML) into :class:`Sequence`.

What it reads, by the rules of ``data_formats.md`` A.4–A.11 (section numbers below refer to it):

- **Subject** by structure, never by id (A.4): the one Motion with Kinematic sensors or a
  MoCapMarker sensor of more than 4 markers. Its markers are mapped by name onto the skeleton
  (53 KIT markers); an unknown marker name, or a skeleton marker the file lacks, is an error. Its
  MoCapMarker timesteps are the Sequence's ``times``; every other stream is interpolated onto them
  linearly, holding the end values outside its range (A.10.2).
- **Dropped marker samples** (absent, NaN or ``0 0 0``, as Vicon writes them) are interpolated
  linearly over time with a warning when the gap is at most ``max_gap_s``; a longer gap, or a
  marker with no valid sample, is an error.
- **Fingers** by joint name (``{Left|Right}FingerJoint<code>_joint``, A.5), from whichever
  Kinematic sensor holds them.
- **Objects** (A.6): every other Motion except the table. Markers are taken by their documented
  names (the A.6 table, or ``<name>_01..04`` as :mod:`~omm_pem.data.mmm_writer` writes them); a
  file with other names falls back to the first four markers in file order, as the authors do,
  with a warning. The class is the object name (a KIT name), else the ``Objects/<class>/`` folder
  of ``Model@path``. Extents come from the A.6 table (cm → mm), else from the markers' spread.
  The order is the file's (``object_order="lookup"`` gives the authors' A.6 order).
- **Table** by name (``kitchen_sideboard``, ``kitchen_sideboard_long``): its root position is
  ``Sequence.table``; its markers may be empty or absent.
- **Contact and actions** from ``Segment`` (A.7, A.10.1): first Segmentation left, second right;
  ``Idle``/``Approach``/``Retreat`` hold nothing; other labels hold ``Annotation@main``, or the
  previous segment's object when ``main`` is missing (an error if there is none); at most
  ``max_objects_per_hand`` distinct objects per hand. Unknown labels become ``"unknown"`` with a
  warning. Frames outside every segment have no contact and action ``""``.
- **Without** ``Segment``: contact is estimated (:func:`estimate_contact`), ``actions=None``,
  ``contact_source="estimated"``.

Parsed recordings are cached in ``cache_dir`` as ``<sha256>.npz``, keyed by the file's bytes, the
loader version and the options.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from pathlib import Path

import numpy as np

from ..skeleton import Skeleton
from .load_result import LoadResult
from .mmm import MMMDocument, MMMFormatError, MMMMotion, parse_mmm
from .mmm_writer import KIT_ACTION_LABELS, object_marker_names
from .sequence import Sequence
from .vocab import KIT_MAIN_ACTIONS, KIT_OBJECT_LOOKUP_ORDER, KIT_TABLE_NAMES, NO_CONTACT_ACTIONS

__all__ = [
    "load_recording",
    "load_dataset",
    "estimate_contact",
    "KIT_OBJECT_EXTENTS_CM",
    "DEFAULT_TAKES",
    "LOADER_VERSION",
]

#: Bumped whenever the loader's output for the same file changes; part of the cache key.
LOADER_VERSION = "kit_mocap-1"

#: Takes per split: the position of the file in its sorted motion folder (A.10.12).
DEFAULT_TAKES: dict[str, tuple[int, ...]] = {"train": (0, 1), "val": (2,)}

#: Object extents x, y, z in cm, axes as in the mesh (A.6), by mesh variant or object name.
KIT_OBJECT_EXTENTS_CM: dict[str, tuple[float, float, float]] = {
    "kitchen_sideboard": (140.0, 60.0, 88.0), "cucumber_cut": (4.5, 25.0, 4.5),
    "cucumber_peel": (4.5, 4.5, 34.0), "mixing_bowl_green": (28.39, 17.32, 28.39),
    "mixing_bowl_small": (20.0, 20.0, 20.0), "cup_small": (7.98, 9.00, 7.98),
    "cup_large": (8.60, 13.00, 8.60), "plate_dish": (27.60, 1.80, 27.60),
    "cutting_board_small": (14.92, 1.79, 30.39),
}  # fmt: skip

_HANDS = ("left", "right")
_LAYOUT = re.compile(r"files_motions_\d+")
_MIN_EXTENT_MM = 10.0  # markers spread in a plane give one zero axis; no object is that thin


def load_recording(
    path: str | os.PathLike,
    *,
    skeleton: Skeleton | None = None,
    cache_dir: str | os.PathLike | None = None,
    max_gap_s: float = 0.5,
    max_objects_per_hand: int | None = 1,
    object_order: str = "file",
) -> Sequence:
    """Load one MMM file as a :class:`Sequence` in raw units (mm, rad, s).

    Args:
        path: the ``.xml`` recording.
        skeleton (Skeleton | None): the body; default ``Skeleton.kit_mmm()`` (53 markers, 19
            finger angles per hand).
        cache_dir: folder of the ``.npz`` cache; ``None`` disables it.
        max_gap_s (float): longest run of dropped marker samples bridged by interpolation (s).
        max_objects_per_hand (int | None): distinct objects a hand may hold in one recording
            (the authors' rule is 1, A.10.1); ``None`` for no limit.
        object_order (str): ``"file"`` (Motion order in the file) or ``"lookup"`` (A.6 order).

    Returns:
        Sequence: ``human`` (T, J, 3), ``fingers`` (T, 2, F) or None, ``objects`` (T, N, 4, 3),
        ``table`` (T, 3) or None, ``contact`` (T, 2), ``actions`` (T, 2) or None.

    Raises:
        MMMFormatError: naming the file (and element or line) for any of the problems above.
    """
    if object_order not in ("file", "lookup"):
        raise ValueError(f"object_order: expected 'file' or 'lookup', got {object_order!r}")
    if not max_gap_s >= 0:
        raise ValueError(f"max_gap_s: expected seconds >= 0, got {max_gap_s!r}")
    skeleton = skeleton or Skeleton.kit_mmm()
    options = {"skeleton": [skeleton.name, list(skeleton.joint_names), list(skeleton.finger_names)],
               "max_gap_s": max_gap_s, "max_objects_per_hand": max_objects_per_hand,
               "object_order": object_order}
    path = Path(path)
    cached = None if cache_dir is None else _cache_file(path, Path(cache_dir), options)
    if cached is not None and cached.exists():
        try:
            seq = Sequence.load(cached)
        except ValueError as exc:
            warnings.warn(f"{cached}: unreadable cache entry, parsing again ({exc})", stacklevel=2)
        else:
            for message in seq.meta.get("warnings", []):
                warnings.warn(f"{path}: {message}", stacklevel=2)
            return _with_path(seq, path)
    log: list[str] = []
    try:
        seq = _build(parse_mmm(path), skeleton, log, max_gap_s, max_objects_per_hand, object_order)
    except MMMFormatError:
        raise
    except ValueError as exc:  # a Sequence invariant: still name the file
        raise MMMFormatError(path, str(exc)) from None
    for message in log:
        warnings.warn(f"{path}: {message}", stacklevel=2)
    if cached is not None:
        try:
            seq.save(cached)
        except (OSError, ValueError) as exc:
            warnings.warn(f"{cached}: could not write the cache ({exc})", stacklevel=2)
    return _with_path(seq, path)


def _with_path(seq: Sequence, path: Path) -> Sequence:
    """Name and file fields, which depend on where the file lies, not on its content (A.2)."""
    meta = dict(seq.meta, file=str(path))
    motions, action = path.parent, path.parent.parent
    if _LAYOUT.fullmatch(motions.name):
        meta.update(main_action=action.name, motion_id=motions.name, take=path.stem)
        name = f"{action.name}_{motions.name}_{path.stem}"
    else:
        name = meta.get("mmm_name") or path.stem
    return seq.replace(name=name, meta=meta)


def _build(doc: MMMDocument, skeleton: Skeleton, log: list[str], max_gap_s: float,
           max_objects: int | None, object_order: str) -> Sequence:
    path = doc.path
    subject = _find_subject(doc)
    markers = max(subject.sensors_of("MoCapMarker"), key=lambda s: len(s.names))
    where = f"subject Motion {subject.name!r}"
    unknown = [n for n in markers.names if n not in skeleton.joint_names]
    if unknown:
        raise MMMFormatError(path, f"{where}: unknown marker names {unknown}; expected the "
                             f"{skeleton.num_joints} markers of skeleton {skeleton.name!r}")
    missing = [n for n in skeleton.joint_names if n not in markers.names]
    if missing or markers.times.size == 0:
        raise MMMFormatError(path, f"{where}: markers {missing or list(skeleton.joint_names)} are "
                             "missing entirely (no MarkerPosition in any measurement)")
    times = markers.times
    order = [markers.names.index(n) for n in skeleton.joint_names]
    human = _fill_gaps(markers.times, markers.values[:, order], skeleton.joint_names, where, path,
                       max_gap_s, log)
    fingers = _fingers(subject, skeleton, times, path, log)
    tables = [m for m in doc.motions if m.name in KIT_TABLE_NAMES]
    table = None
    if tables:
        pose = tables[0].sensors_of("ModelPose")
        if not pose or pose[0].times.size == 0:
            raise MMMFormatError(path, f"table Motion {tables[0].name!r} has no ModelPose data")
        table = _on_times(pose[0].times, pose[0].values[:, 0], times)
    else:
        log.append(f"no table Motion {list(KIT_TABLE_NAMES)}; table=None")
    motions = [m for m in doc.motions if m is not subject and m.name not in KIT_TABLE_NAMES]
    if object_order == "lookup":
        rank = {n: i for i, n in enumerate(KIT_OBJECT_LOOKUP_ORDER)}
        motions.sort(key=lambda m: rank.get(m.name, len(rank)))
    objects = [_object_markers(m, times, path, max_gap_s, log) for m in motions]
    names = tuple(m.name for m in motions)
    classes = tuple(_object_class(m, log) for m in motions)
    extents = np.array([_extents(m, c, o[0]) for m, c, o in zip(motions, classes, objects,
                                                                   strict=True)]).reshape(-1, 3)
    objects = np.stack(objects, axis=1) if objects else np.zeros((len(times), 0, 4, 3))
    if doc.segmentations:
        contact, actions = _annotations(doc, times, names, max_objects, log)
        source = "annotation"
    else:
        if doc.segmentations is not None:
            log.append("the Segment block holds no Segmentation; contact is estimated")
        contact, actions, source = estimate_contact(times, human, objects, skeleton), None, "estimated"
    meta = {"dataset": "kit_mocap", "mmm_name": doc.name, "subject": subject.name,
            **{f"subject_{_snake(k)}": v for k, v in subject.processor.items()},
            "object_models": {m.name: m.model_path for m in motions if m.model_path},
            "table_name": tables[0].name if tables else None, "warnings": list(log)}
    return Sequence(name=doc.name or "", times=times, human=human, objects=objects,
                    object_names=names, object_classes=classes, contact=contact,
                    skeleton=skeleton, fingers=fingers, actions=actions, object_meshes=None,
                    object_extents=extents, table=table, contact_source=source, meta=meta)


def _snake(tag: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", tag).lower()  # HandLength -> hand_length


def _find_subject(doc: MMMDocument) -> MMMMotion:
    """The subject by its sensors: Kinematic sensors and/or a MoCapMarker of > 4 markers (A.4)."""
    def score(m: MMMMotion) -> int:
        kinematic = bool(m.sensors_of("Kinematic"))
        body = any(len(s.names) > 4 for s in m.sensors_of("MoCapMarker"))
        return 2 * kinematic + body

    ranked = sorted(((score(m), m) for m in doc.motions), key=lambda x: -x[0])
    if not ranked or ranked[0][0] == 0:
        raise MMMFormatError(doc.path, "no subject Motion (one with Kinematic sensors and the "
                             f"body's MoCapMarker sensor); Motions: {[m.name for m in doc.motions]}")
    best = [m for s, m in ranked if s == ranked[0][0]]
    if len(best) > 1:
        raise MMMFormatError(doc.path, f"several Motions look like the subject: "
                             f"{[m.name for m in best]}; expected one")
    if not best[0].sensors_of("MoCapMarker"):
        raise MMMFormatError(doc.path, f"subject Motion {best[0].name!r} has no MoCapMarker sensor")
    return best[0]


def _on_times(src: np.ndarray, values: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Linear interpolation along axis 0 from times ``src`` to ``dst``, end values held (A.10.2)."""
    if src.shape == dst.shape and np.array_equal(src, dst):
        return values
    if src.size == 1:
        return np.repeat(values, dst.size, axis=0)
    i = np.clip(np.searchsorted(src, dst, side="right") - 1, 0, src.size - 2)
    w = np.clip((dst - src[i]) / (src[i + 1] - src[i]), 0.0, 1.0)
    w = w.reshape((-1,) + (1,) * (values.ndim - 1))
    return values[i] * (1.0 - w) + values[i + 1] * w


def _fill_gaps(times: np.ndarray, values: np.ndarray, names, where: str, path: str,
               max_gap_s: float, log: list[str]) -> np.ndarray:
    """Interpolate dropped marker samples (absent, NaN or exactly 0 0 0) over time.

    Shape:
        values (T, M, 3) -> (T, M, 3), a copy where anything was filled.
    """
    missing = np.isnan(values).any(-1) | (values == 0.0).all(-1)  # (T, M)
    if not missing.any():
        return values
    values, T = values.copy(), times.size
    for m in np.flatnonzero(missing.any(0)):
        ok = ~missing[:, m]
        if not ok.any():
            raise MMMFormatError(path, f"{where}: marker {names[m]!r} has no valid sample (all "
                                 f"{T} are absent, NaN or 0 0 0)")
        edges = np.diff(np.r_[0, missing[:, m].astype(np.int8), 0])
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            span = times[min(b, T - 1)] - times[max(a - 1, 0)]  # between the valid neighbours
            if span > max_gap_s:
                raise MMMFormatError(path, f"{where}: marker {names[m]!r} is missing for "
                                     f"{span:.3f} s (t = {times[a]} .. {times[b - 1]} s); at most "
                                     f"max_gap_s={max_gap_s} s is interpolated")
        for d in range(3):
            values[~ok, m, d] = np.interp(times[~ok], times[ok], values[ok, m, d])
    filled = {str(names[m]): int(missing[:, m].sum()) for m in np.flatnonzero(missing.any(0))}
    log.append(f"{where}: interpolated dropped marker samples {filled}")
    return values


def _fingers(subject: MMMMotion, skeleton: Skeleton, times: np.ndarray, path: str,
             log: list[str]) -> np.ndarray | None:
    """(T, 2, F) finger angles found by joint name in any Kinematic sensor (A.5)."""
    if not skeleton.num_fingers:
        return None
    columns = {}
    for sensor in subject.sensors_of("Kinematic"):
        for c, name in enumerate(sensor.names):
            columns.setdefault(name, (sensor, c))
    wanted = [skeleton.finger_joint_names(side) for side in (0, 1)]
    found = [[j in columns for j in hand] for hand in wanted]
    if not any(map(any, found)):
        log.append("no finger joints in the Kinematic sensors; fingers=None")
        return None
    if not all(map(all, found)):
        lost = [j for hand, f in zip(wanted, found, strict=True) for j, ok in zip(hand, f,
                                                                                   strict=True) if not ok]
        raise MMMFormatError(path, f"subject Motion {subject.name!r}: finger joints {lost} are "
                             "missing from the Kinematic sensors")
    out = np.empty((times.size, 2, skeleton.num_fingers))
    for side, hand in enumerate(wanted):
        for f, joint in enumerate(hand):
            sensor, c = columns[joint]
            if sensor.times.size == 0:
                raise MMMFormatError(path, f"Kinematic sensor of {joint!r} has no measurement")
            out[:, side, f] = _on_times(sensor.times, sensor.values[:, c], times)
    return out


def _object_markers(motion: MMMMotion, times: np.ndarray, path: str, max_gap_s: float,
                    log: list[str]) -> np.ndarray:
    """(T, 4, 3) markers of one object, by documented name where possible (A.6)."""
    where = f"object Motion {motion.name!r}"
    sensors = [s for s in motion.sensors_of("MoCapMarker") if s.times.size and s.names]
    if not sensors:
        raise MMMFormatError(path, f"{where}: no MoCapMarker data; an object needs 4 markers")
    sensor = sensors[0]
    expected = object_marker_names(motion.name)
    if all(n in sensor.names for n in expected):
        picked = list(expected)
    elif len(sensor.names) >= 4:
        picked = list(sensor.names[:4])
        log.append(f"{where}: markers {list(sensor.names)} are not the documented {list(expected)}; "
                   "using the first four in file order")
    else:
        raise MMMFormatError(path, f"{where}: {len(sensor.names)} markers "
                             f"{list(sensor.names)}; expected 4")
    values = sensor.values[:, [sensor.names.index(n) for n in picked]]
    values = _fill_gaps(sensor.times, values, picked, where, path, max_gap_s, log)
    return _on_times(sensor.times, values, times)


def _object_class(motion: MMMMotion, log: list[str]) -> str:
    """A KIT object's class is its name; else the ``Objects/<class>/`` folder of its model."""
    if motion.name in KIT_OBJECT_LOOKUP_ORDER:
        return motion.name
    parts = Path(motion.model_path or "").parts
    if len(parts) >= 3 and parts[-3] == "Objects" and parts[-2] in KIT_OBJECT_LOOKUP_ORDER:
        return parts[-2]
    log.append(f"object Motion {motion.name!r} is not a KIT object (A.6); its class is its name")
    return motion.name


def _extents(motion: MMMMotion, cls: str, first: np.ndarray) -> np.ndarray:
    """(3,) mm: the A.6 table by mesh variant or class, else the markers' principal spread."""
    variant = Path(motion.model_path or "").stem
    for key in (variant, cls):
        if key in KIT_OBJECT_EXTENTS_CM:
            return np.array(KIT_OBJECT_EXTENTS_CM[key]) * 10.0
    centred = first - first.mean(0)
    axes = np.linalg.svd(centred, full_matrices=False)[2] if centred.any() else np.eye(3)
    spread = np.ptp(centred @ axes.T, axis=0)
    return np.maximum(np.sort(np.abs(spread))[::-1], _MIN_EXTENT_MM)


def _annotations(doc: MMMDocument, times: np.ndarray, names: tuple[str, ...],
                 max_objects: int | None, log: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame contact (T, 2) and actions (T, 2) from the two Segmentations (A.7, A.10.1)."""
    segmentations = doc.segmentations or ()
    if len(segmentations) != 2:
        if len(segmentations) < 2:
            raise MMMFormatError(doc.path, f"Segment holds {len(segmentations)} Segmentation; "
                                 "expected 2 (left hand, then right hand)")
        log.append(f"Segment holds {len(segmentations)} Segmentations; the first two are used")
    index = {n: i for i, n in enumerate(names)}
    contact = np.full((times.size, 2), -1, dtype=np.int64)
    actions = np.full((times.size, 2), "", dtype=object)
    unknown: set[str] = set()
    for side, segments in enumerate(segmentations[:2]):
        held, labels, previous = [], [], -1
        for k, seg in enumerate(segments):
            obj = index.get(seg.main, -1) if seg.main is not None else -1
            if seg.main is not None and obj < 0 and seg.main not in KIT_TABLE_NAMES:
                log.append(f"{_HANDS[side]} hand segment {k + 1}: main={seg.main!r} is no object "
                           "of the recording")
            label = seg.label
            if label and label not in KIT_ACTION_LABELS:
                unknown.add(label)
                label = "unknown"
            elif label in NO_CONTACT_ACTIONS:
                previous, obj = obj, -1  # the object named here may still be carried forward
                held.append(obj), labels.append(label)
                continue
            elif label and obj < 0:  # an action that holds something, main missing: carry forward
                if previous < 0:
                    raise MMMFormatError(doc.path, f"{_HANDS[side]} hand segment {k + 1} "
                                         f"({label!r}, {seg.start}-{seg.end} s) holds an object "
                                         "but names none, and the segment before names none "
                                         "(A.10.1)", element=f"Segment/Segmentation #{side + 1}")
                obj = previous
            held.append(obj), labels.append(label)
            previous = obj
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
        distance_mm (float), speed_mm_s (float), window_s (float): the thresholds above.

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
    return np.linalg.norm(_on_times(times, points, hi) - _on_times(times, points, lo), axis=-1) / span


def _cache_file(path: Path, cache_dir: Path, options: dict) -> Path:
    """``<cache_dir>/<sha256 of loader version, options and file bytes>.npz``."""
    digest = hashlib.sha256(f"{LOADER_VERSION}\n{json.dumps(options, sort_keys=True)}\n".encode())
    try:
        with open(path, "rb") as fh:
            while chunk := fh.read(1 << 20):
                digest.update(chunk)
    except OSError as exc:
        raise MMMFormatError(path, f"cannot read the file ({exc})") from None
    return cache_dir / f"{digest.hexdigest()}.npz"


def load_dataset(
    root: str | os.PathLike,
    split: str = "train",
    takes: dict[str, tuple[int, ...]] | None = None,
    actions: tuple[str, ...] = KIT_MAIN_ACTIONS,
    *,
    on_error: str = "raise",
    cache_dir: str | os.PathLike | None = None,
    **options,
) -> LoadResult:
    """Load the recordings ``<root>/<MainAction>/files_motions_<id>/<take>.xml`` (A.2).

    Motion folders whose name contains ``comments`` or ``txt`` are skipped; within a motion
    folder the XML files are sorted by name and a file's position is its take index (A.10.12).

    Args:
        root: the dataset folder.
        split (str): a key of ``takes`` (``"train"``, ``"val"``) or ``"all"``.
        takes (dict | None): take indices per split; default :data:`DEFAULT_TAKES`.
        actions (tuple[str, ...]): main-action folders to read; default the paper's nine.
        on_error (str): ``"raise"`` stops at the first bad file; ``"skip"`` warns, skips it and
            lists it in :attr:`LoadResult.skipped`.
        cache_dir: the ``.npz`` cache folder, or ``None``.
        **options: passed to :func:`load_recording` (``skeleton``, ``max_gap_s``, ...).

    Returns:
        LoadResult: Sequences in (action, motion folder, take) order, each with ``meta`` keys
        ``main_action``, ``motion_id``, ``take`` and ``take_index``; and the skipped files.

    Raises:
        MMMFormatError: if no recording is found for the selection, or none could be loaded;
            with ``on_error="raise"``, the first bad file's error.
    """
    takes = DEFAULT_TAKES if takes is None else takes
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error: expected 'raise' or 'skip', got {on_error!r}")
    if split != "all" and split not in takes:
        raise ValueError(f"split: expected 'all' or one of {sorted(takes)}, got {split!r}")
    root, chosen = Path(root), []
    for action in actions:
        if not (root / action).is_dir():
            continue
        for folder in sorted(p for p in (root / action).iterdir() if p.is_dir()):
            if "comments" in folder.name or "txt" in folder.name:
                continue
            files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".xml" and p.is_file())
            chosen += [(f, i) for i, f in enumerate(files) if split == "all" or i in takes[split]]
    if not chosen:
        raise MMMFormatError(root, f"no recordings for split {split!r}: expected "
                             f"<root>/<action>/files_motions_<id>/<take>.xml with actions "
                             f"{list(actions)} and takes {takes.get(split, 'all')}")
    result = LoadResult()
    for file, take in chosen:
        try:
            seq = load_recording(file, cache_dir=cache_dir, **options)
        except MMMFormatError as exc:
            if on_error == "raise":
                raise
            result.skipped.append((str(file), str(exc)))
            warnings.warn(f"skipping {file}: {exc}", stacklevel=2)
        else:
            result.sequences.append(seq.replace(meta=dict(seq.meta, take_index=take)))
    if not result.sequences:
        raise MMMFormatError(root, f"no recording could be loaded\n{result.summary()}")
    return result
