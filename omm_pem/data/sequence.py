"""``Sequence``: one recording in the library's canonical form.

Every loader (synthetic, KIT MoCap, KIT RGBD) produces Sequences and everything downstream
(windowing, distractors, masking) consumes them. Units are those of the raw data: millimetres for
positions, radians for finger angles, seconds for time. Centring and scaling happen in the window
pipeline, never here.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..skeleton import Skeleton

__all__ = ["Sequence", "ObjectMesh", "CONTACT_SOURCES"]

CONTACT_SOURCES = ("annotation", "estimated")


@dataclass(frozen=True)
class ObjectMesh:
    """A triangle mesh in the object's own frame, millimetres.

    Attributes:
        vertices (np.ndarray): (V, 3) float.
        faces (np.ndarray): (F, 3) int.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def to_trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` (not processed, so vertex order is kept)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


@dataclass(frozen=True, eq=False)
class Sequence:
    """One recording, validated on construction.

    Attributes:
        name (str): identifier, unique within a dataset (e.g. ``"Cut/subject_1/take_0"``).
        times (np.ndarray): (T,) seconds, strictly increasing.
        human (np.ndarray): (T, J, D) joint or marker positions, millimetres.
        objects (np.ndarray): (T, N, K, D) object markers (K = 4) or centroids (K = 1), mm.
        object_names (tuple[str, ...]): N unique instance names.
        object_classes (tuple[str, ...]): N class names (several instances may share one).
        contact (np.ndarray): (T, 2) int, per hand (left, right) the index of the held object or -1.
        skeleton (Skeleton): names the J joints and the arms.
        fingers (np.ndarray | None): (T, 2, F) finger angles in radians, [left, right].
        actions (np.ndarray | None): (T, 2) str, per-hand action label at each frame ("" unknown).
        object_meshes (tuple[ObjectMesh | None, ...] | None): per object, in its own frame.
        object_extents (np.ndarray | None): (N, 3) bounding-box sizes in mm.
        table (np.ndarray | None): (T, D) table root position per frame, mm (the centring origin).
        contact_source (str): ``"annotation"`` or ``"estimated"``.
        meta (dict): free-form JSON-serialisable metadata (subject, task, take, main action, file).
        human_confidence (np.ndarray | None): (T, J) per-joint detection confidence; 0 marks a
            joint that was not measured (its position is then 0, not an estimate).
    """

    name: str
    times: np.ndarray
    human: np.ndarray
    objects: np.ndarray
    object_names: tuple[str, ...]
    object_classes: tuple[str, ...]
    contact: np.ndarray
    skeleton: Skeleton
    fingers: np.ndarray | None = None
    actions: np.ndarray | None = None
    object_meshes: tuple[ObjectMesh | None, ...] | None = None
    object_extents: np.ndarray | None = None
    table: np.ndarray | None = None
    contact_source: str = "annotation"
    meta: dict[str, Any] = field(default_factory=dict)
    human_confidence: np.ndarray | None = None

    def __post_init__(self) -> None:
        _set = object.__setattr__
        where = f"Sequence {self.name!r}"
        times = np.asarray(self.times, dtype=np.float64)
        if times.ndim != 1 or times.size == 0:
            raise ValueError(f"{where}: times: expected a non-empty (T,) array, got {times.shape}")
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise ValueError(f"{where}: times: expected finite, strictly increasing seconds")
        T = times.shape[0]
        J, D = self.skeleton.num_joints, self.skeleton.dims
        human = _float_array(self.human, (T, J, D), "human", where)
        objects = np.asarray(self.objects, dtype=np.float64)
        if objects.ndim != 4 or objects.shape[0] != T or objects.shape[3] != D:
            raise ValueError(f"{where}: objects: expected shape ({T}, N, K, {D}), got {objects.shape}")
        _finite(objects, "objects", where)
        N = objects.shape[1]
        names = tuple(str(n) for n in self.object_names)
        classes = tuple(str(c) for c in self.object_classes)
        if len(names) != N or len(classes) != N:
            raise ValueError(
                f"{where}: object_names/object_classes: expected {N} entries each, got "
                f"{len(names)} and {len(classes)}"
            )
        if len(set(names)) != N:
            raise ValueError(f"{where}: object_names: names must be unique, got {names}")
        contact = np.asarray(self.contact)
        if contact.shape != (T, 2) or not np.issubdtype(contact.dtype, np.integer):
            raise ValueError(
                f"{where}: contact: expected an integer ({T}, 2) array, got {contact.dtype} {contact.shape}"
            )
        if contact.size and (contact.min() < -1 or contact.max() >= N):
            raise ValueError(f"{where}: contact: values must lie in [-1, {N - 1}]")
        fingers = None
        if self.fingers is not None:
            F = self.skeleton.num_fingers
            fingers = _float_array(self.fingers, (T, 2, F), "fingers", where)
        actions = None
        if self.actions is not None:
            actions = np.asarray(self.actions, dtype=str)
            if actions.shape != (T, 2):
                raise ValueError(f"{where}: actions: expected shape ({T}, 2), got {actions.shape}")
        if self.object_meshes is not None and len(self.object_meshes) != N:
            raise ValueError(f"{where}: object_meshes: expected {N} entries, got {len(self.object_meshes)}")
        extents = None
        if self.object_extents is not None:
            extents = _float_array(self.object_extents, (N, 3), "object_extents", where)
        table = None
        if self.table is not None:
            table = _float_array(self.table, (T, D), "table", where)
        human_confidence = None
        if self.human_confidence is not None:
            human_confidence = _float_array(
                self.human_confidence, (T, J), "human_confidence", where
            )
        if self.contact_source not in CONTACT_SOURCES:
            raise ValueError(
                f"{where}: contact_source: expected one of {CONTACT_SOURCES}, got {self.contact_source!r}"
            )
        _set(self, "times", times)
        _set(self, "human", human)
        _set(self, "objects", objects)
        _set(self, "object_names", names)
        _set(self, "object_classes", classes)
        _set(self, "contact", contact.astype(np.int64))
        _set(self, "fingers", fingers)
        _set(self, "actions", actions)
        _set(self, "object_extents", extents)
        _set(self, "table", table)
        _set(self, "meta", dict(self.meta))
        _set(self, "human_confidence", human_confidence)

    # -- sizes ------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        """T."""
        return self.times.shape[0]

    @property
    def num_objects(self) -> int:
        """N."""
        return self.objects.shape[1]

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return float(self.times[-1] - self.times[0])

    def replace(self, **changes: Any) -> Sequence:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence):
            return NotImplemented
        mine, theirs = _to_arrays(self), _to_arrays(other)
        return mine.keys() == theirs.keys() and all(np.array_equal(mine[k], theirs[k]) for k in mine)

    # -- persistence ------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the sequence as ``.npz`` atomically (a temporary file renamed into place)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez_compressed(fh, **_to_arrays(self))
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Sequence:
        """Read a sequence written by :meth:`save`."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as exc:
            raise ValueError(f"{path}: not a readable Sequence .npz file ({exc})") from exc
        try:
            header = json.loads(str(data["header"]))
            skel = header["skeleton"]
            skeleton = Skeleton.preset(skel["name"], **skel.get("kwargs", {}))
            meshes = None
            if header["has_meshes"]:
                meshes = tuple(
                    ObjectMesh(data[f"mesh_{i}_vertices"], data[f"mesh_{i}_faces"])
                    if f"mesh_{i}_vertices" in data
                    else None
                    for i in range(len(header["object_names"]))
                )
            return cls(
                name=header["name"],
                times=data["times"],
                human=data["human"],
                objects=data["objects"],
                object_names=tuple(header["object_names"]),
                object_classes=tuple(header["object_classes"]),
                contact=data["contact"],
                skeleton=skeleton,
                fingers=data.get("fingers"),
                actions=data.get("actions"),
                object_meshes=meshes,
                object_extents=data.get("object_extents"),
                table=data.get("table"),
                contact_source=header["contact_source"],
                meta=header["meta"],
                human_confidence=data.get("human_confidence"),
            )
        except KeyError as exc:
            raise ValueError(f"{path}: Sequence file lacks the entry {exc}") from exc


def _skeleton_header(skeleton: Skeleton) -> dict[str, Any]:
    if skeleton.name == "bimacs":
        return {"name": "bimacs", "kwargs": {"dims": skeleton.dims}}
    if skeleton.name == "kit_mmm":
        return {"name": "kit_mmm", "kwargs": {"fingers": skeleton.num_fingers > 0}}
    raise ValueError(f"skeleton: only preset skeletons can be saved, got {skeleton.name!r}")


def _to_arrays(seq: Sequence) -> dict[str, np.ndarray]:
    header = {
        "name": seq.name,
        "object_names": list(seq.object_names),
        "object_classes": list(seq.object_classes),
        "skeleton": _skeleton_header(seq.skeleton),
        "contact_source": seq.contact_source,
        "has_meshes": seq.object_meshes is not None,
        "meta": seq.meta,
    }
    arrays: dict[str, np.ndarray] = {
        "header": np.array(json.dumps(header, sort_keys=True)),
        "times": seq.times,
        "human": seq.human,
        "objects": seq.objects,
        "contact": seq.contact,
    }
    for key in ("fingers", "actions", "object_extents", "table", "human_confidence"):
        value = getattr(seq, key)
        if value is not None:
            arrays[key] = value
    if seq.object_meshes is not None:
        for i, mesh in enumerate(seq.object_meshes):
            if mesh is not None:
                arrays[f"mesh_{i}_vertices"] = np.asarray(mesh.vertices, dtype=np.float64)
                arrays[f"mesh_{i}_faces"] = np.asarray(mesh.faces, dtype=np.int64)
    return arrays


def _float_array(value: Any, shape: tuple[int, ...], name: str, where: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"{where}: {name}: expected shape {shape}, got {array.shape}")
    _finite(array, name, where)
    return array


def _finite(array: np.ndarray, name: str, where: str) -> None:
    if not np.all(np.isfinite(array)):
        bad = np.argwhere(~np.isfinite(array))[0].tolist()
        raise ValueError(f"{where}: {name}: expected finite values, found NaN/inf at index {bad}")
