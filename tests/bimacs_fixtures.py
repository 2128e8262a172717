"""A tiny bimacs tree in the documented formats (``data_formats.md`` B.2–B.7), with its truth.

The scene is built in the tilt-normalised camera frame (mm): a person behind a table, three objects
(``cup_1`` held by the left hand from frame 4, ``bottle_0`` poured by the right hand on frames 3–7,
``bowl_2`` never touched) and both hand boxes. Body keypoints are the projections of known 3-D
joints, and the depth frames hold those joints' depths, so the loader's lifting can be checked
against the truth. Deliberate quirks: a decoy person, a frame with nobody, joints with confidence 0,
a joint without depth, an object missing for two frames, a class switch, extra BODY_25 labels.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from omm_pem.skeleton import BIMACS_JOINTS

__all__ = ["RecordingTruth", "RECORDINGS", "write_bimacs_tree", "write_depth_png", "to_pixels"]

FX = 640 / (2 * math.tan(math.radians(27)))
FY = 480 / (2 * math.tan(math.radians(22.5)))
T = 12

_JOINTS_3D = {  # person behind the table, facing the camera
    "Nose": (0, -150, -1650), "LEye": (-35, -115, -1660), "REye": (35, -115, -1660),
    "LEar": (-75, -135, -1700), "REar": (75, -135, -1700), "Neck": (0, -290, -1700),
    "LShoulder": (-190, -310, -1700), "RShoulder": (190, -310, -1700),
    "LElbow": (-260, -560, -1600), "RElbow": (260, -560, -1600), "MidHip": (0, -1000, -1720),
    "LHip": (-110, -1000, -1720), "RHip": (110, -1000, -1720),
}  # fmt: skip


@dataclass
class RecordingTruth:
    """What the loader should find in one recording."""

    relpath: str
    subject: int
    task: int
    take: int
    fps: float
    chunk: int
    angle: float
    table_centre: np.ndarray
    joints: np.ndarray = field(repr=False)  # (T, 15, 3) true positions, mm
    pixels: np.ndarray = field(repr=False)  # (T, 15, 2) selected person, 0 where not found
    confidence: np.ndarray = field(repr=False)  # (T, 15) selected person
    has_depth: np.ndarray = field(repr=False)  # (T, 15) bool: valid depth written
    objects: dict[str, np.ndarray] = field(repr=False)  # name -> (T, 3) true centroid
    detected: dict[str, np.ndarray] = field(repr=False)  # name -> (T,) bool
    hands: np.ndarray = field(repr=False)  # (T, 2, 3) hand-box centroids
    ground_truth: dict = field(repr=False)


RECORDINGS = (  # relpath, subject, task, take, fps, frames per chunk, angle (key 50 / key 540)
    ("subject_1/task_3_k_pouring/take_0", 1, 3, 0, 30.0, 100, 19.0),
    ("subject_2/task_1_k_cooking/take_7", 2, 1, 7, 15.0, 5, 15.0),
)
CAM_NORM = {
    "key_indices": [0, 50, 540],
    "map": {
        "50": {"angle": 19, "offset_rl": 60, "offset_h": -810, "offset_d": -1300},
        "540": {"angle": 15, "offset_rl": 40, "offset_h": -790, "offset_d": -1280},
    },
}


def to_pixels(points: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Independent projection: rotate by +angle about X, pinhole; returns (u, v) and depth."""
    a = math.radians(angle)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    yc, zc = math.cos(a) * y - math.sin(a) * z, math.sin(a) * y + math.cos(a) * z
    depth = -zc
    return np.stack([320 + FX * x / depth, 240 - FY * yc / depth], axis=-1), depth


def write_depth_png(path: Path, depth: np.ndarray) -> None:
    """24-bit depth packed as R + 256·G + 65536·B (B.6)."""
    from PIL import Image

    d = depth.astype(np.int64)
    rgb = np.stack([d & 255, (d >> 8) & 255, (d >> 16) & 255], axis=-1).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb, mode="RGB").save(path)


def _box(centroid: np.ndarray, size: tuple[float, float, float]) -> dict:
    lo, hi = centroid - np.asarray(size) / 2, centroid + np.asarray(size) / 2
    keys = ("x0", "y0", "z0", "x1", "y1", "z1")
    return {k: float(v) for k, v in zip(keys, [*lo, *hi], strict=True)}


def _scene(rng: np.random.Generator, table: np.ndarray):
    t = np.arange(T)[:, None]
    cup = table + np.array([-60, 110, 0]) + np.array([10.0, 0, 0]) * np.maximum(t - 4, 0)
    bottle = table + np.array([140, 160, 50]) + np.array([0, 5.0, 0]) * np.maximum(t - 3, 0)
    bowl = table + np.array([-310, 50, -50]) + rng.normal(0, 3, (T, 3))
    left = cup + [0, 60, 0]
    right = np.where((t >= 3) & (t <= 7), bottle + [0, 120, 0], table + [350, 250, 100])
    left[:2, 2] = right[:2, 2] = table[2] - 600  # walk-in: hands far behind the table
    return {"bottle_0": bottle, "bowl_2": bowl, "cup_1": cup}, np.stack([left, right], axis=1)


def _write(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data), encoding="utf-8")


def _write_recording(root: Path, spec, seed: int, depth: bool) -> RecordingTruth:
    relpath, subject, task, take, fps, chunk, angle = spec
    rng = np.random.default_rng(seed)
    entry = CAM_NORM["map"]["50" if subject == 1 else "540"]
    table = np.array([entry["offset_rl"], entry["offset_h"], entry["offset_d"]], dtype=float)
    objects, hands = _scene(rng, table)
    derived = root / "bimacs_derived_data" / relpath

    joints = np.zeros((T, 15, 3))
    for j, name in enumerate(BIMACS_JOINTS):
        if name in _JOINTS_3D:
            joints[:, j] = np.asarray(_JOINTS_3D[name], float) + np.arange(T)[:, None] * [3, 0, 0]
    joints[:, BIMACS_JOINTS.index("LWrist")] = hands[:, 0]
    joints[:, BIMACS_JOINTS.index("RWrist")] = hands[:, 1]
    pixels, d = to_pixels(joints, angle)
    confidence = rng.uniform(0.3, 1.0, (T, 15)).round(3)
    confidence[:, BIMACS_JOINTS.index("LEar")] = 0.0
    confidence[5, BIMACS_JOINTS.index("RWrist")] = 0.0
    confidence[8] = 0.0  # nobody detected
    has_depth = confidence > 0
    has_depth[6, BIMACS_JOINTS.index("RElbow")] = False

    for t in range(T):
        person = {n: {"x": 0.0, "y": 0.0, "confidence": 0.0, "label": n, "dominantColor": [0, 0, 0]}
                  for n in ("RBigToe", "LHeel")}  # fmt: skip
        for j, name in enumerate(BIMACS_JOINTS):
            found = confidence[t, j] > 0
            x, y = pixels[t, j] if found else ((12.5, 7.0) if name == "RWrist" else (0.0, 0.0))
            person[name] = {"x": float(x), "y": float(y), "confidence": float(confidence[t, j]),
                            "label": name, "dominantColor": [10, 20, 30]}  # fmt: skip
        decoy = {n: {"x": float(rng.uniform(0, 640)), "y": float(rng.uniform(0, 480)),
                     "confidence": 0.1} for n in BIMACS_JOINTS}  # fmt: skip
        people = {8: [], 7: [decoy, person], 2: [person, decoy]}.get(t, [person])
        _write(derived / "body_pose" / f"frame_{t}.json", people)

        def hand(offset: float, conf: float) -> dict:
            return {f"{h}Hand_{k}": {"x": base + k / 1000 + offset, "y": 0.5, "confidence": conf}
                    for h, base in (("L", 0.4), ("R", 0.6)) for k in range(21)}  # fmt: skip

        _write(derived / "hand_pose" / f"frame_{t}.json", [hand(0.1, 0.2), hand(0.0, 0.7)])

        boxes = []
        for name, centre in objects.items():
            if name == "bottle_0" and t in (6, 7) or name == "bowl_2" and t < 2:
                continue
            cls = name.split("_")[0] if not (name == "cup_1" and t == 9) else "bowl"
            boxes.append({"class_name": cls, "class_index": 11, "instance_name": name,
                          "certainty": 0.8, "bounding_box": _box(centre[t], (80, 100, 80)),
                          "past_bounding_box": _box(centre[max(t - 10, 0)], (80, 100, 80)),
                          "colour": [1, 2, 3]})  # fmt: skip
        for side, name in enumerate(("LeftHand_0", "RightHand_1")):
            if not (side == 1 and t == 9):
                boxes.append({"class_name": name[:-2], "class_index": 14 + side,
                              "instance_name": name, "certainty": 0.9,
                              "bounding_box": _box(hands[t, side], (90, 60, 90))})  # fmt: skip
        _write(derived / "3d_objects" / f"frame_{t}.json", boxes)

        if depth:
            image = np.zeros((480, 640), dtype=np.int64)
            cols, rows = np.rint(pixels[t]).astype(int).T
            for j in np.flatnonzero(has_depth[t]):
                image[rows[j] - 2 : rows[j] + 3, cols[j] - 2 : cols[j] + 3] = round(d[t, j])
            j = BIMACS_JOINTS.index("RElbow")
            if t == 6:
                image[rows[j], cols[j]] = 200  # closer than the 300 mm minimum: not a depth
            write_depth_png(root / "bimacs_rgbd_data" / relpath / "depth" / f"chunk_{t // chunk}"
                            / f"frame_{t}.png", image)  # fmt: skip
    valid = has_depth & (confidence > 0)
    cols, rows = np.rint(pixels).astype(int).transpose(2, 0, 1)
    for t in range(T):  # patches of different joints must not overlap
        c, r = cols[t, valid[t]], rows[t, valid[t]]
        gap = np.maximum(abs(c[:, None] - c[None]), abs(r[:, None] - r[None])) + 99 * np.eye(c.size)
        assert gap.min(initial=99) > 4, f"fixture: depth patches overlap at frame {t}"

    rgb = root / "bimacs_rgbd_data" / relpath / "rgb" / "metadata.csv"
    rgb.parent.mkdir(parents=True, exist_ok=True)
    rows = [("fps", "float", fps), ("framesPerChunk", "int", chunk), ("frameCount", "int", T),
            ("frameWidth", "int", 640), ("frameHeight", "int", 480),
            ("extension", "string", ".png")]
    rgb.write_text("name,type,value\n" + "".join(f"{n},{k},{v}\n" for n, k, v in rows))
    ground_truth = {"right_hand": [0, 1, 3, 6, 8, None, T - 1], "left_hand": [0, 0, 4, 5, T - 1]}
    _write(root / "bimacs_rgbd_data_ground_truth" / f"{relpath}.json", ground_truth)
    detected = {n: np.ones(T, bool) for n in objects}
    detected["bottle_0"][[6, 7]] = False
    detected["bowl_2"][:2] = False
    return RecordingTruth(
        relpath, subject, task, take, fps, chunk, angle, table, joints,
        np.where(confidence[..., None] > 0, pixels, 0.0), confidence, valid, objects, detected,
        hands, ground_truth,
    )  # fmt: skip


def write_bimacs_tree(root: Path, *, depth: bool = True, recordings=RECORDINGS) -> dict:
    """Write the tree under ``root``; returns {relpath: RecordingTruth}."""
    root = Path(root)
    _write(root / "bimacs_rgbd_data_cam_norm.json", CAM_NORM)
    return {spec[0]: _write_recording(root, spec, i, depth) for i, spec in enumerate(recordings)}
