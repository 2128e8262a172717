"""Reading the streams of a parsed KIT MoCap file: subject markers, fingers, objects, extents.

The rules are those of ``data_formats.md`` A.4–A.6 and A.10.2, as summarised in
:mod:`omm_pem.data.kit_mocap`. Every function raises :class:`~omm_pem.data.mmm.MMMFormatError`
naming the file, and appends what it repaired to ``log`` (the loader turns that into warnings).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..skeleton import Skeleton
from .mmm_document import MMMDocument, MMMFormatError, MMMMotion
from .mmm_writer import object_marker_names
from .vocab import KIT_OBJECT_LOOKUP_ORDER

__all__ = [
    "KIT_OBJECT_EXTENTS_CM",
    "find_subject",
    "read_subject_markers",
    "resample_linear",
    "fill_gaps",
    "read_fingers",
    "read_object_markers",
    "object_class",
    "object_extents",
]

#: Object extents x, y, z in cm, axes as in the mesh (A.6), by mesh variant or object name.
KIT_OBJECT_EXTENTS_CM: dict[str, tuple[float, float, float]] = {
    "kitchen_sideboard": (140.0, 60.0, 88.0), "cucumber_cut": (4.5, 25.0, 4.5),
    "cucumber_peel": (4.5, 4.5, 34.0), "mixing_bowl_green": (28.39, 17.32, 28.39),
    "mixing_bowl_small": (20.0, 20.0, 20.0), "cup_small": (7.98, 9.00, 7.98),
    "cup_large": (8.60, 13.00, 8.60), "plate_dish": (27.60, 1.80, 27.60),
    "cutting_board_small": (14.92, 1.79, 30.39),
}  # fmt: skip

_MIN_EXTENT_MM = 10.0  # markers spread in a plane give one zero axis; no object is that thin


def find_subject(doc: MMMDocument) -> MMMMotion:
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


def read_subject_markers(subject: MMMMotion, skeleton: Skeleton, path: str, max_gap_s: float,
                         log: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The subject's marker times (T,) and positions (T, J, 3), mapped by name onto ``skeleton``."""
    markers = max(subject.sensors_of("MoCapMarker"), key=lambda s: len(s.names))
    where = f"subject Motion {subject.name!r}"
    if markers.times.size == 0 or not markers.names:
        raise MMMFormatError(path, f"{where}: the MoCapMarker sensor is empty; expected the "
                             f"{skeleton.num_joints} markers of skeleton {skeleton.name!r}")
    unknown = [n for n in markers.names if n not in skeleton.joint_names]
    if unknown:
        raise MMMFormatError(path, f"{where}: unknown marker names {unknown}; expected the "
                             f"{skeleton.num_joints} markers of skeleton {skeleton.name!r}")
    missing = [n for n in skeleton.joint_names if n not in markers.names]
    if missing:
        raise MMMFormatError(path, f"{where}: markers {missing} are missing entirely (no "
                             "MarkerPosition in any measurement)")
    order = [markers.names.index(n) for n in skeleton.joint_names]
    values = fill_gaps(markers.times, markers.values[:, order], skeleton.joint_names, where, path,
                       max_gap_s, log)
    return markers.times, values


def resample_linear(src: np.ndarray, values: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Linear interpolation along axis 0 from times ``src`` to ``dst``, end values held (A.10.2).

    Written as v[i] + w (v[i+1] - v[i]) so that a stream standing still stays still bit for bit.
    """
    if src.shape == dst.shape and np.array_equal(src, dst):
        return values
    if src.size == 1:
        return np.repeat(values, dst.size, axis=0)
    i = np.clip(np.searchsorted(src, dst, side="right") - 1, 0, src.size - 2)
    w = np.clip((dst - src[i]) / (src[i + 1] - src[i]), 0.0, 1.0)
    w = w.reshape((-1,) + (1,) * (values.ndim - 1))
    return values[i] + w * (values[i + 1] - values[i])


def fill_gaps(times: np.ndarray, values: np.ndarray, names, where: str, path: str,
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


def read_fingers(subject: MMMMotion, skeleton: Skeleton, times: np.ndarray, path: str,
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
        lost = [j for hand in wanted for j in hand if j not in columns]
        raise MMMFormatError(path, f"subject Motion {subject.name!r}: finger joints {lost} are "
                             "missing from the Kinematic sensors")
    out = np.empty((times.size, 2, skeleton.num_fingers))
    for side, hand in enumerate(wanted):
        for f, joint in enumerate(hand):
            sensor, c = columns[joint]
            if sensor.times.size == 0:
                raise MMMFormatError(path, f"Kinematic sensor of {joint!r} has no measurement")
            out[:, side, f] = resample_linear(sensor.times, sensor.values[:, c], times)
    return out


def read_object_markers(motion: MMMMotion, times: np.ndarray, path: str, max_gap_s: float,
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
    values = fill_gaps(sensor.times, values, picked, where, path, max_gap_s, log)
    return resample_linear(sensor.times, values, times)


def object_class(motion: MMMMotion, log: list[str]) -> str:
    """A KIT object's class is its name; else the ``Objects/<class>/`` folder of its model."""
    if motion.name in KIT_OBJECT_LOOKUP_ORDER:
        return motion.name
    parts = Path(motion.model_path or "").parts
    if len(parts) >= 3 and parts[-3] == "Objects" and parts[-2] in KIT_OBJECT_LOOKUP_ORDER:
        return parts[-2]
    log.append(f"object Motion {motion.name!r} is not a KIT object (A.6); its class is its name")
    return motion.name


def object_extents(motion: MMMMotion, cls: str, first: np.ndarray) -> np.ndarray:
    """(3,) mm: the A.6 table by mesh variant or class, else the markers' principal spread."""
    variant = Path(motion.model_path or "").stem
    for key in (variant, cls):
        if key in KIT_OBJECT_EXTENTS_CM:
            return np.array(KIT_OBJECT_EXTENTS_CM[key]) * 10.0
    centred = first - first.mean(0)
    axes = np.linalg.svd(centred, full_matrices=False)[2] if centred.any() else np.eye(3)
    spread = np.ptp(centred @ axes.T, axis=0)
    return np.maximum(np.sort(np.abs(spread))[::-1], _MIN_EXTENT_MM)
