"""Camera geometry of the KIT Bimanual Actions (bimacs) recordings.

The intrinsics, the depth encoding, the back-projection into the tilt-normalised camera frame and
the camera-normalisation table, as documented in ``data_formats.md`` B.6 and B.7 (Dreher's
point-cloud code): a PrimeSense Carmine with a 54° × 45° field of view at 640 × 480 pixels, depth in
millimetres packed into the three colour channels of a PNG, x right, y up, z towards the viewer.
The file readers here raise :class:`BimacsFormatError`, which names the file (and line when known).
"""

from __future__ import annotations

import bisect
import csv
import itertools
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "BimacsFormatError", "read_json", "IMAGE_WIDTH", "IMAGE_HEIGHT", "FX", "FY", "CX", "CY",
    "MIN_DEPTH_MM", "decode_depth", "read_depth_frame", "sample_depth", "tilt_rotation",
    "backproject", "project", "RgbMetadata", "read_rgb_metadata", "CameraNorm", "CamNormTable",
    "read_cam_norm", "recording_index",
]  # fmt: skip

IMAGE_WIDTH, IMAGE_HEIGHT = 640, 480
#: Focal lengths from the 54° × 45° field of view (B.6): 628.0353617616482 and 579.4112549695428.
FX = IMAGE_WIDTH / (2.0 * math.tan(math.radians(27.0)))
FY = IMAGE_HEIGHT / (2.0 * math.tan(math.radians(22.5)))
CX, CY = IMAGE_WIDTH / 2.0, IMAGE_HEIGHT / 2.0
#: Depths below this (and the holes, stored as 0) are not measurements.
MIN_DEPTH_MM = 300


class BimacsFormatError(ValueError):
    """A bimacs file that is missing, truncated or not in the documented format.

    Attributes:
        path (str): the offending file or folder.
        line (int | None): 1-based line of the problem, where known.
    """

    def __init__(self, path: str | os.PathLike, problem: str, line: int | None = None) -> None:
        self.path, self.line, self.problem = str(path), line, problem
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {problem}")


def _reject_constant(name: str) -> Any:
    raise _NonFinite(name)


class _NonFinite(Exception):
    pass


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file strictly: ``NaN`` and ``Infinity`` (which Python would accept) are errors.

    Raises:
        BimacsFormatError: naming the file and, for syntax errors, the line and column.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BimacsFormatError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BimacsFormatError(path, f"cannot be read as UTF-8 text ({exc})") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        what = "empty file" if not text.strip() else f"malformed or truncated JSON ({exc.msg})"
        raise BimacsFormatError(path, f"{what} at column {exc.colno}", exc.lineno) from None
    except _NonFinite as exc:
        match = re.search(rf"(?<![\w\"]){re.escape(str(exc))}(?![\w\"])", text)
        line = text.count("\n", 0, match.start()) + 1 if match else None
        problem = f"non-finite number {exc}; expected finite values"
        raise BimacsFormatError(path, problem, line) from None


# -- depth ---------------------------------------------------------------------------------------
def decode_depth(rgb: np.ndarray) -> np.ndarray:
    """Depth in mm from a 24-bit packed frame: d = R + 256·G + 65536·B (B.6).

    Shape:
        rgb (H, W, 3) uint8 -> (H, W) int64.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb: expected an (H, W, 3) array, got shape {rgb.shape}")
    rgb = rgb.astype(np.int64)
    return rgb[..., 0] + 256 * rgb[..., 1] + 65536 * rgb[..., 2]


def read_depth_frame(path: str | os.PathLike) -> np.ndarray:
    """Read and decode ``depth/chunk_<c>/frame_<i>.png`` (an RGB PNG, 640 × 480), mm (H, W)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            mode, size = image.mode, image.size
            pixels = np.asarray(image.convert("RGB")) if mode in ("RGB", "RGBA") else None
    except FileNotFoundError:
        raise BimacsFormatError(path, "depth frame not found") from None
    except (OSError, UnidentifiedImageError) as exc:
        raise BimacsFormatError(path, f"not a readable PNG depth frame ({exc})") from None
    if pixels is None:
        raise BimacsFormatError(path, f"depth frame has mode {mode!r}; expected 24-bit 'RGB'")
    if size != (IMAGE_WIDTH, IMAGE_HEIGHT):
        raise BimacsFormatError(path, f"depth frame is {size[0]}×{size[1]}; expected 640×480")
    return decode_depth(pixels)


def sample_depth(depth: np.ndarray, u: np.ndarray, v: np.ndarray, window: int = 5) -> np.ndarray:
    """Depth at pixels (u, v): the median of the valid depths in a ``window`` × ``window`` patch.

    Depth has holes (0) and values below :data:`MIN_DEPTH_MM`; they are not measurements (B.6).

    Args:
        depth (np.ndarray): decoded frame in mm, (H, W).
        u (np.ndarray): column coordinates in pixels, (M,).
        v (np.ndarray): row coordinates in pixels, (M,).
        window (int): odd patch size.

    Returns:
        np.ndarray: (M,) float depth in mm, NaN where the patch holds no valid depth or (u, v) lies
        outside the image.
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window: expected an odd size >= 1, got {window}")
    H, W = depth.shape
    h = window // 2
    col = np.rint(np.asarray(u, dtype=np.float64)).astype(np.int64)
    row = np.rint(np.asarray(v, dtype=np.float64)).astype(np.int64)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    offsets = np.arange(-h, h + 1)
    rows = np.clip(row[:, None, None] + offsets[None, :, None], 0, H - 1)  # (M, w, 1)
    cols = np.clip(col[:, None, None] + offsets[None, None, :], 0, W - 1)  # (M, 1, w)
    in_patch = (
        (row[:, None, None] + offsets[None, :, None] == rows)
        & (col[:, None, None] + offsets[None, None, :] == cols)
    )  # clipped indices repeat border pixels; exclude them
    patch = depth[rows, cols].astype(np.float64)  # (M, w, w)
    patch[(patch < MIN_DEPTH_MM) | ~in_patch] = np.nan
    patch = patch.reshape(patch.shape[0], -1)
    out = np.full(patch.shape[0], np.nan)
    ok = inside & np.isfinite(patch).any(axis=1)
    if ok.any():
        out[ok] = np.nanmedian(patch[ok], axis=1)
    return out


# -- back-projection -----------------------------------------------------------------------------
def tilt_rotation(angle_deg: float) -> np.ndarray:
    """Rotation by ``angle_deg`` degrees about the camera's X axis (right-handed), (3, 3)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def backproject(u: np.ndarray, v: np.ndarray, depth: np.ndarray, angle_deg: float) -> np.ndarray:
    """Pixels with depth to 3-D points in the tilt-normalised camera frame (B.6).

    X = (u − cx)·d / fx, Y = −(v − cy)·d / fy, Z = −d, then a rotation by −angle about X.

    Shape:
        u, v, depth (M,) -> (M, 3) mm.
    """
    u, v, d = (np.asarray(a, dtype=np.float64) for a in (u, v, depth))
    camera = np.stack([(u - CX) * d / FX, -(v - CY) * d / FY, -d], axis=-1)
    return camera @ tilt_rotation(-angle_deg).T


def project(points: np.ndarray, angle_deg: float) -> np.ndarray:
    """Tilt-normalised 3-D points back to pixels: rotate by +angle, then the pinhole (B.6).

    Shape:
        points (..., 3) mm -> (..., 2) pixels (u, v).
    """
    camera = np.asarray(points, dtype=np.float64) @ tilt_rotation(angle_deg).T
    depth = -camera[..., 2]
    if np.any(depth <= 0):
        raise ValueError("points: expected points in front of the camera (z < 0 after the tilt)")
    return np.stack([CX + FX * camera[..., 0] / depth, CY - FY * camera[..., 1] / depth], axis=-1)


# -- rgb/metadata.csv ----------------------------------------------------------------------------
@dataclass(frozen=True)
class RgbMetadata:
    """A recording's ``rgb/metadata.csv``: frame rate, frames per chunk, frame count and size."""

    fps: float
    frames_per_chunk: int = 100
    frame_count: int | None = None
    width: int = IMAGE_WIDTH
    height: int = IMAGE_HEIGHT


_METADATA_FIELDS = {"fps": ("fps", float), "framesPerChunk": ("frames_per_chunk", int),
                    "frameCount": ("frame_count", int), "frameWidth": ("width", int),
                    "frameHeight": ("height", int)}  # fmt: skip


def read_rgb_metadata(path: str | os.PathLike) -> RgbMetadata:
    """Parse ``rgb/metadata.csv`` (rows ``name,type,value``; B.2). ``fps`` is required."""
    values: dict[str, Any] = {}
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise BimacsFormatError(path, "file not found (it holds the frame rate)") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise BimacsFormatError(path, f"cannot be read as CSV ({exc})") from None
    for line, row in enumerate(rows, start=1):
        if not row or row == ["name", "type", "value"]:
            continue
        if len(row) != 3:
            raise BimacsFormatError(path, f"expected 3 columns name,type,value, got {row}", line)
        name, _, value = (cell.strip() for cell in row)
        if name in _METADATA_FIELDS:
            key, kind = _METADATA_FIELDS[name]
            try:
                values[key] = kind(float(value)) if kind is int else kind(value)
            except ValueError:
                problem = f"{name}: expected a number, got {value!r}"
                raise BimacsFormatError(path, problem, line) from None
    if "fps" not in values:
        raise BimacsFormatError(path, "no 'fps' row; expected name,type,value rows including fps")
    fps, chunk = values["fps"], values.get("frames_per_chunk", 1)
    if not (math.isfinite(fps) and fps > 0) or chunk < 1:
        raise BimacsFormatError(path, f"expected positive fps and framesPerChunk, got {values}")
    return RgbMetadata(**values)


# -- camera normalisation ------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraNorm:
    """One recording's camera normalisation (B.7).

    Attributes:
        angle (float): camera tilt in degrees, undone by a rotation of −angle about X.
        table_centre (np.ndarray): (offset_rl, offset_h, offset_d), the table centre in the
            tilt-normalised frame, mm, (3,).
    """

    angle: float
    table_centre: np.ndarray


def recording_index(subject: int, task: int, take: int) -> int:
    """n = 90·(s − 1) + 10·(t − 1) + k, Dreher's replay order subject → task → take (B.7)."""
    if not (1 <= subject <= 6 and 1 <= task <= 9 and 0 <= take <= 9):
        raise ValueError(
            f"subject, task, take: expected 1–6, 1–9, 0–9, got {subject}, {task}, {take}"
        )
    return 90 * (subject - 1) + 10 * (task - 1) + take


@dataclass(frozen=True)
class CamNormTable:
    """The parsed ``bimacs_rgbd_data_cam_norm.json``."""

    path: str
    key_indices: tuple[int, ...]
    entries: dict[int, CameraNorm]

    def lookup(self, subject: int, task: int, take: int) -> CameraNorm:
        """The entry of the smallest key greater than the recording's index n (B.7)."""
        n = recording_index(subject, task, take)
        i = bisect.bisect_right(self.key_indices, n)
        if i == len(self.key_indices):
            raise BimacsFormatError(self.path, f"no key_indices entry above recording index {n}")
        key = self.key_indices[i]
        if key not in self.entries:
            problem = f"map has no entry {str(key)!r} (recording index {n})"
            raise BimacsFormatError(self.path, problem)
        return self.entries[key]


def read_cam_norm(path: str | os.PathLike) -> CamNormTable:
    """Parse ``{"key_indices": [...], "map": {"<key>": {angle, offset_rl, offset_h, offset_d}}}``.

    Raises:
        BimacsFormatError: naming the file, for bad JSON or entries that are not finite numbers.
    """
    data = read_json(path)
    keys = data.get("key_indices") if isinstance(data, dict) else None
    table = data.get("map") if isinstance(data, dict) else None
    if not isinstance(keys, list) or not isinstance(table, dict):
        problem = "expected an object with 'key_indices' (list) and 'map' (object)"
        raise BimacsFormatError(path, problem)
    integers = bool(keys) and all(type(k) is int for k in keys)
    if not integers or any(a >= b for a, b in itertools.pairwise(keys)):
        problem = f"key_indices: expected a non-empty increasing list of integers, got {keys[:8]}"
        raise BimacsFormatError(path, problem)
    entries: dict[int, CameraNorm] = {}
    for name, entry in table.items():
        fields = ("angle", "offset_rl", "offset_h", "offset_d")
        numbers = [entry.get(f) if isinstance(entry, dict) else None for f in fields]
        if not name.isdigit() or not all(_is_number(x) for x in numbers):
            problem = f"map[{name!r}]: expected finite numbers {fields}, got {entry}"
            raise BimacsFormatError(path, problem)
        entries[int(name)] = CameraNorm(float(numbers[0]), np.array(numbers[1:], dtype=np.float64))
    return CamNormTable(str(path), tuple(keys), entries)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
