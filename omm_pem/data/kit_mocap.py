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
from .kit_mocap_contact import contact_from_segments, estimate_contact
from .kit_mocap_streams import (
    KIT_OBJECT_EXTENTS_CM,
    find_subject,
    object_class,
    object_extents,
    read_fingers,
    read_object_markers,
    read_subject_markers,
    resample_linear,
)
from .load_result import LoadResult
from .mmm import MMMDocument, MMMFormatError, parse_mmm
from .sequence import Sequence
from .vocab import KIT_MAIN_ACTIONS, KIT_OBJECT_LOOKUP_ORDER, KIT_TABLE_NAMES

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

_LAYOUT = re.compile(r"files_motions_\d+")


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
    cached = None if cache_dir is None else _cache_file(path, Path(cache_dir).expanduser(), options)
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
    subject = find_subject(doc)
    times, human = read_subject_markers(subject, skeleton, path, max_gap_s, log)
    fingers = read_fingers(subject, skeleton, times, path, log)
    tables = [m for m in doc.motions if m.name in KIT_TABLE_NAMES]
    table = None
    if tables:
        pose = tables[0].sensors_of("ModelPose")
        if not pose or pose[0].times.size == 0:
            raise MMMFormatError(path, f"table Motion {tables[0].name!r} has no ModelPose data")
        table = resample_linear(pose[0].times, pose[0].values[:, 0], times)
    else:
        log.append(f"no table Motion {list(KIT_TABLE_NAMES)}; table=None")
    motions = [m for m in doc.motions if m is not subject and m.name not in KIT_TABLE_NAMES]
    if object_order == "lookup":
        rank = {n: i for i, n in enumerate(KIT_OBJECT_LOOKUP_ORDER)}
        motions.sort(key=lambda m: rank.get(m.name, len(rank)))
    objects = [read_object_markers(m, times, path, max_gap_s, log) for m in motions]
    names = tuple(m.name for m in motions)
    classes = tuple(object_class(m, log) for m in motions)
    extents = np.array([object_extents(m, c, o[0]) for m, c, o in zip(motions, classes, objects,
                                                                   strict=True)]).reshape(-1, 3)
    objects = np.stack(objects, axis=1) if objects else np.zeros((len(times), 0, 4, 3))
    if doc.segmentations:
        contact, actions = contact_from_segments(doc, times, names, max_objects, log)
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
