"""A fast, defused parser for MMM 2.0 motion files (the KIT Bimanual Manipulation dataset).

The layout is that of ``data_formats.md`` A.3: ``MMM/Motion/Sensors/Sensor/Data/Measurement`` per
subject, object and table, and ``MMM/Segment/Segmentation/Segment/Annotation`` per hand. The
parser turns a file into raw arrays (:class:`MMMDocument`); what they mean is the loader's business
(:mod:`omm_pem.data.kit_mocap`).

How it stays safe and fast:

- **Safety.** The file is read by expat with ``defusedxml``'s handlers installed (the bound
  methods of :class:`defusedxml.ElementTree.DefusedXMLParser`): a document type declaration, and
  with it any entity declaration (the "billion laughs" bomb) or external reference, raises
  before anything is expanded. MMM files have no DTD.
- **Speed.** Expat calls plain Python handlers that only record names, timesteps and the value
  texts; no element tree is built, so neither element objects nor the garbage collector's passes
  over them cost anything. Inside a MoCapMarker measurement (most of a file's elements) lighter
  handlers bracket each marker's text in one string per sensor instead of collecting it element
  by element; anything else inside such a measurement makes :func:`parse_mmm` read the file
  again the exact way, element by element (both give the same document, ``tests/test_mmm.py``).
  Numbers are converted in bulk, one :func:`numpy.loadtxt` call per sensor over all its value
  texts, never one Python ``float`` per value. Each ``Sensor`` is
  converted when it ends. :func:`benchmark_parse` measures this against
  ``xml.etree.ElementTree.parse`` followed by a plain per-element extraction.
"""

from __future__ import annotations

import os
import pyexpat
import re
import time
import xml.etree.ElementTree as ET

import defusedxml
import defusedxml.ElementTree as DET
import numpy as np

from .mmm_document import MMMDocument, MMMFormatError, MMMMotion, MMMSegment, MMMSensor
from .mmm_values import ValueTextError, check_finite, read_markers, read_rows, read_times

__all__ = [
    "MMMFormatError",
    "MMMSensor",
    "MMMMotion",
    "MMMSegment",
    "MMMDocument",
    "parse_mmm",
    "benchmark_parse",
    "parse_mmm_elementtree",
    "SENSOR_TYPES",
]

#: The sensor types the parser reads; others are skipped.
SENSOR_TYPES = ("ModelPose", "Kinematic", "MoCapMarker")
_CHUNK = 1 << 20
_MARKER_TEXT = re.compile("\0([^\1]*)\1")


def parse_mmm(path: str | os.PathLike) -> MMMDocument:
    """Parse an MMM 2.0 file into raw arrays.

    Args:
        path: the ``.xml`` file.

    Returns:
        MMMDocument: every Motion with its ModelPose, Kinematic and MoCapMarker sensors, and the
        per-hand segmentations (``data_formats.md`` A.3–A.7). Units are the file's (mm, rad, s).

    Raises:
        MMMFormatError: naming the file, and the element and line where known, for unreadable,
            truncated or malformed XML, a DTD or entity declaration (``defusedxml``), a root other
            than ``MMM``, missing or non-numeric values, or times that do not increase.

    Example:
        >>> doc = parse_mmm("Cut1_c_0_05cm_01.xml")  # doctest: +SKIP
        >>> [m.name for m in doc.motions]  # doctest: +SKIP
        ['1480', 'cucumber_attachment', 'cutting_board_small', 'knife_black', 'kitchen_sideboard']
    """
    path = str(path)
    try:
        return _parse(path, fast_markers=True)
    except _Irregular:  # something the fast marker path does not read exactly: read element by element
        return _parse(path, fast_markers=False)


class _Irregular(Exception):
    """A MoCapMarker measurement holds more than MarkerPosition elements with number texts."""


def _parse(path: str, fast_markers: bool) -> MMMDocument:
    parser = pyexpat.ParserCreate()
    defused = DET.XMLParser(forbid_dtd=True)  # only its handlers are used
    parser.StartDoctypeDeclHandler = defused.defused_start_doctype_decl
    parser.EntityDeclHandler = defused.defused_entity_decl
    parser.UnparsedEntityDeclHandler = defused.defused_unparsed_entity_decl
    parser.ExternalEntityRefHandler = defused.defused_external_entity_ref_handler
    parser.buffer_text = True
    handler = _Handler(path, parser, fast_markers)
    parser.StartElementHandler, parser.EndElementHandler = handler.start, handler.end
    try:
        with open(path, "rb") as fh:
            while chunk := fh.read(_CHUNK):
                parser.Parse(chunk, False)
            parser.Parse(b"", True)
    except pyexpat.ExpatError as exc:
        raise MMMFormatError(path, f"malformed or truncated XML: {pyexpat.ErrorString(exc.code)}, "
                             f"column {exc.offset}", line=exc.lineno) from None
    except defusedxml.DefusedXmlException as exc:
        raise MMMFormatError(path, "document type, entity and external-reference declarations are "
                             f"forbidden in MMM files; refusing to parse ({exc!s})",
                             line=parser.CurrentLineNumber) from None
    except OSError as exc:
        raise MMMFormatError(path, f"cannot read the file ({exc})") from None
    return handler.document()


class _Sensor:
    """Names, timesteps and value texts of one Sensor while it is being read."""

    def __init__(self, kind: str | None, where: str) -> None:
        self.kind, self.where = kind, where
        self.stamps: list[str | None] = []
        self.lines: list[int] = []
        self.joints: list[str] = []
        self.names: list[str | None] = []  # MoCapMarker: one per MarkerPosition
        self.offsets: list[int] = []  # MoCapMarker: index of each measurement's first marker
        self.marker_text: list[str] = []  # MoCapMarker, fast path: "\0" text "\1" per marker
        self.leaves: dict[str, list[str | None]] = {
            "ModelPose": {"RootPosition": [], "RootRotation": []},
            "Kinematic": {"JointPosition": []},
            "MoCapMarker": {"MarkerPosition": []},
        }.get(kind or "", {})

    def at(self, i: int) -> tuple[str, int | None]:
        return f"{self.where}/Measurement timestep={self.stamps[i]}", self.lines[i]

    def finish(self, path: str) -> MMMSensor | None:
        if self.kind not in SENSOR_TYPES:
            return None
        try:
            times = read_times(self.stamps)
            if self.kind == "MoCapMarker":
                if self.marker_text:  # the fast path's bracketed texts, in document order
                    self.leaves["MarkerPosition"] = _MARKER_TEXT.findall("".join(self.marker_text))
                names, values = read_markers(self.names, self.offsets, self.leaves["MarkerPosition"])
                return MMMSensor(self.kind, times, names, values)
            if self.kind == "ModelPose":
                values = np.stack([read_rows(self.leaves[t], 3, t)
                                   for t in ("RootPosition", "RootRotation")], axis=1)  # (T, 2, 3)
                check_finite(values, "RootPosition/RootRotation")
                return MMMSensor(self.kind, times, (), values)
            if not self.joints:
                raise MMMFormatError(path, "a Kinematic sensor needs Configuration/Joint elements",
                                     element=self.where)
            values = read_rows(self.leaves["JointPosition"], len(self.joints), "JointPosition")
            check_finite(values, "JointPosition")
            return MMMSensor(self.kind, times, tuple(self.joints), values)
        except ValueTextError as exc:
            k = exc.index
            if exc.of != "marker":
                raise MMMFormatError(path, str(exc), *self.at(k)) from None
            frame = int(np.searchsorted(self.offsets, k, side="right")) - 1
            where, line = self.at(frame)
            raise MMMFormatError(path, str(exc), f"{where}/MarkerPosition {self.names[k]!r}",
                                 line) from None


class _Handler:
    """Expat callbacks. The element path is tracked in ``stack``; the text of a value element is
    collected only while it is open (the character-data handler is switched on for it alone), or,
    on the fast marker path, for a whole MoCapMarker measurement with each marker's text bracketed."""

    def __init__(self, path: str, parser, fast_markers: bool = False) -> None:
        self.path, self.parser, self.fast_markers = path, parser, fast_markers
        self.stack: list[str] = []
        self.buf: list[str] = []
        self.text_depth = 0  # depth of the element whose text is being collected
        self.meas_depth = 0  # depth of the open Measurement
        self.in_marker = False  # fast marker path: a MarkerPosition is open
        self.root: dict[str, str] | None = None
        self.motion: dict | None = None
        self.sensor: _Sensor | None = None
        self.motions: list[MMMMotion] = []
        self.segmentations: list[list[MMMSegment]] | None = None
        self.segment: dict | None = None

    def _collect_text(self, depth: int) -> None:
        self.buf.clear()
        self.text_depth = depth
        self.parser.CharacterDataHandler = self.buf.append

    def _error(self, message: str, element: str | None = None) -> MMMFormatError:
        return MMMFormatError(self.path, message, element or "/".join(self.stack),
                              self.parser.CurrentLineNumber)

    def start(self, tag: str, attrs: dict[str, str]) -> None:
        stack = self.stack
        stack.append(tag)
        depth = len(stack)
        if depth == self.meas_depth + 1 and self.meas_depth:  # a value element: the hot path
            sensor = self.sensor
            texts = sensor.leaves.get(tag)
            if texts is not None:
                if tag == "MarkerPosition":
                    sensor.names.append(attrs.get("name"))
                    texts.append(None)
                elif texts[-1] is not None:
                    raise self._error(f"a second <{tag}> in one measurement", sensor.at(-1)[0])
                self.buf.clear()  # inlined _collect_text: this runs once per value element
                self.text_depth = depth
                self.parser.CharacterDataHandler = self.buf.append
        elif depth == 1:
            if tag != "MMM":
                raise self._error(f"the root element is <{tag}>, expected <MMM>")
            self.root = attrs
        elif depth == 2 and tag == "Motion":
            if "name" not in attrs:
                raise self._error("a Motion has no name attribute")
            self.motion = {"name": attrs["name"], "type": attrs.get("type"), "model": None,
                           "processor": {}, "sensors": []}
        elif self.motion is not None:
            self._motion_start(tag, attrs, depth)
        elif depth == 2 and tag == "Segment":
            self.segmentations = self.segmentations or []
        elif self.segmentations is not None and stack[1] == "Segment":
            self._segment_start(tag, attrs, depth)

    def _motion_start(self, tag: str, attrs: dict[str, str], depth: int) -> None:
        stack, sensor = self.stack, self.sensor
        if depth == 6 and tag == "Measurement" and sensor is not None and stack[4] == "Data":
            sensor.stamps.append(attrs.get("timestep"))
            sensor.lines.append(self.parser.CurrentLineNumber)
            sensor.offsets.append(len(sensor.names))
            if sensor.kind != "MoCapMarker":
                for texts in sensor.leaves.values():
                    texts.append(None)
            self.meas_depth = depth
            if sensor.kind == "MoCapMarker" and self.fast_markers:  # see _marker_start
                self.parser.StartElementHandler, self.parser.EndElementHandler = self._marker_start, self._marker_end
                self.parser.CharacterDataHandler = sensor.marker_text.append
        elif depth == 4 and tag == "Sensor" and stack[2] == "Sensors":
            count = len(self.motion["sensors"]) + 1
            where = f"Motion {self.motion['name']!r}/Sensor #{count} {attrs.get('type')}"
            self.sensor = _Sensor(attrs.get("type"), where)
        elif depth == 6 and tag == "Joint" and sensor is not None and stack[4] == "Configuration":
            if not attrs.get("name"):
                raise self._error("a Kinematic Joint has no name attribute")
            sensor.joints.append(attrs["name"])
        elif depth == 3 and tag == "Model":
            self.motion["model"] = attrs.get("path")
        elif depth == 5 and stack[3] == "ModelProcessorConfig" and stack[2] == "Model":
            self._collect_text(depth)

    def _segment_start(self, tag: str, attrs: dict[str, str], depth: int) -> None:
        if depth == 3 and tag == "Segmentation":
            self.segmentations.append([])
        elif depth == 4 and tag == "Segment" and self.stack[2] == "Segmentation":
            self.segment = {"start": attrs.get("start"), "end": attrs.get("end"), "label": None,
                            "line": self.parser.CurrentLineNumber}
        elif depth == 5 and tag == "Annotation" and self.segment is not None:
            if self.segment["label"] is None:  # the first Annotation counts
                self.segment.update(main=attrs.get("main"), target=attrs.get("target"))
                self._collect_text(depth)

    # -- the fast marker path --------------------------------------------------------------------
    # A MoCapMarker Measurement holds one MarkerPosition per marker, ~70 % of a file's elements.
    # Inside one, these two handlers only record each marker's name and bracket its text with
    # "\0" … "\1" (characters XML cannot hold) in one text per sensor; the texts are cut out of it
    # when the sensor ends (_Sensor.finish). Anything else inside such a Measurement raises
    # _Irregular, and parse_mmm reads the file again element by element.
    def _marker_start(self, tag: str, attrs: dict[str, str]) -> None:
        if self.in_marker or tag != "MarkerPosition":
            raise _Irregular(tag)
        self.in_marker = True
        self.sensor.names.append(attrs.get("name"))
        self.sensor.marker_text.append("\0")

    def _marker_end(self, tag: str) -> None:
        if self.in_marker:  # </MarkerPosition>
            self.in_marker = False
            self.sensor.marker_text.append("\1")
            return
        self.stack.pop()  # </Measurement>
        self.meas_depth = 0
        self.parser.CharacterDataHandler = None
        self.parser.StartElementHandler, self.parser.EndElementHandler = self.start, self.end

    def end(self, tag: str) -> None:
        stack = self.stack
        depth = len(stack)
        stack.pop()
        if depth == self.text_depth:
            self.parser.CharacterDataHandler = None
            self.text_depth = 0
            text = "".join(self.buf)
            if self.meas_depth:
                self.sensor.leaves[tag][-1] = text
            elif self.segment is not None:
                self.segment["label"] = text.strip()
            else:
                try:  # subject metadata (A.9); a non-numeric entry is not worth rejecting the file
                    self.motion["processor"][tag] = float(text)
                except ValueError:
                    pass
        elif depth == self.meas_depth:
            self.meas_depth = 0
        elif depth == 4 and self.sensor is not None and tag == "Sensor":
            sensor = self.sensor.finish(self.path)
            if sensor is not None:
                self.motion["sensors"].append(sensor)
            self.sensor = None
        elif depth == 2 and tag == "Motion":
            m = self.motion
            self.motions.append(MMMMotion(m["name"], m["type"], m["model"], m["processor"],
                                          tuple(m["sensors"])))
            self.motion = None
        elif depth == 4 and self.segment is not None and tag == "Segment":
            self.segmentations[-1].append(_segment(self.segment, self.path, "/".join(stack)))
            self.segment = None

    def document(self) -> MMMDocument:
        root = self.root or {}
        segs = None if self.segmentations is None else tuple(tuple(s) for s in self.segmentations)
        return MMMDocument(self.path, root.get("name"), root.get("version"), tuple(self.motions),
                           segs)


def _segment(seg: dict, path: str, where: str) -> MMMSegment:
    where, line = f"{where}/Segment", seg["line"]
    try:
        start, end = float(seg["start"]), float(seg["end"])
    except (TypeError, ValueError):
        raise MMMFormatError(path, f"Segment start={seg['start']!r} end={seg['end']!r}; expected "
                             "seconds", where, line) from None
    if not (np.isfinite(start) and np.isfinite(end)) or end < start:
        raise MMMFormatError(path, f"Segment start={start} end={end}; expected finite seconds "
                             "with start <= end", where, line)
    if seg["label"] is None:
        raise MMMFormatError(path, "a Segment has no Annotation", where, line)
    return MMMSegment(start, end, seg["label"], seg.get("main"), seg.get("target"))


def parse_mmm_elementtree(path: str | os.PathLike) -> dict:
    """The plain reference: ``xml.etree.ElementTree.parse`` and one Python float per value.

    It extracts the same content as :func:`parse_mmm` (times, values and names of every sensor,
    the segmentations) the way a straightforward script does, element by element. It is *not*
    defused and is here only as the benchmark's baseline; use :func:`parse_mmm`.
    """
    root = ET.parse(path).getroot()
    motions = {}
    for motion in root.iterfind("Motion"):
        sensors = []
        for sensor in motion.iterfind("Sensors/Sensor"):
            kind = sensor.get("type")
            times, values, names = [], [], []
            for m in sensor.iterfind("Data/Measurement"):
                times.append(float(m.get("timestep")))
                if kind == "ModelPose":
                    values.append([[float(x) for x in m.find(tag).text.split()]
                                   for tag in ("RootPosition", "RootRotation")])
                elif kind == "Kinematic":
                    values.append([float(x) for x in m.find("JointPosition").text.split()])
                elif kind == "MoCapMarker":
                    markers = m.findall("MarkerPosition")
                    names = [mk.get("name") for mk in markers]
                    values.append([[float(x) for x in mk.text.split()] for mk in markers])
            if kind == "Kinematic":
                names = [j.get("name") for j in sensor.iterfind("Configuration/Joint")]
            sensors.append((kind, np.array(times), names, np.array(values)))
        motions[motion.get("name")] = sensors
    segmentations = [[(float(s.get("start")), float(s.get("end")), s.find("Annotation").text,
                       s.find("Annotation").get("main"), s.find("Annotation").get("target"))
                      for s in seg.iterfind("Segment")]
                     for seg in root.iterfind("Segment/Segmentation")]
    return {"motions": motions, "segmentations": segmentations}


def benchmark_parse(path: str | os.PathLike, repeat: int = 3) -> dict[str, float]:
    """Parsing speed of :func:`parse_mmm` and of the plain ElementTree reference on one file.

    Args:
        path: an MMM file.
        repeat (int): timed runs of each, alternating between the two so that a change in the
            machine's load affects both alike; the fastest run of each counts.

    Returns:
        dict: ``mmm_parse_mb_per_s``, ``elementtree_parse_mb_per_s``, ``speedup`` (their ratio),
        ``file_mb`` (MB = 10**6 bytes).
    """
    size_mb = os.path.getsize(path) / 1e6
    best = {parse_mmm: float("inf"), parse_mmm_elementtree: float("inf")}
    for _ in range(max(1, repeat)):
        for fn in best:
            t0 = time.perf_counter()
            fn(path)
            best[fn] = min(best[fn], time.perf_counter() - t0)
    fast, plain = best[parse_mmm], best[parse_mmm_elementtree]
    return {"mmm_parse_mb_per_s": size_mb / fast, "elementtree_parse_mb_per_s": size_mb / plain,
            "speedup": plain / fast, "file_mb": size_mb}
