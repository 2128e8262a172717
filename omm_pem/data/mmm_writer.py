"""Write a :class:`~omm_pem.data.sequence.Sequence` as MMM 2.0 XML in the KIT dataset's layout.

The layout follows ``data_formats.md`` A.3–A.9, so that synthetic recordings and KIT recordings go
through one loader (:func:`omm_pem.data.kit_mocap.load_recording`):

- the subject Motion (named by its id) with ``Model/ModelProcessorConfig`` (Height, and Mass and
  HandLength where ``meta`` has them), a ModelPose sensor, Kinematic sensors in the raw order
  body (44 joints, written as zeros: the Sequence holds no body angles), right hand, left hand
  (19 finger joints each), and a MoCapMarker sensor with the 53 markers;
- one Motion per object with ModelPose (centroid of its markers, rotation from the markers) and a
  MoCapMarker sensor with its 4 markers, named per the A.6 table;
- the table Motion ``kitchen_sideboard`` (ModelPose from ``Sequence.table``; markers ``ks_01..04``
  placed at fixed offsets around it, since the Sequence holds none);
- ``Segment`` with two ``Segmentation`` elements, left then right, one ``Segment`` per run of equal
  (action, contact), ``Annotation@main`` naming the held object.

**Precision.** Marker, root and joint values are written in fixed point with ``precision``
decimals, so each differs from the Sequence by at most ``0.5 * 10**-precision`` in file units
(mm, rad) plus float64 rounding. Times (timesteps and segment bounds) are written with Python's
shortest exact ``repr``, so they, and the frame-to-segment assignment, round-trip exactly.

**Names.** Objects outside the A.6 table get markers ``<name>_01 .. <name>_04`` and the model path
``.../Model/Objects/<class>/<name>.xml``, which is how the loader recovers a class that differs
from the instance name.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from .sequence import Sequence
from .vocab import FINE_ACTIONS, NO_CONTACT_ACTIONS

__all__ = [
    "write_mmm",
    "MMM_BODY_JOINTS",
    "KIT_OBJECT_MARKERS",
    "KIT_ACTION_LABELS",
    "TABLE_MARKER_OFFSETS",
    "object_marker_names",
]

#: The 44 body joints of the MMM model, in the order of the raw Kinematic sensor (A.5).
MMM_BODY_JOINTS: tuple[str, ...] = tuple(f"{j}_joint" for j in (
    "BLNx", "BLNy", "BLNz", "BPx", "BPy", "BPz", "BTx", "BTy", "BTz", "BUNx", "BUNy", "BUNz",
    "LAx", "LAy", "LAz", "LEx", "LEz", "LHx", "LHy", "LHz", "LKx", "LSx", "LSy", "LSz", "LWx",
    "LWy", "LFx", "LMrot", "RAx", "RAy", "RAz", "REx", "REz", "RHx", "RHy", "RHz", "RKx", "RSx",
    "RSy", "RSz", "RWx", "RWy", "RFx", "RMrot",
))  # fmt: skip


def _numbered(prefix: str, fmt: str = "{}{:02d}") -> tuple[str, ...]:
    return tuple(fmt.format(prefix, k) for k in range(1, 5))


#: Marker names of each KIT object, in the order the loader stacks them (A.6).
KIT_OBJECT_MARKERS: dict[str, tuple[str, ...]] = {
    "apple_juice": _numbered("aj_"), "apple_juice_lid": _numbered("aj_lid", "{}{}"),
    "broom": _numbered("broom", "{}{}"), "cucumber_attachment": _numbered("ca_"),
    "cup_large": _numbered("cl_"), "cup_small": _numbered("sc_"),
    "cutting_board_small": _numbered("cbs_"), "draining_rack": _numbered("draining_rack_"),
    "egg_whisk": _numbered("ew_"), "knife_black": _numbered("knife_black_"),
    "ladle": _numbered("ladle_"), "milk_small": _numbered("milk_small_"),
    "milk_small_lid": _numbered("ms_lid", "{}{}"), "mixing_bowl_green": _numbered("mbg_"),
    "mixing_bowl_small": _numbered("mbs_"), "peeler": _numbered("peeler", "{}{}"),
    "plate_dish": _numbered("plate_"), "rolling_pin": _numbered("rolling_pin", "{}{}"),
    "salad_fork": _numbered("salad_fork", "{}{}"), "salad_spoon": _numbered("salad_spoon", "{}{}"),
    "sponge_small": _numbered("sponge_dry_"), "tablespoon": _numbered("tablespoon_"),
    "kitchen_sideboard": _numbered("ks_"), "kitchen_sideboard_long": _numbered("ksl_"),
}  # fmt: skip

#: Every segment label the KIT annotations use (A.7): main tasks, then the fine actions.
KIT_ACTION_LABELS: frozenset[str] = frozenset((
    "Close", "Cut", "Mix", "Open", "Peel", "Pour", "RollOut", "Scoop", "Stir", "Transfer", "Wipe",
    "Shake", "Regrasp", "Sweep", *FINE_ACTIONS,
))  # fmt: skip

#: Where the writer puts the four table markers relative to the table root (mm); invented.
TABLE_MARKER_OFFSETS = np.array([[-700.0, -300.0, 0.0], [700.0, -300.0, 0.0],
                                 [700.0, 300.0, 0.0], [-700.0, 300.0, 0.0]])
_MODEL_ROOT = "/MMMTools/data/Model"
_DEFAULT_SUBJECT = "0"
_T3, _T4, _T5, _T6 = "\t" * 3, "\t" * 4, "\t" * 5, "\t" * 6


def object_marker_names(name: str) -> tuple[str, ...]:
    """The 4 marker names of an object: the A.6 table, else ``<name>_01`` .. ``<name>_04``."""
    return KIT_OBJECT_MARKERS.get(name, _numbered(f"{name}_"))


def write_mmm(sequence: Sequence, path: str | os.PathLike, precision: int = 6) -> Path:
    """Write ``sequence`` as an MMM 2.0 file, atomically (temporary file, then rename).

    Args:
        sequence (Sequence): a 3-D recording with K = 4 markers per object.
        path: the ``.xml`` file to write; its folder is created.
        precision (int): decimals of every marker, root and joint value (0–15). Default: 6.

    Returns:
        Path: ``path``.

    Raises:
        ValueError: for a 2-D skeleton, K ≠ 4, or a bad ``precision``.

    Warns:
        UserWarning: when some frames' (action, contact) pairs cannot be told apart by the A.10.1
            reading rules (e.g. "Approach" while holding), so they will not read back as written.

    Example:
        >>> write_mmm(seq, "out/Cut/files_motions_0/Cut_00.xml")  # doctest: +SKIP
    """
    seq = sequence
    if not isinstance(precision, int) or not 0 <= precision <= 15:
        raise ValueError(f"precision: expected an int in [0, 15], got {precision!r}")
    if seq.skeleton.dims != 3:
        raise ValueError(f"sequence: MMM files hold 3-D data, got a {seq.skeleton.dims}-D skeleton")
    if seq.num_objects and seq.objects.shape[2] != 4:
        raise ValueError(f"sequence: the KIT layout has 4 markers per object, got "
                         f"K={seq.objects.shape[2]}")
    num = f"%.{precision}f"
    stamps = [repr(float(t)) for t in seq.times]
    parts = ["<?xml version='1.0' encoding='utf-8'?>\n",
             f"<MMM version=\"2.0\" name={quoteattr(seq.name)}>\n"]
    parts += _subject(seq, stamps, num)
    models = seq.meta.get("object_models") or {}
    for n, (name, cls) in enumerate(zip(seq.object_names, seq.object_classes, strict=True)):
        model = models.get(name, f"{_MODEL_ROOT}/Objects/{cls}/{name}.xml")
        root, rot = _rigid_pose(seq.objects[:, n])
        parts += _motion(name, model, "", [
            _sensor("ModelPose", "", stamps, _pose_body(num), np.concatenate([root, rot], 1)),
            _marker_sensor(object_marker_names(name), stamps, seq.objects[:, n], num)])
    if seq.table is not None:
        name = str(seq.meta.get("table_name") or "kitchen_sideboard")
        markers = seq.table[:, None, :] + TABLE_MARKER_OFFSETS
        parts += _motion(name, f"{_MODEL_ROOT}/Objects/{name}/{name}.xml", "", [
            _sensor("ModelPose", "", stamps, _pose_body(num),
                    np.concatenate([seq.table, np.zeros_like(seq.table)], 1)),
            _marker_sensor(object_marker_names(name), stamps, markers, num)])
    parts += _segments(seq)
    parts.append("</MMM>\n")
    return _write_atomic(Path(path), "".join(parts))


def _lit(text: str) -> str:
    """Text safe inside both XML and a %-format template."""
    return escape(text).replace("%", "%%")


def _motion(name: str, model: str, config: str, sensors: list[str]) -> list[str]:
    return [f"\t<Motion name={quoteattr(name)} type=\"object\" synchronized=\"true\">\n",
            f"\t\t<Model path={quoteattr(model)}{'>' + config + '</Model>' if config else '/>'}\n",
            "\t\t<Sensors>\n", *sensors, "\t\t</Sensors>\n\t</Motion>\n"]


def _sensor(kind: str, config: str, stamps: list[str], body: str, rows: np.ndarray | None) -> str:
    """One Sensor; ``body`` is a %-template of one Measurement's children, filled from ``rows``."""
    head = (f'{_T3}<Sensor type="{kind}" version="1.0">\n'
            + (f"{_T4}<Configuration>\n{config}{_T4}</Configuration>\n" if config
               else f"{_T4}<Configuration/>\n") + f"{_T4}<Data>\n")
    template = f'{_T5}<Measurement timestep="%s">\n{body}{_T5}</Measurement>\n'
    if rows is None:
        data = "".join(template % s for s in stamps)
    else:
        data = "".join(template % (s, *r) for s, r in zip(stamps, rows.tolist(), strict=True))
    return f"{head}{data}{_T4}</Data>\n{_T3}</Sensor>\n"


def _pose_body(num: str) -> str:
    return f"{_T6}<RootPosition>{num} {num} {num}</RootPosition>\n" \
           f"{_T6}<RootRotation>{num} {num} {num}</RootRotation>\n"


def _marker_sensor(names, stamps: list[str], values: np.ndarray, num: str) -> str:
    body = "".join(f"{_T6}<MarkerPosition name={_lit(quoteattr(n))}>{num} {num} {num}"
                   "</MarkerPosition>\n" for n in names)
    return _sensor("MoCapMarker", "", stamps, body, values.reshape(len(stamps), -1))


def _kinematic(joints, stamps: list[str], values: np.ndarray | None, num: str) -> str:
    config = "".join(f"{_T5}<Joint name={_lit(quoteattr(j))}/>\n" for j in joints)
    if values is None:  # body angles: not part of a Sequence, written as exact zeros
        body = f"{_T6}<JointPosition>{' '.join(['0'] * len(joints))}</JointPosition>\n"
        return _sensor("Kinematic", config, stamps, body, None)
    body = f"{_T6}<JointPosition>{' '.join([num] * len(joints))}</JointPosition>\n"
    return _sensor("Kinematic", config, stamps, body, values)


def _subject(seq: Sequence, stamps: list[str], num: str) -> list[str]:
    skel, human = seq.skeleton, seq.human
    subject = str(seq.meta.get("subject", seq.meta.get("subject_id", _DEFAULT_SUBJECT)))
    names = skel.joint_names
    pelvis = [names.index(m) for m in ("LASI", "RASI", "LPSI", "RPSI") if m in names]
    root = human[:, pelvis].mean(1) if pelvis else human.mean(1)
    rot = np.zeros_like(root)
    if "LASI" in names and "RASI" in names:  # heading of forward = left x up
        left = human[:, names.index("LASI")] - human[:, names.index("RASI")]
        rot[:, 2] = np.arctan2(-left[:, 0], left[:, 1])
    height = seq.meta.get("subject_height")  # metres, as in the file (A.9)
    if height is None and seq.meta.get("subject_height_mm") is not None:
        height = float(seq.meta["subject_height_mm"]) / 1000.0
    if height is None:  # head markers sit about 8 cm below the vertex
        head = [names.index(m) for m in ("LFHD", "RFHD", "LBHD", "RBHD") if m in names]
        height = round(float(human[0, head or slice(None), 2].max()) / 1000.0 + 0.08, 3)
    config = (f"\n{_T3}<ModelProcessorConfig type=\"Winter\">\n"
              f"{_T4}<Height>{float(height)!r}</Height>\n")
    for key, tag in (("subject_mass", "Mass"), ("subject_hand_length", "HandLength")):
        if seq.meta.get(key) is not None:
            config += f"{_T4}<{tag}>{float(seq.meta[key])!r}</{tag}>\n"
    config += f"{_T3}</ModelProcessorConfig>\n\t\t"
    sensors = [_sensor("ModelPose", "", stamps, _pose_body(num), np.concatenate([root, rot], 1)),
               _kinematic(MMM_BODY_JOINTS, stamps, None, num)]
    if seq.fingers is not None and skel.num_fingers:
        for side in (1, 0):  # raw files: right hand, then left hand (A.5)
            joints = skel.finger_joint_names(side)
            sensors.append(_kinematic(joints, stamps, seq.fingers[:, side], num))
    sensors.append(_marker_sensor(names, stamps, human, num))
    motion = _motion(subject, f"{_MODEL_ROOT}/Winter/mmm.xml", config, sensors)
    motion[0] = f"\t<Motion name={quoteattr(subject)} synchronized=\"true\">\n"
    return motion


def _rigid_pose(markers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and Euler angles (R = Rz·Ry·Rx, A.5) of a marker set relative to its first frame.

    Shape:
        markers (T, K, 3) -> root (T, 3) mm, rotation (T, 3) rad.
    """
    root = markers.mean(1)
    centred = markers - root[:, None]
    cov = np.einsum("ki,tkj->tij", centred[0], centred)  # Kabsch: frame 0 -> frame t
    u, _, vt = np.linalg.svd(cov)
    v = np.swapaxes(vt, 1, 2)
    flip = np.sign(np.linalg.det(v @ np.swapaxes(u, 1, 2)))
    v[:, :, 2] *= np.where(flip == 0, 1.0, flip)[:, None]
    R = v @ np.swapaxes(u, 1, 2)
    rot = np.stack([np.arctan2(R[:, 2, 1], R[:, 2, 2]),
                    -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0)),
                    np.arctan2(R[:, 1, 0], R[:, 0, 0])], axis=1)
    return root, rot


def _segments(seq: Sequence) -> list[str]:
    """The Segment block: per hand, one Segment per run of equal (action, contact)."""
    T, times = seq.num_frames, seq.times
    tail = times[-1] + (times[-1] - times[-2] if T > 1 else 0.01)
    bounds = [repr(float(t)) for t in times] + [repr(float(tail))]
    out, clashes, unknown = ["\t<Segment>\n"], 0, set()
    for side in (0, 1):
        contact = seq.contact[:, side]
        if seq.actions is not None:
            labels = seq.actions[:, side].astype(str)
        else:
            labels = np.where(contact >= 0, "Hold", "Idle")
        cut = np.flatnonzero((labels[1:] != labels[:-1]) | (contact[1:] != contact[:-1])) + 1
        runs = list(zip(np.r_[0, cut].tolist(), np.r_[cut, T].tolist(), strict=True))
        held = [int(contact[a]) for a, _ in runs]
        out.append("\t\t<Segmentation>\n")
        for k, (a, b) in enumerate(runs):
            label, obj = str(labels[a]), held[k]
            if label == "" and obj < 0:
                continue  # unannotated frames: no segment
            if label and label not in KIT_ACTION_LABELS:
                unknown.add(label)
            elif label and (label in NO_CONTACT_ACTIONS) == (obj >= 0):
                clashes += b - a
            attrs = ""
            if obj >= 0:
                attrs += f" main={quoteattr(seq.object_names[obj])}"
            target = _target(label, held, k)
            if target >= 0:
                attrs += f" target={quoteattr(seq.object_names[target])}"
            out.append(f'\t\t\t<Segment start="{bounds[a]}" end="{bounds[b]}">\n'
                       f"\t\t\t\t<Annotation{attrs}>{escape(label)}</Annotation>\n\t\t\t</Segment>\n")
        out.append("\t\t</Segmentation>\n")
    out.append("\t</Segment>\n")
    if clashes:
        warnings.warn(f"write_mmm: sequence {seq.name!r}: {clashes} hand-frames pair a no-contact "
                      "action (Idle/Approach/Retreat) with contact, or another action with none; "
                      "they will not read back as written (data_formats.md A.10.1)", stacklevel=3)
    if unknown:
        warnings.warn(f"write_mmm: sequence {seq.name!r}: action labels {sorted(unknown)} are not "
                      "KIT labels; the loader will read them as 'unknown'", stacklevel=3)
    return out


def _target(label: str, held: list[int], k: int) -> int:
    """The object an Approach moves to (next held) or a Retreat leaves (previous held), else -1."""
    if label == "Approach":
        return next((h for h in held[k + 1:] if h >= 0), -1)
    if label == "Retreat":
        return next((h for h in reversed(held[:k]) if h >= 0), -1)
    return -1


def _write_atomic(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 is too strict for a data file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
