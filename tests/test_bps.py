"""BasisPointSet: basis, exact nearest neighbours, invariances, mesh cache, box fallback, errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from omm_pem import BasisPointSet
from omm_pem.data import ObjectMesh

FAST = settings(max_examples=15, deadline=None, derandomize=True)


def brute_force(bps: BasisPointSet, cloud: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Distances from every basis point to its nearest cloud point, by full pairwise distances."""
    diff = bps.basis[:, None, :] - (cloud - centre)[None, :, :]  # (P, M, 3)
    return np.sqrt((diff**2).sum(-1)).min(axis=1)


def box_surface_distance(points: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """Exact distance from points to the surface of a centred axis-aligned box."""
    q = np.abs(points) - extents / 2.0
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = -q.max(axis=1)
    return np.where(q.max(axis=1) > 0, outside, inside)


# -- the basis -------------------------------------------------------------------------------
def test_basis_lies_in_the_ball_and_fills_it_uniformly():
    bps = BasisPointSet(num_points=4096, radius=250.0, seed=3)
    norms = np.linalg.norm(bps.basis, axis=1)
    assert bps.basis.shape == (4096, 3) and bps.num_points == 4096
    assert norms.max() <= 250.0
    # uniform in volume: P(|b| < r/2) = 1/8, not 1/2 as radii drawn uniformly would give
    assert abs(np.mean(norms < 125.0) - 0.125) < 0.03
    assert abs(np.mean(bps.basis, axis=0)).max() < 10.0


def test_basis_is_deterministic_per_seed_and_leaves_global_rng_alone():
    np.random.seed(123)
    state = np.random.get_state()
    a, b = BasisPointSet(seed=5), BasisPointSet(seed=5)
    after = np.random.get_state()
    assert state[0] == after[0] and np.array_equal(state[1], after[1]) and state[2:] == after[2:]
    np.testing.assert_array_equal(a.basis, b.basis)
    assert not np.allclose(a.basis, BasisPointSet(seed=6).basis)
    with pytest.raises(ValueError):
        a.basis[0, 0] = 1.0  # read-only: the basis is shared by every encoding


def test_grid_basis_covers_the_cube():
    bps = BasisPointSet(num_points=27, radius=2.0, arrangement="grid", normalize="unit")
    assert bps.basis.shape == (27, 3)
    assert set(np.unique(bps.basis).tolist()) == {-2.0, 0.0, 2.0}
    assert len({tuple(p) for p in bps.basis}) == 27


# -- point clouds ----------------------------------------------------------------------------
@FAST
@given(seed=st.integers(0, 2**16), size=st.integers(1, 60), data=st.data())
def test_invariant_to_point_order(seed, size, data):
    cloud = np.random.default_rng(seed).uniform(-200, 200, size=(size, 3))
    order = np.array(data.draw(st.permutations(range(size))))
    metric = BasisPointSet(num_points=64, seed=1)
    np.testing.assert_array_equal(metric.encode_points(cloud[order]), metric.encode_points(cloud))
    unit = BasisPointSet(num_points=64, radius=1.5, normalize="unit")
    np.testing.assert_allclose(
        unit.encode_points(cloud[order]), unit.encode_points(cloud), rtol=1e-12, atol=1e-12
    )


@FAST
@given(seed=st.integers(0, 2**16), size=st.integers(1, 80))
def test_equals_brute_force_nearest_neighbours(seed, size):
    rng = np.random.default_rng(seed)
    cloud = rng.normal(scale=rng.uniform(1, 300), size=(size, 3)) + rng.uniform(-50, 50, size=3)
    bps = BasisPointSet(num_points=100, seed=seed)
    centre = (cloud.min(0) + cloud.max(0)) / 2
    expected = brute_force(bps, cloud, centre)
    np.testing.assert_allclose(bps.encode_points(cloud), expected, rtol=1e-12, atol=1e-9)
    deltas = bps.encode_points(cloud, cell="deltas")
    assert deltas.shape == (100, 3)
    np.testing.assert_allclose(np.linalg.norm(deltas, axis=1), expected, rtol=1e-12, atol=1e-9)
    # each delta ends on a point of the (centred) cloud
    ends = bps.basis + deltas
    gaps = np.linalg.norm(ends[:, None] - (cloud - centre)[None], axis=-1).min(axis=1)
    assert gaps.max() < 1e-9


def test_batch_equals_one_by_one():
    clouds = np.random.default_rng(0).uniform(-100, 100, size=(4, 30, 3))
    bps = BasisPointSet(num_points=32)
    batch = bps.encode_points(clouds)
    assert batch.shape == (4, 32)
    for b in range(4):
        np.testing.assert_array_equal(batch[b], bps.encode_points(clouds[b]))
    assert bps.encode_points(clouds, cell="deltas").shape == (4, 32, 3)
    assert bps.encode_points(np.zeros((0, 5, 3))).shape == (0, 32)


def test_seeds_give_different_encodings_and_the_same_seed_the_same():
    cloud = np.random.default_rng(1).uniform(-100, 100, size=(200, 3))
    a = BasisPointSet(num_points=64, seed=0).encode_points(cloud)
    np.testing.assert_array_equal(a, BasisPointSet(num_points=64, seed=0).encode_points(cloud))
    assert not np.allclose(a, BasisPointSet(num_points=64, seed=1).encode_points(cloud))


def test_metric_is_translation_invariant_and_unit_is_scale_invariant():
    cloud = np.random.default_rng(2).normal(scale=80.0, size=(300, 3))
    shift = np.array([1000.0, -400.0, 30.0])
    metric = BasisPointSet(num_points=128)
    np.testing.assert_allclose(metric.encode_points(cloud + shift), metric.encode_points(cloud))
    assert not np.allclose(metric.encode_points(3 * cloud), metric.encode_points(cloud))
    unit = BasisPointSet(num_points=128, radius=1.5, normalize="unit")
    reference = unit.encode_points(cloud)
    for scale in (1e-3, 0.5, 7.0, 1e4):
        np.testing.assert_allclose(unit.encode_points(scale * cloud + shift), reference, atol=1e-9)
    single = unit.encode_points(np.full((3, 3), 5.0))  # one repeated point: no division by zero
    np.testing.assert_allclose(single, np.linalg.norm(unit.basis, axis=1))


# -- meshes ----------------------------------------------------------------------------------
def test_mesh_encoding_is_deterministic_and_cached(monkeypatch):
    calls = []
    real = trimesh.sample.sample_surface

    def spy(*args, **kwargs):
        calls.append(kwargs.get("seed"))
        return real(*args, **kwargs)

    monkeypatch.setattr(trimesh.sample, "sample_surface", spy)
    box = trimesh.creation.box(extents=(120.0, 80.0, 40.0))
    mesh = ObjectMesh(np.array(box.vertices), np.array(box.faces))
    bps = BasisPointSet(num_points=64)
    first = bps.encode_mesh(mesh, num_samples=2000, seed=4)
    again = bps.encode_mesh(box, num_samples=2000, seed=4)  # same content, given as a Trimesh
    assert calls == [4]
    np.testing.assert_array_equal(first, again)
    first[:] = -1.0  # callers get copies: the cache cannot be corrupted from outside
    assert (bps.encode_mesh(mesh, num_samples=2000, seed=4) >= 0).all()
    fresh = BasisPointSet(num_points=64).encode_mesh(mesh, num_samples=2000, seed=4)
    np.testing.assert_array_equal(fresh, again)  # deterministic across instances
    other = bps.encode_mesh(mesh, num_samples=2000, seed=5)
    assert len(calls) == 3 and not np.array_equal(other, again)
    np.testing.assert_allclose(other, again, atol=8.0)  # another sample of the same surface
    bps.clear_cache()
    bps.encode_mesh(mesh, num_samples=2000, seed=4)
    assert len(calls) == 4


def test_disk_cache_is_reused_and_keyed_by_basis(tmp_path, monkeypatch):
    box = trimesh.creation.box(extents=(50.0, 50.0, 200.0))
    first = BasisPointSet(num_points=32, cache_dir=tmp_path).encode_mesh(box, num_samples=500)
    files = list(tmp_path.glob("*.npy"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp"))

    def fail(*args, **kwargs):
        raise AssertionError("sampled although the encoding is on disk")

    monkeypatch.setattr(trimesh.sample, "sample_surface", fail)
    reloaded = BasisPointSet(num_points=32, cache_dir=tmp_path).encode_mesh(box, num_samples=500)
    np.testing.assert_array_equal(reloaded, first)
    monkeypatch.undo()
    BasisPointSet(num_points=32, seed=99, cache_dir=tmp_path).encode_mesh(box, num_samples=500)
    assert len(list(tmp_path.glob("*.npy"))) == 2  # another basis never reads this entry
    files[0].write_bytes(b"not an npy file")
    again = BasisPointSet(num_points=32, cache_dir=tmp_path).encode_mesh(box, num_samples=500)
    np.testing.assert_array_equal(again, first)  # a damaged entry is recomputed


def test_box_fallback_matches_the_exact_box_distance():
    extents = np.array([400.0, 300.0, 200.0])
    bps = BasisPointSet(num_points=256, seed=2)
    dists = bps.encode_box(extents, num_samples=20000, seed=1)
    assert dists.shape == (256,) and np.all(dists >= 0)
    exact = box_surface_distance(bps.basis, extents)
    # samples lie on the surface, so they are never closer than the surface itself
    assert np.all(dists >= exact - 1e-9)
    assert np.all(dists <= exact + 6.0)  # 20 000 samples on 0.52 m² are a few mm apart
    centre = np.argmin(np.linalg.norm(bps.basis, axis=1))
    assert dists[centre] > 80.0  # a basis point near the centre is far from every face
    np.testing.assert_array_equal(dists, bps.encode_primitive("box", extents, 20000, 1))


@pytest.mark.parametrize("kind", ["cylinder", "ellipsoid"])
def test_primitives_fit_their_extents(kind):
    bps = BasisPointSet(num_points=128)
    extents = np.array([100.0, 60.0, 160.0])
    dists = bps.encode_primitive(kind, extents, num_samples=3000)
    box = bps.encode_box(extents, num_samples=3000)
    assert dists.shape == (128,) and np.all(dists >= 0)
    # a primitive inscribed in the box reaches no further out than the box does
    far = np.linalg.norm(bps.basis, axis=1) > 200.0
    assert np.all(dists[far] >= box[far] - 4.0)


# -- errors ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_points": 0}, "num_points"),
        ({"num_points": 2.5}, "num_points"),
        ({"radius": 0.0}, "radius"),
        ({"radius": -3.0}, "radius"),
        ({"radius": float("nan")}, "radius"),
        ({"seed": -1}, "seed"),
        ({"arrangement": "spiral"}, "arrangement"),
        ({"normalize": "sphere"}, "normalize"),
        ({"normalize": "unit", "radius": 0.5}, "radius >= 1"),
        ({"arrangement": "grid", "num_points": 500}, "perfect cube"),
    ],
)
def test_bad_construction_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BasisPointSet(**kwargs)


def test_bad_inputs_raise_clear_errors():
    bps = BasisPointSet(num_points=16)
    with pytest.raises(ValueError, match="non-empty"):
        bps.encode_points(np.zeros((0, 3)))
    for shape in [(5,), (5, 2), (2, 5, 4), (1, 2, 5, 3)]:
        with pytest.raises(ValueError, match=r"points: expected shape"):
            bps.encode_points(np.zeros(shape))
    cloud = np.zeros((4, 3))
    cloud[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN/inf at index \[2, 1\]"):
        bps.encode_points(cloud)
    with pytest.raises(ValueError, match="cell"):
        bps.encode_points(np.ones((4, 3)), cell="closest")
    with pytest.raises(ValueError, match="mesh"):
        bps.encode_mesh(np.ones((4, 3)))
    with pytest.raises(ValueError, match="mesh.faces"):
        bps.encode_mesh(ObjectMesh(np.eye(3), np.array([[0, 1, 3]])))
    with pytest.raises(ValueError, match="non-zero area"):
        bps.encode_mesh(ObjectMesh(np.zeros((3, 3)), np.array([[0, 1, 2]])))
    with pytest.raises(ValueError, match="num_samples"):
        bps.encode_box([1.0, 1.0, 1.0], num_samples=0)
    with pytest.raises(ValueError, match="extents"):
        bps.encode_box([1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="extents"):
        bps.encode_box([1.0, 1.0])
    with pytest.raises(ValueError, match="kind"):
        bps.encode_primitive("torus", [1.0, 1.0, 1.0])


def test_public_name_and_docstring_example():
    import doctest

    import omm_pem
    import omm_pem.bps

    assert "BasisPointSet" in omm_pem.__all__ and omm_pem.BasisPointSet is BasisPointSet
    result = doctest.testmod(omm_pem.bps, extraglobs={"np": np})
    assert result.attempted >= 3 and result.failed == 0
