"""Kitchen objects: primitive meshes with realistic sizes, four markers each, and how hands grasp them.

Meshes use the axes of the KIT object models where ``data_formats.md`` A.6 gives their extents
(upright objects have y up, the cucumber's long axis is y in the "cut" model and z in the "peel"
one); tools lie along x with the handle at −x and y up. Every mesh is centred on its bounding-box
centre. The four markers of a class are drawn once on its surface, seeded by the class name and
chosen so that they are spread out and their six distances differ: no symmetry of the
object hides its pose.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import cache

import numpy as np

from ..sequence import ObjectMesh
from .geometry import Pose, rot_x, rot_z, unit
from .ik import grip_offsets, hand_frame, hand_frame_from_fingers

__all__ = ["ObjectModel", "object_model", "rest_pose", "rest_height", "grasp_pose", "VARIANTS"]

_UP = np.array([0.0, 0.0, 1.0])
_DOWN = -_UP


@dataclass(frozen=True)
class _Spec:
    cls: str  # KIT class name
    grasp: str  # "handle" (tool lying flat), "wrap" (side of an upright object), "top" (palm down)
    up: str  # mesh axis pointing up when the object rests on the table
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)  # long axis, handle -> head
    grip: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)  # before centring
    tip: tuple[float, float, float] = (0.0, 0.0, 0.0)  # functional point, before centring
    closure: float = 1.0  # how far the fingers close around it
    round: bool = True  # wrap grasps: round footprint (else a box)
    grip_height: float = 0.5  # wrap grasps: fraction of the height


_SPECS: dict[str, _Spec] = {
    "apple_juice": _Spec("apple_juice", "wrap", "y", tip=(0, 260, 0), closure=0.75, grip_height=0.4),
    "milk_small": _Spec("milk_small", "wrap", "y", tip=(0, 90, 20), closure=0.7, round=False),
    "cucumber_cut": _Spec("cucumber_attachment", "top", "z", (0, 1, 0), ((0, -85, 22),), closure=0.5),
    "cucumber_peel": _Spec("cucumber_attachment", "top", "y", (0, 0, 1), ((0, 22, -120),), closure=0.8),
    "cup_large": _Spec("cup_large", "wrap", "y", tip=(0, 130, 0), closure=0.75),
    "cup_small": _Spec("cup_small", "wrap", "y", tip=(0, 90, 0), closure=0.8),
    "cutting_board_small": _Spec("cutting_board_small", "wrap", "y", (0, 0, 1), closure=0.55,
                                 round=False),
    "draining_rack": _Spec("draining_rack", "wrap", "y", closure=0.5, round=False),
    "egg_whisk": _Spec("egg_whisk", "handle", "y", grip=((-85, 0, 0),), tip=(110, 0, 0)),
    "knife_black": _Spec("knife_black", "handle", "y", grip=((-92, 0, 0),), tip=(60, 0, 25)),
    "ladle": _Spec("ladle", "handle", "y", grip=((-110, 0, 0),), tip=(115, 0, 0)),
    "mixing_bowl_green": _Spec("mixing_bowl_green", "wrap", "y", tip=(0, 173, 0), closure=0.45,
                               grip_height=0.9),
    "mixing_bowl_small": _Spec("mixing_bowl_small", "wrap", "y", tip=(0, 200, 0), closure=0.5,
                               grip_height=0.85),
    "peeler": _Spec("peeler", "handle", "y", grip=((-40, 0, 0),), tip=(60, 0, 0)),
    "plate_dish": _Spec("plate_dish", "wrap", "y", tip=(0, 18, 0), closure=0.45),
    "rolling_pin": _Spec("rolling_pin", "top", "y", grip=((-180, 15, 0), (180, 15, 0)), closure=0.9),
    "salad_fork": _Spec("salad_fork", "handle", "y", grip=((-90, 0, 0),), tip=(110, 0, 0)),
    "salad_spoon": _Spec("salad_spoon", "handle", "y", grip=((-90, 0, 0),), tip=(110, 0, 0)),
    "sponge_small": _Spec("sponge_small", "top", "y", grip=((0, 17.5, 0),), tip=(0, -17.5, 0),
                          closure=0.6),
    "tablespoon": _Spec("tablespoon", "handle", "y", grip=((-60, 0, 0),), tip=(70, 0, 0)),
}  # fmt: skip

#: Mesh variants by name; several variants may share a KIT class (the two cucumber models).
VARIANTS: tuple[str, ...] = tuple(_SPECS)


def _build(variant: str):
    """The variant's trimesh, before centring (millimetres)."""
    import trimesh
    from trimesh.creation import box, capsule, cylinder, icosphere, revolve

    def upright(profile):  # revolve (radius, height) about z, then turn z into y
        m = revolve(np.asarray(profile, dtype=float), sections=24)
        m.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
        return m

    def bar(x0, x1, r):  # cylinder along x
        return cylinder(radius=r, segment=[[x0, 0, 0], [x1, 0, 0]], sections=12)

    def blob(centre, radii):
        m = icosphere(subdivisions=2)
        m.vertices = m.vertices * np.asarray(radii) + np.asarray(centre)
        return m

    def slab(centre, size):
        return box(extents=size, transform=trimesh.transformations.translation_matrix(centre))

    cat = trimesh.util.concatenate
    builders = {
        "apple_juice": lambda: upright([(0, 0), (40, 0), (40, 170), (14, 225), (14, 260), (0, 260)]),
        "milk_small": lambda: slab((0, 0, 0), (70, 180, 70)),
        "cucumber_cut": lambda: capsule(height=205, radius=22.5).apply_transform(
            trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])),
        "cucumber_peel": lambda: capsule(height=295, radius=22.5),
        "cup_large": lambda: upright([(0, 0), (36, 0), (43, 130), (40, 130), (33, 4), (0, 4)]),
        "cup_small": lambda: upright([(0, 0), (33, 0), (39.9, 90), (37, 90), (30, 4), (0, 4)]),
        "cutting_board_small": lambda: slab((0, 0, 0), (149.2, 17.9, 303.9)),
        "draining_rack": lambda: slab((0, 0, 0), (420, 140, 300)),
        "egg_whisk": lambda: cat([bar(-145, -25, 12), blob((60, 0, 0), (85, 32.5, 32.5))]),
        "knife_black": lambda: cat([slab((-92.5, 0, 0), (115, 22, 26)), slab((57.5, 0, 4), (185, 2, 42))]),
        "ladle": lambda: cat([slab((-45, 0, 0), (240, 8, 20)), blob((115, 0, 0), (40, 30, 40))]),
        "mixing_bowl_green": lambda: upright([(0, 0), (80, 0), (125, 90), (141.95, 173.2), (138, 173.2),
                                              (121, 92), (77, 4), (0, 4)]),
        "mixing_bowl_small": lambda: upright([(0, 0), (55, 0), (88, 110), (100, 200), (97, 200),
                                              (85, 112), (52, 4), (0, 4)]),
        "peeler": lambda: cat([slab((-35, 0, 0), (110, 15, 26)), slab((55, 0, 0), (70, 10, 60))]),
        "plate_dish": lambda: upright([(0, 0), (80, 0), (88, 8), (138, 18), (135, 18), (85, 11),
                                       (0, 11)]),
        "rolling_pin": lambda: cat([bar(-140, 140, 27.5), bar(-220, -140, 15), bar(140, 220, 15)]),
        "salad_fork": lambda: cat([slab((-50, 0, 0), (200, 10, 22)), slab((100, 0, 0), (100, 6, 60))]),
        "salad_spoon": lambda: cat([slab((-50, 0, 0), (200, 10, 22)), blob((100, 0, 0), (50, 12.5, 32.5))]),
        "sponge_small": lambda: slab((0, 0, 0), (95, 35, 65)),
        "tablespoon": lambda: cat([slab((-30, 0, 0), (140, 4, 12)), blob((70, 0, 0), (30, 6, 21))]),
    }  # fmt: skip
    return builders[variant]()


@dataclass(frozen=True)
class ObjectModel:
    """The geometry of one object variant, in its own frame centred on the bounding box (mm).

    Attributes:
        variant (str): mesh variant name; ``cls`` is its KIT class.
        cls (str): KIT class name.
        mesh (ObjectMesh): read-only vertices and faces.
        markers (np.ndarray): the 4 markers on the surface, (4, 3).
        extents (np.ndarray): bounding-box size, (3,).
        grip (np.ndarray): grip points, (G, 3); ``tip`` the functional point, (3,).
    """

    variant: str
    cls: str
    mesh: ObjectMesh
    markers: np.ndarray
    extents: np.ndarray
    grip: np.ndarray
    tip: np.ndarray
    spec: _Spec


@cache
def object_model(variant: str) -> ObjectModel:
    """The (cached) model of a variant from :data:`VARIANTS`."""
    if variant not in _SPECS:
        raise ValueError(f"variant: unknown object variant {variant!r}; expected one of {VARIANTS}")
    spec = _SPECS[variant]
    tm = _build(variant)
    lo, hi = tm.bounds
    centre = (lo + hi) / 2.0
    vertices = np.asarray(tm.vertices, dtype=np.float64) - centre
    faces = np.asarray(tm.faces, dtype=np.int64)
    markers = _place_markers(vertices, faces, zlib.crc32(variant.encode()))
    arrays = [vertices, faces, markers]
    for a in arrays:
        a.flags.writeable = False
    return ObjectModel(
        variant, spec.cls, ObjectMesh(vertices, faces), markers, hi - lo,
        np.asarray(spec.grip, dtype=np.float64) - centre, np.asarray(spec.tip, dtype=np.float64) - centre,
        spec,
    )  # fmt: skip


def _place_markers(vertices: np.ndarray, faces: np.ndarray, seed: int) -> np.ndarray:
    """Four well-spread surface points with distinct pairwise distances (area-weighted samples)."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]  # (F, 3, 3)
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    pick = rng.choice(len(faces), size=256, p=area / area.sum())
    u, v = rng.random((2, 256))
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    pts = tri[pick, 0] + u[:, None] * (tri[pick, 1] - tri[pick, 0]) + v[:, None] * (tri[pick, 2] - tri[pick, 0])
    # Among random quadruples, prefer spread-out markers whose six distances all differ, so the
    # marker set identifies the pose (as asymmetric MoCap marker layouts do).
    quads = np.stack([rng.choice(len(pts), 4, replace=False) for _ in range(400)])
    i, j = np.triu_indices(4, 1)
    d = np.linalg.norm(pts[quads][:, i] - pts[quads][:, j], axis=-1)  # (400, 6)
    d = np.sort(d, axis=1)
    score = d[:, 0] + 10.0 * np.diff(d, axis=1).min(1)
    return pts[quads[int(np.argmax(score))]].copy()


def rest_pose(model: ObjectModel, position: np.ndarray, yaw: float, flip: bool = False) -> Pose:
    """The object lying in its natural rest pose, turned by ``yaw`` about the vertical, centre at
    ``position`` (the caller puts the centre :func:`rest_height` above the support). ``flip``
    lays a y-up object on its other face (turned half a turn about its long x axis)."""
    base = rot_x(np.pi / 2 + (np.pi if flip else 0.0)) if model.spec.up == "y" else np.eye(3)
    return Pose(rot_z(np.array(yaw)) @ base, np.asarray(position, dtype=np.float64))


def rest_height(model: ObjectModel) -> float:
    """Height of the resting object's centre above its support, mm."""
    return float(model.extents[1 if model.spec.up == "y" else 2] / 2.0)


def grasp_pose(model: ObjectModel, pose: Pose, side: int, shoulder: np.ndarray, hand_length: float,
               grip_index: int = 0) -> Pose:  # fmt: skip
    """Where the wrist of ``side`` goes to grasp the object at ``pose``, as a hand pose.

    ``handle``: palm down on the handle, thumb towards the head. ``top``: palm down, fingers along
    the reach. ``wrap``: thumb up, palm facing inwards and a little forwards, on the side of the
    object that faces the hand.
    """
    spec = model.spec
    along, depth = grip_offsets(hand_length)
    if spec.grasp == "wrap":
        sigma = 2.0 * side - 1.0
        reach = pose.p - shoulder
        reach = unit(np.array([reach[0], reach[1], 0.0]))
        palm = unit(np.cos(0.5) * sigma * np.cross(_UP, reach) + np.sin(0.5) * reach)
        local_dir = pose.R.T @ -palm  # towards the grip point, in the object frame
        up_axis = 1 if spec.up == "y" else 2
        flat = [i for i in range(3) if i != up_axis]
        half = model.extents / 2.0
        if spec.round:
            t = half[flat[0]] / max(np.hypot(local_dir[flat[0]], local_dir[flat[1]]), 1e-9)
        else:
            t = min(half[i] / max(abs(local_dir[i]), 1e-9) for i in flat)
        local = t * local_dir
        local[up_axis] = (spec.grip_height - 0.5) * model.extents[up_axis]
        grip = pose.R @ local + pose.p
        R = hand_frame(palm, _UP, side)
    elif spec.grasp == "handle":
        grip = pose.R @ model.grip[grip_index] + pose.p
        R = hand_frame(_DOWN, pose.R @ np.asarray(spec.axis), side)
        depth += 10.0
    else:
        grip = pose.R @ model.grip[grip_index] + pose.p
        reach = grip - shoulder
        R = hand_frame_from_fingers(_DOWN, np.array([reach[0], reach[1], 0.0]))
    wrist = grip - along * R[:, 0] - depth * R[:, 2]
    return Pose(R, wrist)
