"""MMM 2.0: the defused parser, the writer's layout, and Sequence -> MMM XML -> Sequence."""

from __future__ import annotations

import os
import time
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from kit_fixtures import write_recording

from omm_pem.data.kit_mocap import load_recording
from omm_pem.data.mmm import (
    MMMFormatError,
    benchmark_parse,
    parse_mmm,
    parse_mmm_elementtree,
)
from omm_pem.data.mmm_writer import KIT_OBJECT_MARKERS, MMM_BODY_JOINTS, write_mmm
from omm_pem.data.sequence import Sequence
from omm_pem.data.vocab import ACTION_OBJECTS
from omm_pem.skeleton import KIT_MMM_MARKERS, Skeleton

try:
    from omm_pem.data.synthetic import TASKS, generate_sequence
except ImportError:  # the generator is optional here: the hand-made sequences always run
    TASKS, generate_sequence = (), None

_HOLDING = ("Hold", "Move", "Place", "Cut", "Stir")


def make_sequence(seed: int = 0, frames: int = 40, task: str = "Peel", fingers: bool = True,
                  table: bool = True, actions: bool = True, runs: list | None = None) -> Sequence:
    """A KIT-bodied recording; each hand alternates free and holding runs (A.10.1-consistent)."""
    rng = np.random.default_rng(seed)
    names = ACTION_OBJECTS[task]
    times = np.cumsum(rng.uniform(0.005, 0.02, frames))  # irregular, as raw capture times may be
    human = rng.uniform(-800, 1700, (53, 3)) + np.cumsum(rng.normal(0, 2, (frames, 53, 3)), 0)
    objects = rng.uniform(-500, 500, (1, len(names), 4, 3)) + np.cumsum(
        rng.normal(0, 1, (frames, len(names), 1, 3)), 0)
    contact = np.full((frames, 2), -1)
    labels = np.full((frames, 2), "Idle", dtype=object)
    for side in (0, 1):
        cuts = np.sort(rng.choice(np.arange(1, frames), 3, replace=False))
        obj = side % len(names)
        for k, (a, b) in enumerate(zip(np.r_[0, cuts], np.r_[cuts, frames], strict=True)):
            label = ["Idle", "Approach", _HOLDING[(seed + k + side) % 5], "Retreat"][k]
            labels[a:b, side] = label
            contact[a:b, side] = obj if label in _HOLDING else -1
    if runs is not None:  # explicit (side, first, last, label, object) overrides
        for side, a, b, label, obj in runs:
            labels[a:b, side], contact[a:b, side] = label, obj
    return Sequence(
        name=f"{task}_synthetic_{seed}", times=times, human=human, objects=objects,
        object_names=names, object_classes=names, contact=contact,
        skeleton=Skeleton.kit_mmm(fingers=fingers),
        fingers=rng.uniform(-0.5, 1.5, (frames, 2, 19)) if fingers else None,
        actions=labels.astype(str) if actions else None,
        table=rng.uniform(-10, 10, (frames, 3)) + [0.0, 400.0, 0.0] if table else None,
        meta={"subject": "1723", "subject_height": 1.68, "subject_mass": 62.0},
    )  # fmt: skip


def assert_round_trip(seq: Sequence, back: Sequence, precision: int = 6) -> None:
    tol = 0.5 * 10.0**-precision + 1e-12  # the written decimals, plus float64 rounding at 2 m
    np.testing.assert_array_equal(back.times, seq.times)
    for field in ("human", "objects", "fingers", "table"):
        a, b = getattr(seq, field), getattr(back, field)
        assert (a is None) == (b is None), field
        if a is not None:
            assert a.shape == b.shape and np.abs(a - b).max() <= tol, field
    np.testing.assert_array_equal(back.contact, seq.contact)
    if seq.actions is not None:
        np.testing.assert_array_equal(back.actions, seq.actions)
    assert back.object_names == seq.object_names and back.object_classes == seq.object_classes
    assert back.name == seq.name and back.contact_source == "annotation"


@pytest.mark.parametrize("task", ["Cut", "Peel", "Wipe", "Scoop"])
def test_round_trip_by_hand(tmp_path, task):
    seq = make_sequence(seed=len(task), task=task)
    back = load_recording(write_mmm(seq, tmp_path / "rec.xml"))
    assert_round_trip(seq, back)
    assert back.meta["subject"] == "1723" and back.meta["subject_mass"] == 62.0


@pytest.mark.skipif(generate_sequence is None, reason="omm_pem.data.synthetic not available yet")
@pytest.mark.parametrize("task", TASKS or ["none"])
def test_round_trip_synthetic(tmp_path, task):
    seq = generate_sequence(task, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the generator's data must be expressible exactly
        back = load_recording(write_mmm(seq, tmp_path / "rec.xml"))
    assert_round_trip(seq, back)


@settings(max_examples=8)
@given(seed=st.integers(0, 10_000), precision=st.integers(2, 8), fingers=st.booleans(),
       table=st.booleans())
def test_round_trip_precision(tmp_path_factory, seed, precision, fingers, table):
    seq = make_sequence(seed=seed, frames=12, fingers=fingers, table=table)
    path = write_mmm(seq, tmp_path_factory.mktemp("rt") / "rec.xml", precision=precision)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fingers=None warns that the file has no finger joints
        back = load_recording(path, skeleton=seq.skeleton)
    assert_round_trip(seq, back, precision)
    if precision <= 3:  # the bound is tight: the error is really there
        assert np.abs(back.human - seq.human).max() > 0.5 * 10.0 ** -(precision + 2)


def test_round_trip_without_actions_labels_hold_and_idle(tmp_path):
    seq = make_sequence(seed=4, actions=False)
    back = load_recording(write_mmm(seq, tmp_path / "rec.xml"))
    np.testing.assert_array_equal(back.contact, seq.contact)
    assert set(np.unique(back.actions)) <= {"Hold", "Idle"}


def test_writer_warns_when_contact_cannot_be_expressed(tmp_path):
    seq = make_sequence(seed=1, runs=[(1, 0, 10, "Approach", 0)])  # holding while approaching
    with pytest.warns(UserWarning, match="will not read back"):
        path = write_mmm(seq, tmp_path / "rec.xml")
    assert (load_recording(path).contact[:10, 1] == -1).all()
    seq = make_sequence(seed=1, runs=[(0, 0, 5, "Stir_fast", -1)])
    with pytest.warns(UserWarning, match="not KIT labels"):
        path = write_mmm(seq, tmp_path / "rec2.xml")
    with pytest.warns(UserWarning, match="unknown action labels"):
        assert (load_recording(path).actions[:5, 0] == "unknown").all()


def test_writer_layout_is_the_documented_one(tmp_path):
    seq = make_sequence(seed=2, task="Cut")
    root = ET.parse(write_mmm(seq, tmp_path / "rec.xml")).getroot()
    assert root.tag == "MMM" and root.get("version") == "2.0" and root.get("name") == seq.name
    motions = root.findall("Motion")
    assert [m.get("name") for m in motions] == ["1723", *seq.object_names, "kitchen_sideboard"]
    subject = motions[0]
    assert subject.find("Model").get("path").endswith("Model/Winter/mmm.xml")
    assert float(subject.findtext("Model/ModelProcessorConfig/Height")) == 1.68
    kinds = [s.get("type") for s in subject.iterfind("Sensors/Sensor")]
    assert kinds == ["ModelPose", "Kinematic", "Kinematic", "Kinematic", "MoCapMarker"]
    kin = subject.findall("Sensors/Sensor[@type='Kinematic']")
    assert [j.get("name") for j in kin[0].iterfind("Configuration/Joint")] == list(MMM_BODY_JOINTS)
    assert kin[1].find("Configuration/Joint").get("name").startswith("Right")  # raw order (A.5)
    assert kin[2].find("Configuration/Joint").get("name") == "LeftFingerJoint11z_joint"
    first = subject.find("Sensors/Sensor[@type='MoCapMarker']/Data/Measurement")
    assert [m.get("name") for m in first.iterfind("MarkerPosition")] == list(KIT_MMM_MARKERS)
    knife = root.find("Motion[@name='knife_black']")
    names = [m.get("name") for m in knife.iterfind("Sensors/Sensor/Data/Measurement/MarkerPosition")]
    assert names[:4] == list(KIT_OBJECT_MARKERS["knife_black"]) == [f"knife_black_0{i}" for i in "1234"]
    assert knife.find("Model").get("path").endswith("Objects/knife_black/knife_black.xml")
    segmentations = root.findall("Segment/Segmentation")
    assert len(segmentations) == 2
    held = [s for s in segmentations[1].iterfind("Segment") if s.find("Annotation").get("main")]
    assert held and all(float(s.get("start")) < float(s.get("end")) for s in held)


def test_writer_is_atomic(tmp_path, monkeypatch):
    seq, path = make_sequence(), tmp_path / "rec.xml"
    path.write_text("old")

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_mmm(seq, path)
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["rec.xml"]
    monkeypatch.undo()
    write_mmm(seq, path)
    assert path.read_text().startswith("<?xml") and os.listdir(tmp_path) == ["rec.xml"]


def test_writer_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="precision"):
        write_mmm(make_sequence(), tmp_path / "a.xml", precision=-1)
    seq = make_sequence()
    seq = seq.replace(objects=seq.objects[:, :, :1])
    with pytest.raises(ValueError, match="4 markers"):
        write_mmm(seq, tmp_path / "a.xml")


# -- the parser --------------------------------------------------------------------------------
def test_parser_matches_the_plain_elementtree_reference(tmp_path):
    rec = write_recording(tmp_path / "rec.xml", frames=30)
    doc, ref = parse_mmm(rec.path), parse_mmm_elementtree(rec.path)
    assert [m.name for m in doc.motions] == list(ref["motions"])
    for motion in doc.motions:
        for ours, (kind, times, names, values) in zip(motion.sensors, ref["motions"][motion.name],
                                                       strict=True):
            assert ours.kind == kind and list(ours.names) == list(names)
            np.testing.assert_array_equal(ours.times, times)
            if kind == "MoCapMarker" and values.size:  # ours maps by name; the fixture shuffles
                values = values[:, [list(names).index(n) for n in ours.names]]
            np.testing.assert_array_equal(ours.values, values.reshape(ours.values.shape))
    got = [[(s.start, s.end, s.label, s.main, s.target) for s in seg] for seg in doc.segmentations]
    assert got == ref["segmentations"]


def test_parser_reads_irregular_markers_as_nan(tmp_path):
    rec = write_recording(tmp_path / "rec.xml", frames=10, drop=(("LWTS", 3, "absent"),))
    sensor = parse_mmm(rec.path).motions[0].sensors_of("MoCapMarker")[0]
    k = sensor.names.index("LWTS")
    assert np.isnan(sensor.values[3, k]).all() and np.isfinite(np.delete(sensor.values, k, 1)).all()
    np.testing.assert_array_equal(sensor.values[4, k], rec.human[4, KIT_MMM_MARKERS.index("LWTS")])


BOMB = b"""<?xml version="1.0"?>
<!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol1 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
<!ENTITY lol2 "&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;">
<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>
<MMM version="2.0"><Motion name="&lol3;"/></MMM>"""


@pytest.mark.parametrize("text, match", [
    (BOMB, "forbidden.*DTDForbidden"),
    (b'<!DOCTYPE MMM SYSTEM "http://example.invalid/x.dtd"><MMM/>', "forbidden"),
    (b"", "no element found"),
    (b"<Foo/>", "root element is <Foo>"),
    (b'<MMM>\n<Motion name="a">\n<Sensors></Motion>\n</MMM>', r"mismatched tag.*\(line 3\)"),
    (b'<MMM><Motion type="object"/></MMM>', "Motion has no name"),
])  # fmt: skip
def test_parser_rejects_bad_documents(tmp_path, text, match):
    path = tmp_path / "bad.xml"
    path.write_bytes(text)
    t0 = time.perf_counter()
    with pytest.raises(MMMFormatError, match=match) as info:
        parse_mmm(path)
    assert str(path) in str(info.value) and time.perf_counter() - t0 < 5.0  # no expansion


@pytest.mark.parametrize("old, new, match", [
    ('timestep="0.03"', 'timestep="soon"', "timestep='soon'"),
    ('timestep="0.03"', 'timestep="0.01"', "increase strictly"),
    ('<RootPosition>', '<RootPosition>1 ', "holds 4 numbers, expected 3"),
    ('<JointPosition>0.01 ', '<JointPosition>nan ', "JointPosition> holds NaN"),
    ('<JointPosition>0.01 ', '<JointPosition>x ', "not numeric"),
    ('<MarkerPosition name="C7">', '<MarkerPosition>', "no name attribute"),
    ('<Segment end="0.09"', '<Segment end="later"', "expected seconds"),
])  # fmt: skip
def test_parser_names_the_bad_element(tmp_path, old, new, match):
    rec = write_recording(tmp_path / "rec.xml", frames=30)
    text = rec.path.read_text()
    assert old in text
    rec.path.write_text(text.replace(old, new, 1))
    with pytest.raises(MMMFormatError, match=match) as info:
        parse_mmm(rec.path)
    assert str(rec.path) in str(info.value) and info.value.line is not None


def test_benchmark_reports_both_speeds(tmp_path):
    rec = write_recording(tmp_path / "rec.xml", frames=20)
    result = benchmark_parse(rec.path, repeat=1)
    assert set(result) >= {"mmm_parse_mb_per_s", "elementtree_parse_mb_per_s", "speedup"}
    assert all(v > 0 for v in result.values())


def test_parser_reads_any_well_formed_spelling(tmp_path):
    """Comments, CDATA, character references, single quotes and unknown sensors are all XML."""
    text = """<?xml version='1.0'?>
<!-- written by hand -->
<MMM version='2.0' name='odd &amp; end'>
  <Motion name='box' type='object'>
    <Model path='/x/Model/Objects/box/box.xml'/>
    <Sensors>
      <Sensor type='Force' version='1.0'><Data><Measurement timestep='0'><F>1</F></Measurement></Data></Sensor>
      <Sensor type='MoCapMarker' version='1.0'><Configuration/><Data>
        <Measurement timestep='0'><MarkerPosition name='a'><![CDATA[1 2 3]]></MarkerPosition><!-- c -->
          <MarkerPosition name='b'>4&#32;5 6</MarkerPosition></Measurement>
        <Measurement timestep='0.5'><MarkerPosition name='b'>7 8 9</MarkerPosition></Measurement>
      </Data></Sensor>
    </Sensors>
  </Motion>
</MMM>"""
    path = tmp_path / "odd.xml"
    path.write_text(text)
    doc = parse_mmm(path)
    assert doc.name == "odd & end" and doc.segmentations is None
    (sensor,) = doc.motions[0].sensors  # the Force sensor is skipped
    assert sensor.names == ("a", "b") and sensor.times.tolist() == [0.0, 0.5]
    np.testing.assert_array_equal(sensor.values[0], [[1, 2, 3], [4, 5, 6]])
    assert np.isnan(sensor.values[1, 0]).all() and sensor.values[1, 1].tolist() == [7, 8, 9]


def _same_document(a, b) -> None:
    assert (a.path, a.name, a.version, a.segmentations) == (b.path, b.name, b.version, b.segmentations)
    assert len(a.motions) == len(b.motions)
    for m, n in zip(a.motions, b.motions, strict=True):
        assert (m.name, m.type, m.model_path, m.processor) == (n.name, n.type, n.model_path, n.processor)
        for s, t in zip(m.sensors, n.sensors, strict=True):
            assert (s.kind, s.names) == (t.kind, t.names)
            np.testing.assert_array_equal(s.times, t.times)
            np.testing.assert_array_equal(s.values, t.values)  # NaN where a marker is absent, in both


@pytest.mark.parametrize("drop", [(), (("LWTS", 3, "absent"), ("RWTS", 5, "absent"))])
def test_fast_marker_path_reads_what_the_element_by_element_path_reads(tmp_path, drop):
    """MoCapMarker measurements read by bracketing each marker's text (the fast path) give the
    same document as reading every MarkerPosition element by its own handlers."""
    from omm_pem.data.mmm import _parse

    rec = write_recording(tmp_path / "rec.xml", frames=25, drop=drop)
    _same_document(_parse(str(rec.path), fast_markers=True), _parse(str(rec.path), fast_markers=False))


@pytest.mark.parametrize("old, new", [
    ('<MarkerPosition name="C7">', '<Quality>1</Quality><MarkerPosition name="C7">'),  # another element
    ('<MarkerPosition name="C7">', '<MarkerPosition name="C7"><b/>'),  # an element inside a marker
])  # fmt: skip
def test_an_irregular_marker_measurement_is_read_element_by_element(tmp_path, old, new):
    from omm_pem.data.mmm import _Irregular, _parse

    rec = write_recording(tmp_path / "rec.xml", frames=12)
    text = rec.path.read_text()
    assert old in text
    rec.path.write_text(text.replace(old, new, 1))
    with pytest.raises(_Irregular):
        _parse(str(rec.path), fast_markers=True)
    _same_document(parse_mmm(rec.path), _parse(str(rec.path), fast_markers=False))
    sensor = parse_mmm(rec.path).motions[0].sensors_of("MoCapMarker")[0]
    assert np.isfinite(sensor.values).all()  # the extra element is ignored, as it always was


def test_a_value_text_may_spread_over_lines(tmp_path):
    """XML allows any whitespace between the numbers of a value, line breaks included."""
    rec = write_recording(tmp_path / "rec.xml", frames=6)
    text = rec.path.read_text()
    start = text.index("<JointPosition>") + len("<JointPosition>")
    end = text.index("</JointPosition>", start)
    numbers = text[start:end].split()
    text = text[:start] + "\n  ".join(numbers) + "\n" + text[end:]
    rec.path.write_text(text)
    kinematic = parse_mmm(rec.path).motions[0].sensors_of("Kinematic")[0]
    np.testing.assert_array_equal(kinematic.values[0], np.array(numbers, dtype=np.float64))
