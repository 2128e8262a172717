"""Basis Point Sets: a fixed-length encoding of an object's shape for the refiner Φ.

The PEM's refiner sees each object through its BPS (eqs. 7 and 15): the distances from a fixed set
of basis points to the object's surface, computed once per mesh in the object's own frame
(``grabnet_bps.md`` §5). Objects without a mesh get the BPS of a box of their extents (or of
another primitive) instead.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    import trimesh

    from .data.sequence import ObjectMesh

__all__ = ["BasisPointSet"]

_ARRANGEMENTS = ("random", "grid")
_NORMALIZATIONS = ("metric", "unit")
_CELLS = ("dists", "deltas")
_PRIMITIVES = ("box", "cylinder", "ellipsoid")


class BasisPointSet:
    r"""A fixed basis of P points in a ball and the encodings of clouds and meshes against it.

    From Prokudin, Lassner and Romero, "Efficient Learning on Point Clouds with Basis Point Sets"
    (ICCV 2019). The basis points are drawn once, uniformly inside a 3-ball of radius r,

    .. math::
        b_k = r\,U_k^{1/3}\,\frac{g_k}{\lVert g_k \rVert}, \quad g_k \sim \mathcal{N}(0, I_3),
        \quad U_k \sim \mathcal{U}(0, 1),

    (or on a regular ``g × g × g`` grid over ``[-r, r]³``), and a cloud X is encoded by the distance
    from each basis point to its nearest neighbour in the normalised cloud,
    :math:`\mathrm{BPS}(X)_k = \min_{x \in X} \lVert x - b_k \rVert` (``cell="dists"``), or by the
    offset :math:`x^*_k - b_k` to that neighbour (``cell="deltas"``, whose norms are the dists).

    Normalisation: ``"metric"`` keeps the units of the points and centres the cloud on its
    bounding-box centre (as GrabNet does), so ``radius`` is in those units: the default 250 is
    0.25 m in millimetres, enough for KIT objects of up to ~30 cm across with some margin.
    ``"unit"`` subtracts the cloud's mean and divides by its largest norm, so the cloud fits the
    unit ball; it requires ``radius >= 1``.

    Meshes are encoded from ``num_samples`` points drawn on the surface (area-weighted, seeded)
    and the result is cached per (mesh content, ``num_samples``, ``seed``) in memory and, when
    ``cache_dir`` is given, on disk. Drawing the basis never touches NumPy's global random state.

    Args:
        num_points (int): P, the number of basis points (a cube g³ for ``"grid"``). Default 512.
        radius (float): r, the radius of the basis ball, in the units of the points. Default 250.
        seed (int): Seed of the basis (``numpy.random.default_rng``). Default 13.
        arrangement (str): ``"random"`` (uniform in the ball) or ``"grid"``. Default ``"random"``.
        normalize (str): ``"metric"`` or ``"unit"``. Default ``"metric"``.
        cache_dir (str | os.PathLike | None): Folder for mesh encodings shared across runs.

    Shape:
        - basis: (P, 3)
        - encode_points: (M, 3) → (P,) or (B, M, 3) → (B, P); with ``cell="deltas"`` (…, P, 3)
        - encode_mesh, encode_box, encode_primitive: (P,)

    Example:
        >>> bps = BasisPointSet(num_points=64, radius=250.0)
        >>> cloud = np.random.default_rng(0).uniform(-100, 100, size=(500, 3))
        >>> bps.encode_points(cloud).shape
        (64,)
        >>> bps.encode_box([300.0, 200.0, 50.0], num_samples=2000).shape
        (64,)
    """

    def __init__(
        self,
        num_points: int = 512,
        radius: float = 250.0,
        seed: int = 13,
        arrangement: Literal["random", "grid"] = "random",
        normalize: Literal["metric", "unit"] = "metric",
        cache_dir: str | os.PathLike | None = None,
    ) -> None:
        _check_int("num_points", num_points, 1)
        _check_int("seed", seed, 0)
        numeric = isinstance(radius, (int, float, np.number)) and not isinstance(radius, bool)
        if not (numeric and np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius: expected a finite number > 0, got {radius!r}")
        if arrangement not in _ARRANGEMENTS:
            raise ValueError(f"arrangement: expected one of {_ARRANGEMENTS}, got {arrangement!r}")
        if normalize not in _NORMALIZATIONS:
            raise ValueError(f"normalize: expected one of {_NORMALIZATIONS}, got {normalize!r}")
        if normalize == "unit" and radius < 1:
            raise ValueError(
                f"radius: normalize='unit' scales clouds into the unit ball, so the basis needs "
                f"radius >= 1; got {radius}"
            )
        self.radius = float(radius)
        self.seed = int(seed)
        self.arrangement = arrangement
        self.normalize = normalize
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        if arrangement == "random":
            basis = _ball_basis(int(num_points), self.radius, self.seed)
        else:
            basis = _grid_basis(int(num_points), self.radius)
        basis.setflags(write=False)
        self._basis = basis
        self._cache: dict[tuple[str, int, int], np.ndarray] = {}
        # Names on-disk entries after the basis itself, so different bases never share a file.
        digest = hashlib.sha256(basis.tobytes() + normalize.encode())
        self._fingerprint = digest.hexdigest()[:16]

    def __repr__(self) -> str:
        return (
            f"BasisPointSet(num_points={self.num_points}, radius={self.radius}, seed={self.seed}, "
            f"arrangement={self.arrangement!r}, normalize={self.normalize!r})"
        )

    @property
    def basis(self) -> np.ndarray:
        """The basis points b_k, read-only, (P, 3) float64."""
        return self._basis

    @property
    def num_points(self) -> int:
        """P, the length of an encoding."""
        return self._basis.shape[0]

    def clear_cache(self) -> None:
        """Forget the in-memory mesh encodings (files in ``cache_dir`` are kept)."""
        self._cache.clear()

    # -- point clouds ----------------------------------------------------------------------
    def encode_points(self, points: Any, cell: Literal["dists", "deltas"] = "dists") -> np.ndarray:
        """Encode one cloud or a batch of clouds of equal size.

        Args:
            points (array-like): (M, 3) or (B, M, 3) finite coordinates, M >= 1.
            cell (str): ``"dists"`` for distances, ``"deltas"`` for offsets to the neighbours.

        Returns:
            np.ndarray: float64, (P,) / (B, P) for dists, (P, 3) / (B, P, 3) for deltas.
        """
        if cell not in _CELLS:
            raise ValueError(f"cell: expected one of {_CELLS}, got {cell!r}")
        points = np.asarray(points, dtype=np.float64)
        if points.ndim not in (2, 3) or points.shape[-1] != 3:
            raise ValueError(f"points: expected shape (M, 3) or (B, M, 3), got {points.shape}")
        if points.shape[-2] == 0:
            raise ValueError(f"points: expected a non-empty cloud (M >= 1), got {points.shape}")
        if not np.all(np.isfinite(points)):
            bad = np.argwhere(~np.isfinite(points))[0].tolist()
            raise ValueError(f"points: expected finite coordinates, found NaN/inf at index {bad}")
        if points.ndim == 2:
            return self._encode_cloud(points, cell)
        width = (self.num_points,) if cell == "dists" else (self.num_points, 3)
        out = np.empty((points.shape[0], *width))
        for b, cloud in enumerate(points):
            out[b] = self._encode_cloud(cloud, cell)
        return out

    def _encode_cloud(self, cloud: np.ndarray, cell: str, centre: np.ndarray | None = None):
        from scipy.spatial import cKDTree

        if self.normalize == "metric":
            if centre is None:
                centre = (cloud.min(axis=0) + cloud.max(axis=0)) / 2.0
            cloud = cloud - centre
        else:
            cloud = cloud - cloud.mean(axis=0)
            scale = np.linalg.norm(cloud, axis=1).max()
            if scale > 0:  # a single repeated point stays at the origin instead of dividing by 0
                cloud = cloud / scale
        dists, nearest = cKDTree(cloud).query(self._basis, k=1)  # exact 1-NN, (P,), (P,)
        if cell == "dists":
            return dists
        return cloud[nearest] - self._basis  # (P, 3)

    # -- meshes ----------------------------------------------------------------------------
    def encode_mesh(
        self, mesh: ObjectMesh | trimesh.Trimesh, num_samples: int = 10000, seed: int = 0
    ) -> np.ndarray:
        """Encode a mesh by its surface, sampled with ``trimesh.sample.sample_surface``.

        In the metric mode the samples are centred on the mesh's bounding-box centre, i.e. the BPS
        lives in the object's own frame (``grabnet_bps.md`` §5.4). Results are cached.

        Args:
            mesh (ObjectMesh | trimesh.Trimesh): anything with ``vertices`` (V, 3) and ``faces``
                (F, 3), of non-zero area.
            num_samples (int): number of surface points. Default 10 000.
            seed (int): seed of the surface sampling. Default 0.

        Returns:
            np.ndarray: (P,) float64 distances.
        """
        vertices, faces = _mesh_arrays(mesh)
        _check_int("num_samples", num_samples, 1)
        _check_int("seed", seed, 0)
        digest = hashlib.sha256()
        for array in (vertices, faces):
            digest.update(repr(array.shape).encode())
            digest.update(array.tobytes())
        key = (digest.hexdigest(), int(num_samples), int(seed))
        encoding = self._cache.get(key)
        if encoding is None:
            encoding = self._load(key)
            if encoding is None:
                encoding = self._sample_and_encode(vertices, faces, int(num_samples), int(seed))
                self._store(key, encoding)
            encoding.setflags(write=False)
            self._cache[key] = encoding
        return encoding.copy()

    def encode_box(self, extents: Any, num_samples: int = 10000, seed: int = 0) -> np.ndarray:
        """The BPS of an axis-aligned box of the given (3,) sizes, for objects without a mesh."""
        return self.encode_primitive("box", extents, num_samples=num_samples, seed=seed)

    def encode_primitive(
        self, kind: str, extents: Any, num_samples: int = 10000, seed: int = 0
    ) -> np.ndarray:
        """The BPS of a primitive whose bounding box has the given (3,) sizes.

        Args:
            kind (str): ``"box"``, ``"cylinder"`` (axis along z) or ``"ellipsoid"``.
            extents (array-like): (3,) positive sizes along x, y, z, in the units of the basis.
            num_samples (int): number of surface points. Default 10 000.
            seed (int): seed of the surface sampling. Default 0.
        """
        import trimesh

        if kind not in _PRIMITIVES:
            raise ValueError(f"kind: expected one of {_PRIMITIVES}, got {kind!r}")
        extents = np.asarray(extents, dtype=np.float64)
        if extents.shape != (3,) or not np.all(np.isfinite(extents)) or np.any(extents <= 0):
            raise ValueError(f"extents: expected 3 finite sizes > 0, got {extents.tolist()}")
        if kind == "box":
            mesh = trimesh.creation.box(extents=extents)
        elif kind == "cylinder":  # unit radius, unit height: bounding box 2 × 2 × 1
            unit = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=64)
            mesh = trimesh.Trimesh(unit.vertices * (extents / [2.0, 2.0, 1.0]), unit.faces)
        else:  # unit sphere: bounding box 2 × 2 × 2
            unit = trimesh.creation.icosphere(subdivisions=3)
            mesh = trimesh.Trimesh(unit.vertices * (extents / 2.0), unit.faces)
        return self.encode_mesh(mesh, num_samples=num_samples, seed=seed)

    def _sample_and_encode(self, vertices, faces, num_samples: int, seed: int) -> np.ndarray:
        import trimesh

        mesh = trimesh.Trimesh(vertices, faces, process=False)
        if not mesh.area > 0:
            raise ValueError(f"mesh: expected a surface of non-zero area, got area {mesh.area}")
        samples, _ = trimesh.sample.sample_surface(mesh, num_samples, seed=seed)
        used = vertices[np.unique(faces)]
        centre = (used.min(axis=0) + used.max(axis=0)) / 2.0
        return self._encode_cloud(np.asarray(samples, dtype=np.float64), "dists", centre)

    # -- on-disk cache ---------------------------------------------------------------------
    def _path(self, key: tuple[str, int, int]) -> Path | None:
        digest, n, seed = key
        name = f"bps_{self._fingerprint}_{digest[:32]}_n{n}_s{seed}.npy"
        return None if self.cache_dir is None else self.cache_dir / name

    def _load(self, key: tuple[str, int, int]) -> np.ndarray | None:
        path = self._path(key)
        if path is None or not path.is_file():
            return None
        try:
            encoding = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError):
            return None  # an unreadable entry is recomputed and overwritten
        if encoding.shape != (self.num_points,) or not np.all(np.isfinite(encoding)):
            return None
        return encoding.astype(np.float64)

    def _store(self, key: tuple[str, int, int], encoding: np.ndarray) -> None:
        path = self._path(key)
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.save(fh, encoding)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def _check_int(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name}: expected an int >= {low}, got {value!r}")


def _ball_basis(num_points: int, radius: float, seed: int) -> np.ndarray:
    """P points uniform in the 3-ball: directions from normals, radii r·U^(1/3) (§5.1)."""
    rng = np.random.default_rng(seed)
    normals = rng.standard_normal((num_points, 3))
    uniforms = rng.random((num_points, 1))
    directions = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    return radius * np.cbrt(uniforms) * directions


def _grid_basis(num_points: int, radius: float) -> np.ndarray:
    """A g × g × g grid over [-r, r]³ with g³ = P."""
    size = round(num_points ** (1.0 / 3.0))
    if size**3 != num_points:
        raise ValueError(
            f"num_points: arrangement='grid' needs a perfect cube, got {num_points}; "
            f"nearest are {max(size - 1, 1) ** 3}, {size**3} and {(size + 1) ** 3}"
        )
    axis = np.linspace(-radius, radius, size)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1)  # (g, g, g, 3)
    return grid.reshape(-1, 3)


def _mesh_arrays(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validated (V, 3) float64 vertices and (F, 3) int64 faces of a mesh-like object."""
    if not (hasattr(mesh, "vertices") and hasattr(mesh, "faces")):
        raise ValueError(
            f"mesh: expected an ObjectMesh or trimesh.Trimesh, got {type(mesh).__name__}"
        )
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.all(np.isfinite(vertices)):
        raise ValueError(f"mesh.vertices: expected finite (V, 3) coordinates, got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"mesh.faces: expected (F, 3) integers, got {faces.dtype} {faces.shape}")
    if faces.size == 0 or faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise ValueError(
            f"mesh.faces: expected F >= 1 indices in [0, {vertices.shape[0] - 1}], got "
            f"{faces.shape[0]} faces" + (f" in {faces.min()}..{faces.max()}" if faces.size else "")
        )
    return vertices, np.ascontiguousarray(faces, dtype=np.int64)
