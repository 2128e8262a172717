"""KIT MoCap loader on fixtures written from the documented layout (tests/kit_fixtures.py)."""

from __future__ import annotations

import time
import warnings

import numpy as np
import pytest
from kit_fixtures import KNIFE, write_recording

import omm_pem.data.kit_mocap as kit_mocap
from omm_pem.data.kit_mocap import estimate_contact, load_dataset, load_recording
from omm_pem.data.mmm import MMMFormatError
from omm_pem.skeleton import KIT_MMM_MARKERS, Skeleton


def quiet_load(path, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        seq = load_recording(path, **kwargs)
    return seq, [str(w.message) for w in caught]


def test_fixture_loads_with_the_right_shapes_names_and_values(tmp_path):
    rec = write_recording(tmp_path / "Cut1_c_0_05cm_01.xml")
    seq, caught = quiet_load(rec.path)
    assert caught == []
    T = rec.times.size
    assert seq.human.shape == (T, 53, 3) and seq.fingers.shape == (T, 2, 19)
    assert seq.objects.shape == (T, 3, 4, 3) and seq.table.shape == (T, 3)
    assert seq.object_names == seq.object_classes == tuple(rec.object_names)
    np.testing.assert_array_equal(seq.times, rec.times)
    np.testing.assert_array_equal(seq.human, rec.human)  # by name, alphabetical = skeleton order
    np.testing.assert_array_equal(seq.fingers, rec.fingers)  # left, right by joint name
    np.testing.assert_array_equal(seq.objects, rec.objects)  # shuffled in the file, by name here
    np.testing.assert_array_equal(seq.table, rec.table)
    np.testing.assert_array_equal(seq.contact, rec.contact)
    np.testing.assert_array_equal(seq.actions, rec.actions)
    assert seq.contact_source == "annotation" and seq.object_meshes is None
    assert seq.meta["subject"] == "1480" and seq.meta["subject_height"] == 1.68
    assert seq.meta["subject_mass"] == 62 and seq.meta["subject_hand_length"] == 18
    # A.6 extents in mm: the cucumber by its mesh variant, the board by name, the knife from markers
    np.testing.assert_allclose(seq.object_extents[0], [45.0, 250.0, 45.0])
    np.testing.assert_allclose(seq.object_extents[1], [149.2, 17.9, 303.9])
    knife = seq.object_extents[2]  # principal spread of its markers, largest first, >= 10 mm
    assert 119.0 < knife[0] < 121.0 and knife[0] >= knife[1] >= knife[2] >= 10.0


def test_subject_found_by_structure_whatever_its_id(tmp_path):
    for subject in ("3323", "subject A/7", "x"):
        rec = write_recording(tmp_path / "r.xml", subject=subject, frames=20)
        seq, _ = quiet_load(rec.path)
        assert seq.meta["subject"] == subject
        np.testing.assert_array_equal(seq.human, rec.human)


def test_hand_sensors_are_matched_by_joint_name(tmp_path):
    rec = write_recording(tmp_path / "r.xml", hand_order=("Left", "Right"), frames=20)
    np.testing.assert_array_equal(quiet_load(rec.path)[0].fingers, rec.fingers)


def test_recording_without_segmentation_estimates_contact(tmp_path):
    rec = write_recording(tmp_path / "r.xml", segments=False)
    seq, _ = quiet_load(rec.path)
    assert seq.contact_source == "estimated" and seq.actions is None
    right = seq.contact[:, 1]
    assert (right[30:70] == KNIFE).all()  # carried: the knife moves with the hand
    assert (right[:15] == -1).all() and (right[85:] == -1).all()  # hand far away
    assert (seq.contact[:, 0] == -1).all()  # the idle hand holds nothing
    assert np.mean(right == rec.contact[:, 1]) > 0.95  # close to the annotation


def test_estimate_contact_needs_motion_not_just_proximity():
    skel = Skeleton.kit_mmm()
    times = np.arange(50) / 50.0
    human = np.zeros((50, 53, 3)) + 1000.0
    hand = skel.hand_index[1].numpy()
    human[:, hand] = [0.0, 0.0, 900.0]  # the right hand rests beside the object
    objects = np.zeros((50, 1, 4, 3)) + [30.0, 0.0, 900.0]
    assert (estimate_contact(times, human, objects, skel) == -1).all()  # nothing moves
    objects[25:] += np.arange(25)[:, None, None, None] * [4.0, 0, 0]
    human[25:, hand] += np.arange(25)[:, None, None] * [4.0, 0, 0]
    contact = estimate_contact(times, human, objects, skel)
    assert (contact[27:, 1] == 0).all() and (contact[:, 0] == -1).all()


def test_dropped_marker_samples_are_interpolated_with_a_warning(tmp_path):
    drop = (("LWTS", 5, "absent"), ("RIFD", 10, "nan"), ("C7", 50, "zero"), ("C7", 51, "zero"))
    rec = write_recording(tmp_path / "r.xml", drop=drop)
    seq, caught = quiet_load(rec.path)
    assert any("interpolated dropped marker samples" in c and "'C7': 2" in c for c in caught)
    for marker, frame, _ in drop:
        k = KIT_MMM_MARKERS.index(marker)
        lo, hi = (4, 6) if marker == "LWTS" else (9, 11) if marker == "RIFD" else (49, 52)
        w = (rec.times[frame] - rec.times[lo]) / (rec.times[hi] - rec.times[lo])
        np.testing.assert_allclose(seq.human[frame, k],
                                   (1 - w) * rec.human[lo, k] + w * rec.human[hi, k])
    untouched = np.ones(seq.human.shape[:2], bool)
    untouched[[5, 10, 50, 51], [KIT_MMM_MARKERS.index(m) for m, _, _ in drop]] = False
    np.testing.assert_array_equal(seq.human[untouched], rec.human[untouched])


def test_long_gaps_and_missing_markers_are_errors(tmp_path):
    rec = write_recording(tmp_path / "r.xml", drop=tuple(("LWTS", f, "nan") for f in range(20, 80)))
    with pytest.raises(MMMFormatError, match=r"marker 'LWTS' is missing for 0.610 s") as info:
        load_recording(rec.path)
    assert str(rec.path) in str(info.value)
    seq, _ = quiet_load(rec.path, max_gap_s=1.0)
    assert np.isfinite(seq.human).all()
    rec = write_recording(tmp_path / "r.xml", frames=10, drop=tuple(("T10", f, "absent") for f in range(10)))
    with pytest.raises(MMMFormatError, match=r"\['T10'\] are missing entirely"):
        load_recording(rec.path)


def test_unknown_subject_marker_is_an_error_naming_it(tmp_path):
    rec = write_recording(tmp_path / "r.xml", frames=10, extra_subject_marker="RFIN")
    with pytest.raises(MMMFormatError, match=r"unknown marker names \['RFIN'\]") as info:
        load_recording(rec.path)
    assert str(rec.path) in str(info.value) and "'1480'" in str(info.value)


def test_object_markers_by_name_else_first_four(tmp_path):
    odd = {"knife_black": ["k1", "k2", "k3", "k4"]}
    rec = write_recording(tmp_path / "r.xml", frames=10, object_marker_names=odd)
    seq, caught = quiet_load(rec.path)
    assert any("not the documented" in c and "first four in file order" in c for c in caught)
    for t in range(10):  # the same four markers, in the file's (shuffled) order
        assert sorted(map(tuple, seq.objects[t, KNIFE])) == sorted(map(tuple, rec.objects[t, KNIFE]))


def test_table_without_markers_and_lookup_order(tmp_path):
    objects = ("knife_black", "cucumber_attachment")
    rec = write_recording(tmp_path / "r.xml", frames=10, table_markers=False, objects=objects)
    seq, _ = quiet_load(rec.path, object_order="lookup")
    assert seq.object_names == ("cucumber_attachment", "knife_black")  # A.6 lookup order
    np.testing.assert_array_equal(seq.table, rec.table)
    assert quiet_load(rec.path)[0].object_names == objects


def test_segmentation_rules(tmp_path):
    story = [(0, "Idle", None), (20, "Hold", "knife_black"), (40, "Move", None),  # carried forward
             (60, "Wave", "knife_black"), (80, "Retreat", "knife_black")]  # unknown; no contact
    rec = write_recording(tmp_path / "r.xml", right_segments=story)
    seq, caught = quiet_load(rec.path)
    assert (seq.contact[20:80, 1] == KNIFE).all()
    assert (seq.contact[:20, 1] == -1).all() and (seq.contact[80:, 1] == -1).all()
    assert (seq.actions[60:80, 1] == "unknown").all() and (seq.actions[40:60, 1] == "Move").all()
    assert any("unknown action labels ['Wave']" in c for c in caught)
    rec = write_recording(tmp_path / "r.xml", right_segments=[(0, "Hold", None)])
    with pytest.raises(MMMFormatError, match="names none, and the segment before names none"):
        load_recording(rec.path)
    two = [(0, "Hold", "knife_black"), (50, "Hold", "cucumber_attachment")]
    rec = write_recording(tmp_path / "r.xml", right_segments=two)
    with pytest.raises(MMMFormatError, match="right hand holds 2 objects"):
        load_recording(rec.path)
    seq, _ = quiet_load(rec.path, max_objects_per_hand=None)
    assert set(seq.contact[:, 1]) == {0, KNIFE}


@pytest.mark.parametrize("edit, match", [
    (lambda t: t[: len(t) // 2], "malformed or truncated XML"),
    (lambda t: t.replace("</Data>", "</Date>", 1), r"mismatched tag.*\(line \d+\)"),
    (lambda t: t.replace("<MMM ", '<!DOCTYPE MMM [<!ENTITY a "aaaaaaaaaa">]>\n<MMM ', 1), "forbidden"),
    (lambda t: t.replace("<JointPosition>0.01", "<JointPosition>NaN", 1), "holds NaN"),
    (lambda t: t.replace("<RootPosition>", "<RootPosition>nan ", 1), "4 numbers"),
    (lambda t: t.replace("<JointPosition>0.01 ", "<JointPosition>", 1), "43 numbers, expected 44"),
    (lambda t: _empty_markers(t, "cutting_board_small"), "'cutting_board_small': no MoCapMarker data"),
    (lambda t: _empty_markers(t, "1480"), "subject Motion '1480': the MoCapMarker sensor is empty"),
    (lambda t: t.replace("<JointPosition>0.01", "<Nothing>0.01", 1).replace(
        "</JointPosition>", "</Nothing>", 1), r"missing <JointPosition>.*timestep=0\)"),
    (lambda t: _empty_markers(t, "1480").replace('type="Kinematic"', 'type="Other"'),
     r"no subject Motion .*Motions: \['1480', 'cucumber_attachment'"),
])  # fmt: skip
def test_bad_files_give_clear_errors(tmp_path, edit, match):
    rec = write_recording(tmp_path / "bad.xml", frames=20)
    rec.path.write_text(edit(rec.path.read_text()))
    with pytest.raises(MMMFormatError, match=match) as info:
        load_recording(rec.path)
    assert str(rec.path) in str(info.value)


def _empty_markers(text: str, motion: str) -> str:
    """The file with the MoCapMarker sensor of one Motion emptied."""
    head, tail = text.split(f'name="{motion}"', 1)
    body, rest = tail.split("</Motion>", 1)
    before, sensor = body.split('<Sensor version="1.0" type="MoCapMarker">', 1)
    sensor = sensor.split("</Sensor>", 1)[1]
    empty = '<Sensor type="MoCapMarker" version="1.0"><Configuration/><Data/></Sensor>'
    return f'{head}name="{motion}"{before}{empty}{sensor}</Motion>{rest}'


def test_entity_bomb_fails_fast(tmp_path):
    rec = write_recording(tmp_path / "bomb.xml", frames=5)
    lol = "".join(f'<!ENTITY l{i} "{f"&l{i - 1};" * 10}">' for i in range(1, 12))
    text = rec.path.read_text().replace("<MMM ", f'<!DOCTYPE MMM [<!ENTITY l0 "lol">{lol}]>\n<MMM ')
    rec.path.write_text(text.replace('name="1480"', 'name="&l11;"'))
    t0 = time.perf_counter()
    with pytest.raises(MMMFormatError, match="DTDForbidden"):
        load_recording(rec.path)
    assert time.perf_counter() - t0 < 5.0


def _dataset(root, bad: str | None = None):
    files = {}
    for action, folder in (("Cut", "files_motions_3021"), ("Stir", "files_motions_2941")):
        for take in range(3):
            path = root / action / folder / f"{action}1_take_{take:02d}.xml"
            files[(action, take)] = write_recording(path, frames=12, seed=take).path
    write_recording(root / "Cut" / "files_motions_9_comments" / "x.xml", frames=12)  # skipped
    (root / "Cut" / "files_motions_3021" / "notes.txt").write_text("not a recording")
    if bad:
        files[("Cut", 1)].write_text(bad)
    return files


def test_dataset_layout_and_splits(tmp_path):
    files = _dataset(tmp_path)
    train = load_dataset(tmp_path, actions=("Cut", "Stir"))
    assert [s.name for s in train] == [f"{a}_{f}_{a}1_take_{t:02d}" for a, f in
                                       (("Cut", "files_motions_3021"), ("Stir", "files_motions_2941"))
                                       for t in (0, 1)]
    assert [s.meta["take_index"] for s in train] == [0, 1, 0, 1] and train.skipped == []
    assert train.sequences[0].meta["main_action"] == "Cut"
    assert train.sequences[0].meta["file"] == str(files[("Cut", 0)])
    val = load_dataset(tmp_path, "val", actions=("Cut", "Stir"))
    assert [s.meta["take_index"] for s in val] == [2, 2]
    assert len(load_dataset(tmp_path, "all", actions=("Cut", "Stir"))) == 6
    assert len(load_dataset(tmp_path, "test", {"test": (1,)}, actions=("Cut",))) == 1
    assert len(load_dataset(tmp_path)) == 4  # default: the paper's nine actions, Mix etc. absent


def test_dataset_errors_and_skip_summary(tmp_path):
    with pytest.raises(MMMFormatError, match="no recordings") as info:
        load_dataset(tmp_path)
    assert str(tmp_path) in str(info.value)
    files = _dataset(tmp_path, bad="<MMM><Motion")
    with pytest.raises(MMMFormatError, match="truncated") as info:
        load_dataset(tmp_path, actions=("Cut",))
    assert str(files[("Cut", 1)]) in str(info.value)
    with pytest.warns(UserWarning, match="skipping .*Cut1_take_01.xml"):
        result = load_dataset(tmp_path, actions=("Cut", "Stir"), on_error="skip")
    assert len(result) == 3 and [p for p, _ in result.skipped] == [str(files[("Cut", 1)])]
    assert "skipped 1 file" in result.summary() and "truncated" in result.skipped[0][1]
    with pytest.raises(ValueError, match="split"):
        load_dataset(tmp_path, "dev")


def test_cache_is_keyed_by_content(tmp_path, monkeypatch):
    rec, cache = write_recording(tmp_path / "a.xml", frames=15), tmp_path / "cache"
    first = load_recording(rec.path, cache_dir=cache)
    assert len(list(cache.glob("*.npz"))) == 1
    monkeypatch.setattr(kit_mocap, "parse_mmm", lambda p: pytest.fail("parsed again"))
    copy = tmp_path / "Cut" / "files_motions_1" / "b.xml"  # same bytes elsewhere: same entry
    copy.parent.mkdir(parents=True)
    copy.write_bytes(rec.path.read_bytes())
    again = load_recording(copy, cache_dir=cache)
    assert again == first.replace(name=again.name, meta=again.meta)
    assert again.name == "Cut_files_motions_1_b" and again.meta["file"] == str(copy)
    monkeypatch.undo()
    rec = write_recording(tmp_path / "a.xml", frames=15, seed=5)  # new content: new entry
    assert not np.array_equal(load_recording(rec.path, cache_dir=cache).human, first.human)
    assert len(list(cache.glob("*.npz"))) == 2
    for entry in cache.glob("*.npz"):
        entry.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="unreadable cache entry"):
        np.testing.assert_array_equal(load_recording(rec.path, cache_dir=cache).human, rec.human)


def test_cached_warnings_are_repeated(tmp_path):
    rec = write_recording(tmp_path / "a.xml", frames=15, drop=(("C7", 3, "nan"),))
    for _ in range(2):
        with pytest.warns(UserWarning, match="interpolated dropped marker samples"):
            load_recording(rec.path, cache_dir=tmp_path / "cache")


def test_resampling_keeps_still_streams_exactly_still():
    from omm_pem.data.kit_mocap_streams import resample_linear

    rng = np.random.default_rng(0)
    src = np.cumsum(rng.uniform(0.005, 0.02, 50))
    dst = np.sort(rng.uniform(src[0] - 0.1, src[-1] + 0.1, 80))  # also outside: ends held
    still = np.tile(rng.uniform(-900, 900, (1, 4, 3)), (50, 1, 1))
    assert (resample_linear(src, still, dst) == still[0]).all()  # bit for bit
    ramp = src[:, None] * [3.0, -2.0, 1.0]
    expected = np.clip(dst, src[0], src[-1])[:, None] * [3.0, -2.0, 1.0]
    np.testing.assert_allclose(resample_linear(src, ramp, dst), expected, rtol=1e-12)
    assert resample_linear(src, ramp, src) is ramp
