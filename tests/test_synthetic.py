"""Tests of the synthetic bimanual-kitchen generator (omm_pem.data.synthetic)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import omm_pem.data.synthetic.generator as generator
from omm_pem.data.sequence import Sequence
from omm_pem.data.synthetic import (
    TASKS,
    SyntheticConfig,
    benchmark_generation,
    generate_dataset,
    generate_sequence,
)
from omm_pem.data.synthetic.body import Body, subject_height
from omm_pem.data.synthetic.ik import solve_arm
from omm_pem.data.synthetic.objects import VARIANTS, object_model
from omm_pem.data.vocab import (
    ACTION_OBJECTS,
    FINE_ACTIONS,
    KIT_MAIN_ACTIONS,
    KIT_OBJECT_LOOKUP_ORDER,
    NO_CONTACT_ACTIONS,
)
from omm_pem.skeleton import KIT_MMM_MARKERS, Skeleton

SKELETON = Skeleton.kit_mmm()
FEW = settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
tasks = st.sampled_from(TASKS)
seeds = st.integers(0, 2**31 - 1)


def _markers(seq: Sequence, names: list[str]) -> np.ndarray:
    return seq.human[:, [SKELETON.index(n) for n in names]]


def _hand(seq: Sequence, side: int) -> np.ndarray:
    return seq.human[:, SKELETON.hand_index[side].numpy()]


def _pairwise(x: np.ndarray) -> np.ndarray:
    """Distances between all points of each frame, (T, P, 3) -> (T, P, P)."""
    return np.linalg.norm(x[:, :, None] - x[:, None], axis=-1)


def _on_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Whether each point lies inside some triangle of the mesh (to 1e-6 mm), (P,) bool."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))  # (F, 3) each
    n = np.cross(b - a, c - a)
    rel = points[:, None] - a[None]  # (P, F, 3)
    height = np.abs(np.sum(rel * n, -1)) / np.linalg.norm(n, axis=-1)
    e0, e1 = b - a, c - a
    d00, d01, d11 = (e0 * e0).sum(-1), (e0 * e1).sum(-1), (e1 * e1).sum(-1)
    d20, d21 = (rel * e0).sum(-1), (rel * e1).sum(-1)
    den = d00 * d11 - d01**2
    v, w = (d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den
    inside = (v >= -1e-9) & (w >= -1e-9) & (v + w <= 1 + 1e-9)
    return (inside & (height < 1e-6)).any(1)


@pytest.fixture(scope="module")
def recordings() -> dict[str, Sequence]:
    return {task: generate_sequence(task, seed=7, subject=2) for task in TASKS}


def test_tasks_are_kit_main_actions():
    assert len(TASKS) >= 6 and set(TASKS) <= set(KIT_MAIN_ACTIONS)


def test_every_task_gives_a_valid_sequence(recordings):
    allowed = set(FINE_ACTIONS)
    for task, seq in recordings.items():
        T, N = seq.num_frames, seq.num_objects
        assert seq.skeleton.joint_names == KIT_MMM_MARKERS
        assert seq.human.shape == (T, 53, 3) and seq.fingers.shape == (T, 2, 19)
        assert seq.objects.shape == (T, N, 4, 3) and seq.contact.shape == (T, 2)
        assert np.all(np.isfinite(seq.human)) and np.all(np.isfinite(seq.objects))
        np.testing.assert_allclose(np.diff(seq.times), 1 / 30)
        assert 6.0 <= seq.duration <= 23.0
        assert seq.name == f"{task}/subject_2/take_7" and seq.contact_source == "annotation"
        assert seq.object_names == seq.object_classes and len(set(seq.object_names)) == N
        assert set(seq.object_names) <= set(ACTION_OBJECTS[task])
        order = [KIT_OBJECT_LOOKUP_ORDER.index(n) for n in seq.object_names]
        assert order == sorted(order)
        assert set(np.unique(seq.actions)) <= allowed | {task}
        assert (seq.actions == task).any()
        assert np.all(seq.table == seq.table[0]) and np.linalg.norm(seq.table[0, :2]) > 0
        assert seq.meta["generator"] == "synthetic" and seq.meta["task"] == task
        assert {"subject", "take", "seed", "subject_height_mm"} <= set(seq.meta)
        for mesh, extents in zip(seq.object_meshes, seq.object_extents, strict=True):
            lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
            np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
            np.testing.assert_allclose(hi - lo, extents)


def test_objects_rest_on_the_table_in_front_of_the_subject(recordings):
    for seq in recordings.values():
        table = seq.table[0]
        first = seq.objects[0] - table  # (N, 4, 3), table-centred
        assert np.all(first[..., 2] > 870.0)  # markers on or above the 880 mm top
        assert np.all(np.abs(first[..., 1]) < 320.0)  # within the sideboard's depth
        feet = _markers(seq, ["LHEE", "RHEE", "LTOE", "RTOE"])[..., 2]
        assert np.all((feet >= 0) & (feet < 80))


def test_kit_extents_are_reproduced():
    kit_cm = {
        "mixing_bowl_green": (28.39, 17.32, 28.39), "mixing_bowl_small": (20.0, 20.0, 20.0),
        "cup_small": (7.98, 9.00, 7.98), "cup_large": (8.60, 13.00, 8.60),
        "plate_dish": (27.60, 1.80, 27.60), "cutting_board_small": (14.92, 1.79, 30.39),
        "cucumber_cut": (4.5, 25.0, 4.5), "cucumber_peel": (4.5, 4.5, 34.0),
    }  # fmt: skip
    for variant, cm in kit_cm.items():
        np.testing.assert_allclose(object_model(variant).extents, np.array(cm) * 10, atol=0.5)


def test_object_markers_lie_on_the_mesh_and_break_symmetry():
    for variant in VARIANTS:
        model = object_model(variant)
        assert _on_surface(model.markers, model.mesh.vertices, model.mesh.faces).all()
        d = np.sort(_pairwise(model.markers[None])[0][np.triu_indices(4, 1)])
        assert d.min() > 20.0 and np.diff(d).min() > 5.0  # spread, and no two pairs alike


@FEW
@given(task=tasks, seed=seeds)
def test_deterministic_per_seed(task, seed):
    a = generate_sequence(task, seed)
    b = generate_sequence(task, seed)
    assert a == b and a.meta == b.meta and a.name == b.name
    c = generate_sequence(task, seed + 1, subject=a.meta["subject"])
    assert a != c


@FEW
@given(task=tasks, seed=seeds)
def test_untouched_objects_are_bitwise_still(task, seed):
    seq = generate_sequence(task, seed)
    touched = set(seq.contact[seq.contact >= 0].tolist())
    for i in range(seq.num_objects):
        held = (seq.contact == i).any(1)
        if i not in touched:
            assert np.all(seq.objects[:, i] == seq.objects[0, i])
        else:  # still before the first grasp and after the last release, to the bit
            first, last = np.flatnonzero(held)[[0, -1]]
            assert np.all(seq.objects[: first + 1, i] == seq.objects[0, i])
            assert np.all(seq.objects[last + 1 :, i] == seq.objects[-1, i])
    if task != "RollOut":
        assert len(touched) < seq.num_objects  # every recording has an object nobody touches


@FEW
@given(task=tasks, seed=seeds)
def test_objects_are_rigid_and_move_with_the_holding_hand(task, seed):
    seq = generate_sequence(task, seed)
    for i in range(seq.num_objects):
        d = _pairwise(seq.objects[:, i])
        assert np.abs(d - d[0]).max() < 1e-6
    travel = []
    for side in (0, 1):
        hand = _hand(seq, side)
        hd = _pairwise(hand)
        assert np.abs(hd - hd[0]).max() < 1e-6  # the hand markers form one rigid body
        held = seq.contact[:, side] >= 0
        if not held.any():
            continue
        obj = seq.contact[held, side][0]
        both = np.concatenate([hand, seq.objects[:, obj]], axis=1)[held]
        d = _pairwise(both)
        assert np.abs(d - d[0]).max() < 1e-6
        travel.append(np.linalg.norm(seq.objects[held, obj] - seq.objects[held, obj][:1], axis=-1).max())
    assert max(travel) > 30.0  # a held object really travels with its hand


@FEW
@given(task=tasks, seed=seeds)
def test_contacts_follow_the_kit_rules(task, seed):
    seq = generate_sequence(task, seed)
    free = np.isin(seq.actions, sorted(NO_CONTACT_ACTIONS))
    assert np.all(seq.contact[free] == -1) and np.all(seq.contact[~free] >= 0)
    objects = [set(seq.contact[:, s][seq.contact[:, s] >= 0].tolist()) for s in (0, 1)]
    assert all(len(o) == 1 for o in objects)  # each hand touches exactly one object
    if task != "RollOut":
        assert objects[0] != objects[1]
    both = (seq.contact >= 0).all(1)
    assert both.mean() > 0.3  # the hands cooperate for a substantial part of the task
    main = seq.actions == task
    for side in (0, 1):  # while one hand does the main action, the other holds
        assert np.all(seq.contact[main[:, side], 1 - side] >= 0)


def test_arm_chain_keeps_the_subjects_segment_lengths(monkeypatch):
    calls = []

    def spy(shoulder, target, upper, fore, *rest):
        out = solve_arm(shoulder, target, upper, fore, *rest)
        calls.append((shoulder, out[0], out[1], upper, fore))
        return out

    monkeypatch.setattr(generator, "solve_arm", spy)
    for task in ("Cut", "RollOut"):
        seq = generate_sequence(task, 3, subject=5)
        body = Body.for_subject(5)
        assert len(calls) == 2
        for shoulder, elbow, wrist, upper, fore in calls:
            assert (upper, fore) == (body.upper_arm, body.forearm)
            np.testing.assert_allclose(np.linalg.norm(elbow - shoulder, axis=-1), upper, rtol=1e-9)
            np.testing.assert_allclose(np.linalg.norm(wrist - elbow, axis=-1), fore, rtol=1e-9)
        calls.clear()
        assert seq.meta["subject_height_mm"] == round(body.height, 3)


def test_ik_reaches_targets_within_reach_and_clamps_smoothly():
    rng = np.random.default_rng(0)
    shoulder = rng.normal(0, 100, (400, 3))
    direction = rng.normal(size=(400, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    reach = np.linspace(0.3, 1.3, 400) * 600.0
    target = shoulder + direction * reach[:, None]
    elbow, wrist, _, _ = solve_arm(shoulder, target, 330.0, 270.0, np.array([0.3, -1, -1]),
                                   np.zeros(400), 1)  # fmt: skip
    inside = reach <= 0.93 * 600
    np.testing.assert_allclose(wrist[inside], target[inside], atol=1e-9)
    got = np.linalg.norm(wrist - shoulder, axis=-1)
    assert np.all(got <= 0.985 * 600 + 1e-9) and np.all(np.diff(got) >= -1e-9)  # monotone clamp
    np.testing.assert_allclose(np.linalg.norm(elbow - shoulder, axis=-1), 330.0)


def test_heights_vary_and_the_head_matches_the_height():
    heights = [subject_height(s) for s in range(8)]
    assert min(heights) >= 1500 and max(heights) <= 1950 and max(heights) - min(heights) > 350
    for subject in (0, 1, 2):
        seq = generate_sequence("Stir", 11, subject=subject)
        H = seq.meta["subject_height_mm"]
        head = _markers(seq, ["LFHD", "RFHD", "LBHD", "RBHD"])[..., 2]
        assert 0.86 * H < head.max() < 0.99 * H
        shoulder = _markers(seq, ["LSHO", "RSHO"])[..., 2]
        assert 0.74 * H < shoulder.mean() < 0.83 * H


def test_masked_wrist_is_inferable_from_its_object(recordings):
    """While the left hand holds, its wrist stays within a hand length of its object."""
    for seq in recordings.values():
        held = seq.contact[:, 0] >= 0
        obj = seq.contact[held, 0][0]
        wrist = _markers(seq, ["LWTS", "LWPS"])[held].mean(1)
        nearest = np.linalg.norm(seq.objects[held, obj] - wrist[:, None], axis=-1).min(1)
        hand = 0.108 * 1.04 * seq.meta["subject_height_mm"]
        assert nearest.max() < hand + 0.5 * seq.object_extents[obj].max()


def test_noise_and_dropout_keep_still_objects_still():
    clean = generate_sequence("Pour", 5, subject=1)
    noisy = generate_sequence("Pour", 5, SyntheticConfig(noise_mm=2.0, dropout=0.05), subject=1)
    assert np.all(np.isfinite(noisy.human))
    diff = noisy.human - clean.human
    assert 1.0 < diff.std() < 3.0
    for i in range(noisy.num_objects):
        if not (noisy.contact == i).any():
            assert np.all(noisy.objects[:, i] == noisy.objects[0, i])
    loud = generate_sequence("Pour", 5, SyntheticConfig(noise_mm=2.0, noise_still_objects=True), subject=1)
    assert np.all(np.std(loud.objects, axis=0) > 0.5)


def test_options_fingers_rate_and_swapped_hands():
    seq = generate_sequence("Cut", 1, SyntheticConfig(fingers=False, frame_rate=10.0))
    assert seq.fingers is None and seq.skeleton.num_fingers == 0
    np.testing.assert_allclose(np.diff(seq.times), 0.1)
    swapped = generate_sequence("Stir", 1, SyntheticConfig(swap_hands=1.0))
    assert swapped.meta["holder"] == "right" and (swapped.actions[:, 0] == "Stir").any()
    closed = generate_sequence("Mix", 2)
    grip = closed.fingers[(closed.contact >= 0)[:, 1], 1].mean()
    rest = closed.fingers[closed.actions[:, 1] == "Idle", 1].mean()
    assert grip > rest + 0.2  # fingers close while holding


def test_generate_dataset_names_subjects_and_takes():
    data = generate_dataset(tasks=("Cut", "Wipe"), subjects=2, takes=3, seed=4)
    assert len(data) == 12 and len({s.name for s in data}) == 12
    expected = [f"{t}/subject_{s}/take_{k}" for t, s, k in itertools.product(("Cut", "Wipe"), range(2), range(3))]
    assert [s.name for s in data] == expected
    by_subject = {}
    for s in data:
        by_subject.setdefault(s.meta["subject"], set()).add(s.meta["subject_height_mm"])
    assert all(len(h) == 1 for h in by_subject.values()) and len(by_subject) == 2
    assert data == generate_dataset(tasks=("Cut", "Wipe"), subjects=2, takes=3, seed=4)


def test_save_and_load_round_trip(tmp_path):
    seq = generate_sequence("Transfer", 9)
    back = Sequence.load(seq.save(tmp_path / "t.npz"))
    assert back == seq and back.meta == seq.meta


def test_benchmark_reports_a_rate():
    assert benchmark_generation(2) > 0


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: generate_sequence("Bake", 0), "task"),
        (lambda: generate_sequence("Cut", -1), "seed"),
        (lambda: generate_sequence("Cut", 0, subject=-2), "subject"),
        (lambda: SyntheticConfig(dropout=1.5), "dropout"),
        (lambda: SyntheticConfig(duration=(9.0, 5.0)), "duration"),
        (lambda: SyntheticConfig(swap_hands=2.0), "swap_hands"),
        (lambda: generate_dataset(tasks="Cut"), "tasks"),
        (lambda: generate_dataset(subjects=0), "subjects"),
    ],
)
def test_bad_arguments_are_named(call, match):
    with pytest.raises(ValueError, match=match):
        call()
