"""KIT RGBD (bimacs) loader: formats, geometry, contact, both body modes, and bad input."""

from __future__ import annotations

import json
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from bimacs_fixtures import T, to_pixels, write_bimacs_tree, write_depth_png
from hypothesis import given, settings
from hypothesis import strategies as st

from omm_pem.data import Sequence
from omm_pem.data.bimacs_files import RecordingId, read_ground_truth
from omm_pem.data.bimacs_geometry import (
    FX,
    FY,
    backproject,
    project,
    read_cam_norm,
    read_depth_frame,
    recording_index,
    sample_depth,
)
from omm_pem.data.kit_rgbd import (
    BimacsFormatError,
    estimate_contact,
    load_dataset,
    load_hand_pose,
    load_recording,
    majority_contact,
)
from omm_pem.skeleton import BIMACS_JOINTS

A = "subject_1/task_3_k_pouring/take_0"
B = "subject_2/task_1_k_cooking/take_7"
J = {name: j for j, name in enumerate(BIMACS_JOINTS)}


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("bimacs")
    return root, write_bimacs_tree(root, depth=True)


@pytest.fixture(scope="module")
def loaded(tree):
    root, _ = tree
    return {body: load_recording(root, A, body=body) for body in ("2d", "3d")}


@pytest.fixture
def copy(tree, tmp_path):
    """A private copy of the tree without depth frames, to damage."""
    root = tmp_path / "copy"
    shutil.copytree(tree[0], root, ignore=shutil.ignore_patterns("depth"))
    return root


# -- geometry ------------------------------------------------------------------------------------
def test_intrinsics_are_the_documented_constants():
    assert FX == pytest.approx(628.0353617616482, abs=1e-12)
    assert FY == pytest.approx(579.4112549695428, abs=1e-12)


def test_backprojection_agrees_with_a_hand_computation():
    # u = 400, v = 100, d = 1000 mm, angle 19°:
    # X = 80·1000/628.0354 = 127.381; Y = 140·1000/579.4113 = 241.625; Z = −1000;
    # rotated by −19° about X: y = 241.625·cos19° − 1000·sin19° = 228.461 − 325.568 = −97.108,
    #                          z = −241.625·sin19° − 1000·cos19° = −78.665 − 945.519 = −1024.184.
    point = backproject(np.array([400.0]), np.array([100.0]), np.array([1000.0]), 19.0)[0]
    np.testing.assert_allclose(point, [127.381, -97.108, -1024.184], atol=2e-3)


@settings(max_examples=25, deadline=None)
@given(
    st.floats(0, 639), st.floats(0, 479), st.floats(300, 5000), st.floats(-40, 40),
)
def test_project_inverts_backproject(u, v, d, angle):
    point = backproject(np.array([u]), np.array([v]), np.array([d]), angle)
    np.testing.assert_allclose(project(point, angle)[0], [u, v], atol=1e-6)
    ref, depth = to_pixels(point, angle)  # the fixture's independent projection
    np.testing.assert_allclose(ref[0], [u, v], atol=1e-6)
    assert depth[0] == pytest.approx(d)


def test_depth_png_decodes_all_three_channels(tmp_path):
    depth = np.zeros((480, 640), dtype=np.int64)
    depth[10, 20], depth[30, 40] = 70_000, 1234  # 70000 = 112 + 256·17 + 65536·1
    write_depth_png(tmp_path / "d.png", depth)
    decoded = read_depth_frame(tmp_path / "d.png")
    assert decoded[10, 20] == 70_000 and decoded[30, 40] == 1234 and decoded.sum() == 71_234


def test_depth_median_ignores_holes_and_too_near_values():
    depth = np.zeros((480, 640), dtype=np.int64)
    depth[98:103, 198:203] = [[0, 250, 1000, 1010, 0]] * 5  # holes and a value < 300 mm
    depth[100, 200] = 1300
    d = sample_depth(depth, np.array([200.2, 5.0, -3.0]), np.array([99.8, 5.0, 5.0]), window=5)
    assert d[0] == np.median([1000] * 4 + [1010] * 5 + [1300]) == 1010
    assert math.isnan(d[1]) and math.isnan(d[2])  # no valid depth; outside the image


def test_cam_norm_lookup_takes_the_smallest_key_above_the_index(tree):
    table = read_cam_norm(tree[0] / "bimacs_rgbd_data_cam_norm.json")
    assert recording_index(1, 3, 0) == 20 and recording_index(6, 9, 9) == 539
    assert table.lookup(1, 3, 0).angle == 19  # n = 20 -> key 50
    assert table.lookup(1, 6, 0).angle == 15  # n = 50 -> key 540, since 50 <= n < 540
    np.testing.assert_array_equal(table.lookup(2, 1, 7).table_centre, [40, -790, -1280])


# -- ground truth and contact --------------------------------------------------------------------
def test_ground_truth_expands_key_frames(tmp_path):
    path = tmp_path / "take_0.json"
    ground_truth = {"right_hand": [0, 0, 500, 5, 1015], "left_hand": [0, None, 10, 3, 1015]}
    path.write_text(json.dumps(ground_truth))
    ids = read_ground_truth(path)
    assert ids.shape == (1016, 2)
    assert (ids[:500, 1] == 0).all() and (ids[500:, 1] == 5).all()
    assert (ids[:10, 0] == -1).all() and (ids[10:, 0] == 3).all()


def test_estimate_contact_only_outside_idle_approach_retreat():
    hands = np.array([[[0.0, 0, 0], [10, 0, 0]]] * 5)  # (5, 2, 3)
    objects = np.array([[[1.0, 0, 0], [9, 0, 0]]] * 5)  # (5, 2, 3)
    actions = np.array([[0, 5], [1, 6], [2, 3], [-1, 13], [5, 2]])
    contact = estimate_contact(hands, objects, actions)
    np.testing.assert_array_equal(contact, [[-1, 1], [-1, 1], [-1, 1], [-1, 1], [0, -1]])
    hands[0, 1] = np.nan  # unknown hand box: no contact
    assert estimate_contact(hands, objects, actions)[0, 1] == -1
    with pytest.raises(ValueError, match="expected shapes"):
        estimate_contact(hands[:, :1], objects, actions)


def test_majority_contact_window_rule():
    window = np.array([[-1, 2], [0, 2], [1, 2], [0, -1], [0, -1]])
    expected = [[-1, 2], [0, 2], [0, 2], [0, -1], [0, -1]]
    np.testing.assert_array_equal(majority_contact(window), expected)
    np.testing.assert_array_equal(majority_contact(np.array([-1, -1, 3])), [-1, -1, -1])
    np.testing.assert_array_equal(majority_contact(np.array([-1, 3])), [-1, -1])  # tie: -1 wins
    with pytest.raises(ValueError, match="contact_window"):
        majority_contact(np.zeros((3, 2)))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(-1, 3), min_size=1, max_size=20))
def test_majority_contact_properties(values):
    column = np.array(values)
    out = majority_contact(column)
    assert (out[column == -1] == -1).all()  # -1 stays -1
    assert np.unique(out[out >= 0]).size <= 1  # one object per window
    if out.max() >= 0:
        assert (column == out.max()).sum() >= (column == -1).sum()


# -- one recording -------------------------------------------------------------------------------
def test_2d_mode_keeps_pixels_and_confidences(tree, loaded):
    truth, seq = tree[1][A], loaded["2d"]
    assert seq.skeleton.name == "bimacs" and seq.skeleton.dims == 2
    assert seq.human.shape == (T, 15, 2) and seq.human_confidence.shape == (T, 15)
    np.testing.assert_allclose(seq.human, truth.pixels, atol=1e-9)  # decoy and empty frame handled
    np.testing.assert_allclose(seq.human_confidence, truth.confidence)
    assert (seq.human[5, J["RWrist"]] == 0).all() and seq.human_confidence[8].sum() == 0
    np.testing.assert_allclose(seq.times, np.arange(T) / 30.0)
    assert seq.contact_source == "estimated" and seq.meta["units"] == "px"
    # objects and table projected into the image with the same camera
    expected, _ = to_pixels(truth.objects["cup_1"], truth.angle)
    np.testing.assert_allclose(seq.objects[:, 2, 0], expected, atol=1e-6)
    np.testing.assert_allclose(seq.table[0], to_pixels(truth.table_centre, truth.angle)[0])


def test_3d_mode_lifts_keypoints_to_the_true_joints(tree, loaded):
    truth, seq = tree[1][A], loaded["3d"]
    assert seq.skeleton.dims == 3 and seq.human.shape == (T, 15, 3) and seq.meta["units"] == "mm"
    valid = truth.has_depth
    assert valid.sum() > 100
    error = np.linalg.norm(seq.human - truth.joints, axis=-1)[valid]
    assert error.max() < 1.0  # depth is stored in whole millimetres
    # masked, not invented: no confidence, no depth, or nobody in the frame
    assert (seq.human[~valid] == 0).all() and (seq.human_confidence[~valid] == 0).all()
    assert seq.human_confidence[6, J["RElbow"]] == 0 and seq.human_confidence[6, J["LElbow"]] > 0
    np.testing.assert_array_equal(seq.table, np.tile(truth.table_centre, (T, 1)))


def test_objects_tracked_held_and_frozen(tree, loaded):
    truth, seq = tree[1][A], loaded["3d"]
    assert seq.object_names == ("bottle_0", "bowl_2", "cup_1")
    assert seq.object_classes == ("bottle", "bowl", "cup")  # cup's one-frame switch is outvoted
    assert seq.objects.shape == (T, 3, 1, 3)
    bottle, bowl, cup = (seq.objects[:, i, 0] for i in range(3))
    np.testing.assert_allclose(cup, truth.objects["cup_1"])  # main object, moving
    np.testing.assert_allclose(bottle[[6, 7]], truth.objects["bottle_0"][[5, 5]])  # held over a gap
    np.testing.assert_allclose(bottle[8], truth.objects["bottle_0"][8])
    np.testing.assert_allclose(bowl, np.tile(truth.objects["bowl_2"][2], (T, 1)))  # frozen
    np.testing.assert_allclose(seq.object_extents, [[80, 100, 80]] * 3)
    assert seq.meta["main_objects"] == ["bottle_0", "cup_1"]
    assert seq.meta["frozen_objects"] == ["bowl_2"]


def test_contact_and_actions_from_the_ground_truth(loaded):
    seq = loaded["2d"]
    left = [-1] * 4 + [2] * 8  # idle 0–3, then holding the cup
    right = [-1] * 3 + [0] * 5 + [-1] * 4  # approach, pour the bottle, unlabelled
    np.testing.assert_array_equal(seq.contact, np.stack([left, right], axis=1))
    assert list(seq.actions[:, 0]) == ["Idle"] * 4 + ["Hold"] * 8
    assert list(seq.actions[:, 1]) == ["Approach"] * 3 + ["Pour"] * 5 + [""] * 4
    assert seq.meta["usable_span"] == [2, 11]  # hands behind the table on frames 0–1
    np.testing.assert_array_equal(seq.contact, loaded["3d"].contact)


def test_second_recording_rate_chunks_and_camera(tree):
    seq = load_recording(tree[0], RecordingId(2, 1, 7), body="3d")  # 15 fps, 5 frames per chunk
    truth = tree[1][B]
    np.testing.assert_allclose(np.diff(seq.times), 1 / 15)
    assert seq.meta["camera_angle"] == 15
    error = np.linalg.norm(seq.human - truth.joints, axis=-1)[truth.has_depth]
    assert error.max() < 1.0


def test_recording_ids_in_every_accepted_form(tree):
    expected = RecordingId(1, "task_3_k_pouring", 0)
    full = tree[0] / "bimacs_derived_data" / A
    assert RecordingId.parse(A) == RecordingId.parse((1, 3, 0)) == RecordingId.parse(full) == expected
    assert expected.relpath == A and expected.task_number == 3
    for bad in (f"{A}.zip", "subject_7/task_3_k_pouring/take_0", (1, 10, 0)):
        with pytest.raises(ValueError):
            RecordingId.parse(bad)


def test_hand_pose_in_numeric_order(tree):
    keypoints, confidence = load_hand_pose(tree[0], A)
    assert keypoints.shape == (T, 2, 21, 2) and (confidence == 0.7).all()  # the better candidate
    np.testing.assert_allclose(keypoints[0, 0, :, 0], (0.4 + np.arange(21) / 1000) * 640)
    np.testing.assert_allclose(keypoints[0, 1, 10, 0], 0.61 * 640)


def test_sequence_npz_keeps_confidence(loaded, tmp_path):
    seq = loaded["3d"]
    back = Sequence.load(seq.save(tmp_path / "s.npz"))
    assert back == seq
    np.testing.assert_array_equal(back.human_confidence, seq.human_confidence)
    with pytest.raises(ValueError, match="human_confidence"):
        seq.replace(human_confidence=np.full((T, 15), np.nan))


# -- a dataset -----------------------------------------------------------------------------------
def test_dataset_splits_and_filters(tree):
    root = tree[0]
    assert [s.name for s in load_dataset(root)] == [A, B]
    assert [s.name for s in load_dataset(root, split="val")] == [B]
    assert [s.name for s in load_dataset(root, split="train", body="3d")] == [A]
    assert [s.name for s in load_dataset(root, takes=[7], tasks=["task_1_k_cooking"])] == [B]
    assert [s.name for s in load_dataset(root, subjects=[1], tasks=[3])] == [A]
    with pytest.raises(BimacsFormatError, match="none of the 2 recordings"):
        load_dataset(root, takes=[5])
    with pytest.raises(ValueError, match="split"):
        load_dataset(root, split="test")


def test_recording_without_objects_and_a_stray_file(copy):
    for path in (copy / "bimacs_derived_data" / A / "3d_objects").glob("*.json"):
        hands = [o for o in json.loads(path.read_text()) if "Hand" in o["instance_name"]]
        path.write_text(json.dumps(hands))
    (copy / "bimacs_derived_data" / "subject_1" / "task_3_k_pouring" / "take_0.zip").write_text("")
    seq = load_dataset(copy).sequences[0]
    assert seq.name == A and seq.objects.shape == (T, 0, 1, 2) and (seq.contact == -1).all()


def test_folder_with_no_recordings(tmp_path):
    with pytest.raises(BimacsFormatError, match="no recordings") as info:
        load_dataset(tmp_path)
    assert info.value.path == str(tmp_path / "bimacs_derived_data")


def _rewrite(path: Path, edit) -> None:
    path.write_text(edit(path.read_text()))


def _indented(path: Path) -> str:
    return json.dumps(json.loads(path.read_text()), indent=1)


def _replace(old: str, new: str, indent: bool = False):
    """A damage: replace the first ``old`` by ``new`` (in the file re-written one value a line)."""
    return lambda p: (_indented(p) if indent else p.read_text()).replace(old, new, 1)


EVEN_GROUND_TRUTH = {"right_hand": [0, 1, 9], "left_hand": [0, 1, 5, 2]}
BAD_INPUTS = {  # name: (file below the recording's folders, damage, expected line, message text)
    "truncated": ("body_pose/frame_5.json", lambda p: _indented(p)[:-40], "last", "truncated"),
    "malformed": ("3d_objects/frame_3.json", _replace('"x0":', '"x0";', True), "x0", "malformed"),
    "nan": ("3d_objects/frame_4.json", _replace('"y1": ', '"y1": NaN, "_": ', True), "NaN",
            "non-finite"),
    "empty file": ("body_pose/frame_0.json", lambda p: "", 1, "empty file"),
    "empty keypoint": ("body_pose/frame_2.json", _replace('"LEar": {"x"', '"LEar": {"_x"'), None,
                       "LEar.x: expected a finite number, got None"),
    "string number": ("3d_objects/frame_1.json", _replace('"z1": ', '"z1": "NaN", "_": '), None,
                      "bounding_box.z1: expected a finite number, got 'NaN'"),
    "no box": ("3d_objects/frame_7.json", _replace('"bounding_box"', '"bbox"'), None,
               "expected instance_name, class_name and bounding_box"),
    "ground truth": ("ground_truth", lambda p: json.dumps(EVEN_GROUND_TRUTH), None,
                     "left_hand: expected [f0, a0, f1, …, f_n] of odd length"),
}  # fmt: skip


def _damage(root: Path, name: str) -> tuple[Path, int | None, str]:
    where, edit, line, text = BAD_INPUTS[name]
    if where == "ground_truth":
        path = root / "bimacs_rgbd_data_ground_truth" / f"{A}.json"
    else:
        path = root / "bimacs_derived_data" / A / where
    content = edit(path)
    path.write_text(content)
    if isinstance(line, str):
        lines = content.splitlines()
        if line == "last":
            line = len(lines)
        else:
            line = next(i for i, text_line in enumerate(lines, 1) if line in text_line)
    return path, line, text


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_raises_naming_the_file(copy, name):
    path, line, text = _damage(copy, name)
    with pytest.raises(BimacsFormatError) as info:
        load_dataset(copy)
    error = info.value
    assert error.path == str(path) and str(path) in str(error) and text in str(error)
    if line is not None:
        assert error.line == line and f"{path}:{line}:" in str(error)


@pytest.mark.parametrize("name", ["truncated", "nan", "empty keypoint"])
def test_skip_lists_the_bad_file_and_keeps_the_rest(copy, name):
    path, _, _ = _damage(copy, name)
    with pytest.warns(UserWarning, match="skipping subject_1"):
        result = load_dataset(copy, on_error="skip")
    assert [s.name for s in result] == [B] and len(result) == 1
    assert [p for p, _ in result.skipped] == [str(path)]
    assert str(path) in result.summary() and "skipped 1 file" in result.summary()


def test_skip_with_nothing_left_raises(copy):
    for rec in (A, B):
        (copy / "bimacs_derived_data" / rec / "body_pose" / "frame_3.json").write_text("[")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(BimacsFormatError, match="no recording could be loaded"):
            load_dataset(copy, on_error="skip")


def test_missing_frame_and_missing_metadata(copy):
    (copy / "bimacs_derived_data" / A / "3d_objects" / "frame_6.json").unlink()
    with pytest.raises(BimacsFormatError, match=r"missing \[6\]"):
        load_recording(copy, A)
    metadata = copy / "bimacs_rgbd_data" / B / "rgb" / "metadata.csv"
    metadata.unlink()
    with pytest.raises(BimacsFormatError, match="metadata.csv: file not found"):
        load_recording(copy, B)
    assert load_recording(copy, B, fps=15.0).times[1] == pytest.approx(1 / 15)
    with pytest.raises(BimacsFormatError, match="metadata.csv"):  # 3-D needs the RGB-D data
        load_recording(copy, B, body="3d", fps=15.0)


def test_3d_mode_without_depth_frames_names_the_frame(copy):
    with pytest.raises(BimacsFormatError, match="depth frame not found") as info:
        load_recording(copy, A, body="3d")
    assert info.value.path.endswith("depth/chunk_0/frame_0.png")


def test_public_names_are_exported():
    import omm_pem.data as data

    for name in ("LoadResult", "load_kit_rgbd", "load_kit_rgbd_recording", "majority_contact"):
        assert name in data.__all__ and hasattr(data, name)
