"""Loader of the KIT Bimanual Actions dataset ("bimacs", KIT RGBD) into :class:`Sequence`.

Reads the derived data (OpenPose ``body_pose``, tracked ``3d_objects``, optionally ``hand_pose``),
the ground-truth actions and the camera normalisation, as documented in ``data_formats.md`` B.2–B.8:

- **Body** (B.3, B.8.1): the person with the largest summed confidence over the 15 joints of
  :data:`~omm_pem.skeleton.BIMACS_JOINTS`. ``body="2d"``: pixels as released. ``body="3d"``: lifted
  through the depth frames (B.6) to mm in the tilt-normalised camera frame of the boxes. A joint
  with confidence 0, or without valid depth, is masked: position 0 and confidence 0.
- **Objects** (B.8.3, B.8.6): each tracked instance (by ``instance_name``) is its box centroid,
  K = 1. Frames where it is not detected hold the previous detection (before the first: the first).
  Objects that no hand ever contacts are frozen at their first detection. The hands' boxes are not
  objects; they serve the contact estimate only.
- **Contact** (B.8.7): per frame, the object nearest to the hand box's centroid, unless the hand's
  action is idle, approach or retreat (or unlabelled). The window rule is :func:`majority_contact`.

In ``body="2d"`` the objects and the table are projected to pixels (B.6), because a Sequence holds
the human and the objects in one frame with the same D. Errors raise :class:`BimacsFormatError`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..skeleton import Skeleton
from .bimacs_files import (
    BIMACS_TASKS,
    RecordingId,
    frame_files,
    read_body_pose,
    read_ground_truth,
    read_hand_pose,
    read_object_tracks,
)
from .bimacs_geometry import (
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    BimacsFormatError,
    CamNormTable,
    backproject,
    project,
    read_cam_norm,
    read_depth_frame,
    read_rgb_metadata,
    sample_depth,
)
from .load_result import LoadResult
from .sequence import Sequence

__all__ = [
    "BIMACS_ACTIONS", "BIMACS_TASKS", "DEFAULT_TAKE_SPLITS", "BimacsFormatError", "RecordingId",
    "estimate_contact", "majority_contact", "load_hand_pose", "load_recording", "load_dataset",
]  # fmt: skip

#: Action names by id (B.5), capitalised like the KIT MoCap fine actions so that
#: :data:`~omm_pem.data.vocab.NO_CONTACT_ACTIONS` applies to both datasets.
BIMACS_ACTIONS: tuple[str, ...] = (
    "Idle", "Approach", "Retreat", "Lift", "Place", "Hold", "Pour", "Cut", "Hammer", "Saw", "Stir",
    "Screw", "Drink", "Wipe",
)  # fmt: skip
_NO_CONTACT_IDS = (0, 1, 2)  # idle, approach, retreat (B.8.7)

#: Take numbers of each split. The authors' values are not released (B.8.10); this is our choice.
DEFAULT_TAKE_SPLITS: dict[str, tuple[int, ...]] = {
    "train": (0, 1, 2, 3, 4, 5, 6), "val": (7, 8, 9), "all": tuple(range(10)),
}  # fmt: skip

DERIVED = "bimacs_derived_data"
GROUND_TRUTH = "bimacs_rgbd_data_ground_truth"
RGBD = "bimacs_rgbd_data"
CAM_NORM = "bimacs_rgbd_data_cam_norm.json"


# -- contact -------------------------------------------------------------------------------------
def estimate_contact(hands: np.ndarray, objects: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Per-frame contact: the object nearest to each hand while its action allows contact (B.8.7).

    Args:
        hands (np.ndarray): hand-box centroids, NaN where a hand is unknown, (T, 2, 3).
        objects (np.ndarray): object centroids, (T, N, 3).
        actions (np.ndarray): per-hand action ids, -1 where unlabelled, (T, 2) int.

    Returns:
        np.ndarray: (T, 2) int, the object index or -1 (idle, approach, retreat, unlabelled, no
        hand box or no object).
    """
    T, N = objects.shape[0], objects.shape[1]
    if hands.shape != (T, 2, 3) or objects.shape != (T, N, 3) or actions.shape != (T, 2):
        raise ValueError(
            f"hands, objects, actions: expected shapes ({T}, 2, 3), (T, N, 3), ({T}, 2), got "
            f"{hands.shape}, {objects.shape}, {actions.shape}"
        )
    contact = np.full((T, 2), -1, dtype=np.int64)
    if N == 0:
        return contact
    distance = np.linalg.norm(hands[:, :, None, :] - objects[:, None, :, :], axis=-1)  # (T, 2, N)
    nearest = np.argmin(np.where(np.isfinite(distance), distance, np.inf), axis=-1)
    allowed = (actions >= 0) & ~np.isin(actions, _NO_CONTACT_IDS) & np.isfinite(hands).all(-1)
    contact[allowed] = nearest[allowed]
    return contact


def majority_contact(contact_window: np.ndarray) -> np.ndarray:
    """The authors' window rule (B.8.7): per hand, the window's most common value, -1 counted.

    Every entry other than -1 becomes the most common value; if that is -1, the whole window
    becomes -1 for that hand. Ties go to the smaller value, so -1 wins a tie.

    Args:
        contact_window (np.ndarray): per-frame contact of a window, (T, 2) or (T,) int.

    Returns:
        np.ndarray: a new array of the same shape.

    Example:
        >>> majority_contact(np.array([[-1, 2], [0, 2], [1, 2], [0, -1]]))[:, 0].tolist()
        [-1, 0, 0, 0]
    """
    window = np.asarray(contact_window)
    if window.ndim not in (1, 2) or not window.shape[0] or window.dtype.kind not in "iu":
        raise ValueError(
            f"contact_window: expected a non-empty (T, 2) or (T,) integer array, got "
            f"{window.dtype} {window.shape}"
        )
    out = window.astype(np.int64).reshape(window.shape[0], -1)  # a copy, (T, hands)
    for hand in range(out.shape[1]):
        values, counts = np.unique(out[:, hand], return_counts=True)
        mode = values[np.argmax(counts)]
        out[:, hand] = -1 if mode == -1 else np.where(out[:, hand] >= 0, mode, -1)
    return out.reshape(window.shape)


# -- one recording -------------------------------------------------------------------------------
def _usable_span(hands: np.ndarray, table_centre: np.ndarray) -> list[int] | None:
    """First and last frame at which a hand box reaches past 500 mm behind the table (B.8.9)."""
    z = np.where(np.isfinite(hands[..., 2]), hands[..., 2], -np.inf).max(axis=1)  # (T,)
    frames = np.flatnonzero(z - table_centre[2] > -500.0)
    return [int(frames[0]), int(frames[-1])] if frames.size else None


def _lift_body(xy, confidence, depth_dir: Path, chunk: int, angle: float, window: int):
    """Back-project the detected keypoints through the depth frames (B.6); masked where no depth."""
    T, J = confidence.shape
    human, confidence = np.zeros((T, J, 3)), confidence.copy()
    for t in np.flatnonzero((confidence > 0).any(axis=1)):
        depth = read_depth_frame(depth_dir / f"chunk_{t // chunk}" / f"frame_{t}.png")
        d = sample_depth(depth, xy[t, :, 0], xy[t, :, 1], window)
        valid = (confidence[t] > 0) & np.isfinite(d)
        human[t, valid] = backproject(xy[t, valid, 0], xy[t, valid, 1], d[valid], angle)
        confidence[t, ~valid] = 0.0
    if not np.any(confidence > 0):
        raise BimacsFormatError(depth_dir, "no detected body keypoint has a valid depth")
    return human, confidence


def load_recording(
    root: str | os.PathLike,
    recording: RecordingId | str | tuple,
    *,
    body: str = "2d",
    fps: float | None = None,
    depth_window: int = 5,
    cam_norm: CamNormTable | str | os.PathLike | None = None,
) -> Sequence:
    """Load one bimacs recording as a :class:`Sequence` with estimated contact.

    Args:
        root (str | PathLike): folder holding ``bimacs_derived_data/``,
            ``bimacs_rgbd_data_ground_truth/``, ``bimacs_rgbd_data_cam_norm.json`` and, for the
            frame rate and ``body="3d"``, ``bimacs_rgbd_data/`` (B.2).
        recording (RecordingId | str | tuple): e.g. ``"subject_1/task_3_k_pouring/take_0"`` or
            ``(1, 3, 0)``.
        body (str): ``"2d"`` (pixels; objects projected to pixels) or ``"3d"`` (mm, lifted).
        fps (float | None): frame rate used only when ``rgb/metadata.csv`` is absent; ``None``
            makes a missing metadata file an error (83 recordings run at 15 fps, not 30).
        depth_window (int): odd patch size over which the valid depths' median is taken.
        cam_norm (CamNormTable | PathLike | None): parsed or a path; default the file in ``root``.

    Returns:
        Sequence: ``human`` (T, 15, D), ``human_confidence`` (T, 15), ``objects`` (T, N, 1, D),
        ``table`` (T, D), ``actions`` (T, 2), ``contact`` (T, 2), ``contact_source="estimated"``.

    Raises:
        BimacsFormatError: naming the missing, truncated or malformed file (and line when known).
    """
    if body not in ("2d", "3d"):
        raise ValueError(f"body: expected '2d' or '3d', got {body!r}")
    root, rec = Path(root), RecordingId.parse(recording)
    if not isinstance(cam_norm, CamNormTable):
        cam_norm = read_cam_norm(cam_norm or root / CAM_NORM)
    camera = cam_norm.lookup(rec.subject, rec.task_number, rec.take)
    actions = read_ground_truth(root / GROUND_TRUTH / f"{rec.relpath}.json")  # (T, 2), -1 unknown
    T = actions.shape[0]
    derived, rgb = root / DERIVED / rec.relpath, root / RGBD / rec.relpath
    meta_file, chunk = rgb / "rgb" / "metadata.csv", 100
    if meta_file.exists() or fps is None or body == "3d":  # the file's rate wins over ``fps``
        metadata = read_rgb_metadata(meta_file)
        fps, chunk = metadata.fps, metadata.frames_per_chunk
    xy, confidence = read_body_pose(frame_files(derived / "body_pose", T))
    tracks = read_object_tracks(frame_files(derived / "3d_objects", T))

    contact = estimate_contact(tracks.hands, tracks.centroids, actions)
    main = np.unique(contact[contact >= 0])
    frozen = np.setdiff1d(np.arange(len(tracks.names)), main)
    objects = tracks.centroids.copy()
    objects[:, frozen] = tracks.first[frozen]  # never contacted: first detection throughout (B.8.6)
    centre = np.broadcast_to(camera.table_centre, (T, 3))
    if body == "3d":
        human, confidence = _lift_body(xy, confidence, rgb / "depth", chunk, camera.angle,
                                       depth_window)  # fmt: skip
    else:
        human = xy  # the reader already zeroes keypoints that were not found
        try:
            objects, centre = project(objects, camera.angle), project(centre, camera.angle)
        except ValueError:
            problem = "a box lies behind the camera"
            raise BimacsFormatError(derived / "3d_objects", problem) from None
    names = [tracks.names[i] for i in main], [tracks.names[i] for i in frozen]
    return Sequence(
        name=rec.relpath,
        times=np.arange(T) / float(fps),
        human=human,
        human_confidence=confidence,
        objects=objects[:, :, None, :],
        object_names=tracks.names,
        object_classes=tracks.classes,
        contact=contact,
        skeleton=Skeleton.bimacs(dims=3 if body == "3d" else 2),
        actions=np.array(("",) + BIMACS_ACTIONS)[actions + 1],
        object_extents=tracks.extents,
        table=centre,
        contact_source="estimated",
        meta={
            "dataset": "kit_rgbd", "subject": rec.subject, "task": rec.task, "take": rec.take,
            "fps": float(fps), "body": body, "units": "px" if body == "2d" else "mm",
            "camera_angle": camera.angle, "table_centre_mm": camera.table_centre.tolist(),
            "main_objects": names[0], "frozen_objects": names[1],
            "hand_detections": list(tracks.hand_detections),
            "usable_span": _usable_span(tracks.hands, camera.table_centre),
        },
    )  # fmt: skip


def load_hand_pose(
    root: str | os.PathLike, recording: RecordingId | str | tuple
) -> tuple[np.ndarray, np.ndarray]:
    """The 21 OpenPose keypoints of each hand, in numeric order (B.3), in pixels.

    Returns:
        tuple[np.ndarray, np.ndarray]: keypoints (T, 2, 21, 2), [left, right], 0 where not found,
        and confidences (T, 2, 21).
    """
    root, rec = Path(root), RecordingId.parse(recording)
    T = read_ground_truth(root / GROUND_TRUTH / f"{rec.relpath}.json").shape[0]
    xy, confidence = read_hand_pose(frame_files(root / DERIVED / rec.relpath / "hand_pose", T))
    return xy * (IMAGE_WIDTH, IMAGE_HEIGHT), confidence


# -- a dataset -----------------------------------------------------------------------------------
def load_dataset(
    root: str | os.PathLike,
    split: str = "all",
    takes: Iterable[int] | None = None,
    *,
    subjects: Iterable[int] | None = None,
    tasks: Iterable[int | str] | None = None,
    body: str = "2d",
    on_error: str = "raise",
    fps: float | None = None,
    depth_window: int = 5,
) -> LoadResult:
    """Load the bimacs recordings under ``root``: one per ``bimacs_derived_data/.../take_<k>/``.

    Args:
        root (str | PathLike): the dataset folder (see :func:`load_recording`).
        split (str): ``"train"``, ``"val"`` or ``"all"``: the takes of :data:`DEFAULT_TAKE_SPLITS`.
        takes (Iterable[int] | None): take numbers to load instead of the split's.
        subjects (Iterable[int] | None): subject numbers 1–6 (default all).
        tasks (Iterable[int | str] | None): task numbers 1–9 or folder names (default all).
        body (str): as in :func:`load_recording`; so are ``fps`` and ``depth_window``.
        on_error (str): ``"raise"`` stops at the first bad file; ``"skip"`` skips the recording
            that holds it, warns, and lists the file in :attr:`LoadResult.skipped`.

    Returns:
        LoadResult: the Sequences, sorted by subject, task and take, and the skipped files.

    Raises:
        BimacsFormatError: if ``root`` holds no recording (whatever ``on_error``), none matches the
            selection, or none loads.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error: expected 'raise' or 'skip', got {on_error!r}")
    if split not in DEFAULT_TAKE_SPLITS:
        raise ValueError(f"split: expected one of {sorted(DEFAULT_TAKE_SPLITS)}, got {split!r}")
    root = Path(root)
    found = []
    for folder in sorted((root / DERIVED).glob("subject_*/task_*/take_*")):
        if not folder.is_dir():
            continue
        try:
            found.append(RecordingId.parse(folder.relative_to(root / DERIVED).as_posix()))
        except ValueError as exc:
            raise BimacsFormatError(folder, f"not a recording folder ({exc})") from None
    if not found:
        expected = "subject_<s>/<task>/take_<k> folders"
        raise BimacsFormatError(root / DERIVED, f"no recordings; expected {expected}")
    keep_takes = set(DEFAULT_TAKE_SPLITS[split] if takes is None else takes)
    keep_tasks = None if tasks is None else {RecordingId(1, t, 0).task for t in tasks}
    keep_subjects = None if subjects is None else set(subjects)
    chosen = sorted(
        r for r in found if r.take in keep_takes
        and (keep_subjects is None or r.subject in keep_subjects)
        and (keep_tasks is None or r.task in keep_tasks)
    )  # fmt: skip
    if not chosen:
        raise BimacsFormatError(
            root / DERIVED, f"none of the {len(found)} recordings matches the selection (split "
            f"{split!r}, takes {takes}, subjects {subjects}, tasks {tasks})",
        )  # fmt: skip
    cam_norm = read_cam_norm(root / CAM_NORM)
    result = LoadResult()
    for rec in chosen:
        try:
            sequence = load_recording(root, rec, body=body, fps=fps, depth_window=depth_window,
                                      cam_norm=cam_norm)  # fmt: skip
        except BimacsFormatError as exc:
            if on_error == "raise":
                raise
            result.skipped.append((exc.path, f"{rec.relpath}: {exc.problem}"))
            warnings.warn(f"skipping {rec.relpath}: {exc}", stacklevel=2)
        else:
            result.sequences.append(sequence)
    if not result.sequences:
        raise BimacsFormatError(root, f"no recording could be loaded\n{result.summary()}")
    return result
