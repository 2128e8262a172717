"""Small KIT MoCap recordings written from a template of the documented layout.

The template follows ``data_formats.md`` A.3–A.7 directly and shares no code with
``omm_pem.data.mmm_writer``, so the loader is tested against the document rather than against our
own writer. It differs from the writer where the format leaves room: two-space indentation,
attributes in another order, numbers with 6 significant digits (as the KIT files have them), raw
Kinematic order body / right hand / left hand, object markers shuffled, table markers optional.

One scene, in percent of the recording: the right hand approaches the knife (0–20), grasps it
(20–30), carries it 300 mm along x (30–70), puts it down (70–80) and retreats (80–100); the left
hand idles; the cucumber and the board never move. 100 frames at 100 Hz is one second.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omm_pem.skeleton import KIT_FINGER_JOINTS, KIT_MMM_MARKERS

__all__ = ["Recording", "write_recording", "BODY_JOINTS", "FIXTURE_OBJECTS", "KNIFE", "PHASES"]

#: A.5: the 44 body joints in raw order.
BODY_JOINTS = [f"{n}_joint" for n in (
    "BLNx BLNy BLNz BPx BPy BPz BTx BTy BTz BUNx BUNy BUNz LAx LAy LAz LEx LEz LHx LHy LHz LKx "
    "LSx LSy LSz LWx LWy LFx LMrot RAx RAy RAz REx REz RHx RHy RHz RKx RSx RSy RSz RWx RWy RFx "
    "RMrot").split()]
#: A.6: the documented marker names of the fixture's objects and of the table.
FIXTURE_OBJECTS = {
    "cucumber_attachment": ["ca_01", "ca_02", "ca_03", "ca_04"],
    "cutting_board_small": ["cbs_01", "cbs_02", "cbs_03", "cbs_04"],
    "knife_black": ["knife_black_01", "knife_black_02", "knife_black_03", "knife_black_04"],
}
TABLE_MARKERS = ["ks_01", "ks_02", "ks_03", "ks_04"]
KNIFE = 2  # index of knife_black in the default object order
#: (start in percent of the frames, label) of the right hand's segments; the left hand idles.
PHASES = [(0, "Approach"), (20, "Hold"), (30, "Move"), (70, "Place"), (80, "Retreat")]
_RIGHT_HAND = ["RHPS", "RHTS", "RIFD", "RWPS", "RWTS"]
_KNIFE_REST = np.array([500.0, -250.0, 900.0])


def _g(x: np.ndarray) -> np.ndarray:
    """Values as the file holds them: 6 significant digits."""
    return np.vectorize(lambda v: float(f"{v:.6g}"))(x)


@dataclass
class Recording:
    """What a fixture file holds, as the loader should return it."""

    path: Path
    times: np.ndarray
    human: np.ndarray  # (T, 53, 3) in KIT_MMM_MARKERS order
    fingers: np.ndarray  # (T, 2, 19) [left, right]
    objects: np.ndarray  # (T, N, 4, 3) in FIXTURE_OBJECTS marker order
    object_names: list[str]
    table: np.ndarray  # (T, 3)
    contact: np.ndarray  # (T, 2)
    actions: np.ndarray  # (T, 2)


def _scene(frames: int, rate: float, seed: int):
    rng = np.random.default_rng(seed)
    times = np.arange(frames) / rate
    human = np.tile(rng.uniform([-200, -300, 50], [200, 300, 1700], size=(53, 3)), (frames, 1, 1))
    human += np.sin(times * 3.0)[:, None, None] * 2.0  # a little sway
    t = np.arange(frames) * 100.0 / frames  # percent of the recording
    grip = _KNIFE_REST + [0.0, 0.0, 60.0]
    carry = np.clip((t - 30) / 40.0, 0.0, 1.0)[:, None] * [300.0, 0.0, 0.0]
    knife = _KNIFE_REST + carry  # moves only during frames 30..69
    hand = grip + carry
    approach = np.clip((20 - t) / 20.0, 0.0, 1.0)[:, None] * [0.0, -400.0, 200.0]
    retreat = np.clip((t - 80) / 20.0, 0.0, 1.0)[:, None] * [0.0, -400.0, 200.0]
    hand = hand + approach + retreat
    for k, m in enumerate(_RIGHT_HAND):
        human[:, KIT_MMM_MARKERS.index(m)] = hand + [0.0, 0.0, 0.0 + 8.0 * k] + (k - 2) * 12.0
    rest = {"cucumber_attachment": [400.0, 100.0, 900.0], "cutting_board_small": [450.0, 50.0, 880.0]}
    offsets = np.array([[60.0, 10, 0], [-60.0, 10, 0], [0, -12.0, 5], [20.0, 0, -8]])
    objects = {n: np.tile(np.array(p) + offsets, (frames, 1, 1)) for n, p in rest.items()}
    objects["knife_black"] = knife[:, None] + offsets
    fingers = rng.uniform(-0.2, 1.2, size=(1, 2, 19)) + np.sin(times)[:, None, None] * 0.1
    return times, human, objects, fingers


def write_recording(
    path: str | Path,
    *,
    subject: str = "1480",
    frames: int = 100,
    rate: float = 100.0,
    objects: tuple[str, ...] = tuple(FIXTURE_OBJECTS),
    segments: bool = True,
    right_segments: list[tuple[int, str, str | None]] | None = None,
    drop: tuple[tuple[str, int, str], ...] = (),
    hand_order: tuple[str, ...] = ("Right", "Left"),
    table_markers: bool = True,
    object_marker_names: dict[str, list[str]] | None = None,
    extra_subject_marker: str | None = None,
    seed: int = 0,
) -> Recording:
    """Write one fixture file and return what it holds.

    Args:
        path: where to write.
        subject: the subject Motion's name (any id).
        frames, rate: T and the capture rate (Hz).
        objects: which objects the file holds, in Motion order.
        segments: write the ``Segment`` block.
        right_segments: the right hand's segments as (first frame, label, main) instead of the
            default story; ``main=None`` writes no ``main`` attribute.
        drop: (marker, frame, how) with how ``"absent"``, ``"nan"`` or ``"zero"``: a dropped
            subject marker sample, as Vicon data has them.
        hand_order: order of the two hand Kinematic sensors after the body sensor.
        table_markers: write the table's four markers (else an empty MoCapMarker sensor).
        object_marker_names: per object, marker names to write instead of the documented ones.
        extra_subject_marker: a 54th, unknown, marker on the subject.
    """
    path = Path(path)
    times, human, objs, fingers = _scene(frames, rate, seed)
    table = np.tile([0.0, 400.0, 0.0], (frames, 1)) + np.sin(times)[:, None] * [0.5, 0.0, 0.0]
    human, fingers, table = _g(human), _g(fingers), _g(table)
    objs = {n: _g(v) for n, v in objs.items()}
    stamps = [f"{t:.6g}" for t in times]
    rng = np.random.default_rng(seed + 1)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', f'<MMM name="fixture_{subject}" version="2.0">']

    def sensor(kind: str, config: list[str], rows: list[list[str]]) -> None:
        lines.append(f'      <Sensor version="1.0" type="{kind}">')
        lines.extend(["        <Configuration>", *config, "        </Configuration>"]
                     if config else ["        <Configuration/>"])
        lines.append("        <Data>")
        for stamp, children in zip(stamps, rows, strict=True):
            lines.append(f'          <Measurement timestep="{stamp}">')
            lines.extend(f"            {c}" for c in children)
            lines.append("          </Measurement>")
        lines.extend(["        </Data>", "      </Sensor>"])

    def pose(position: np.ndarray) -> list[list[str]]:
        return [[f"<RootPosition>{_num(p)}</RootPosition>", "<RootRotation>0 0 0.5</RootRotation>"]
                for p in position]

    def markers(names: list[str], values: np.ndarray, order: list[int]) -> list[list[str]]:
        return [[f'<MarkerPosition name="{names[m]}">{_num(values[t, m])}</MarkerPosition>'
                 for m in order] for t in range(frames)]

    # subject (A.4): ModelPose, Kinematic x3, MoCapMarker with the 53 markers in alphabetical order
    lines += [f'  <Motion synchronized="true" type="object" name="{subject}">',
              '    <Model path="/home/user/MMMTools/data/Model/Winter/mmm.xml">',
              '      <ModelProcessorConfig type="Winter">', "        <Height>1.68</Height>",
              "        <Mass>62</Mass>", "        <HandLength>18</HandLength>",
              "      </ModelProcessorConfig>", "    </Model>", "    <Sensors>"]
    sensor("ModelPose", [], pose(human[:, :4].mean(1)))
    joints = [f'          <Joint name="{j}"/>' for j in BODY_JOINTS]
    sensor("Kinematic", joints, [[f"<JointPosition>{' '.join(['0.01'] * 44)}</JointPosition>"]] * frames)
    for hand in hand_order:
        side = ("Left", "Right").index(hand)
        joints = [f'          <Joint name="{hand}FingerJoint{c}_joint"/>' for c in KIT_FINGER_JOINTS]
        sensor("Kinematic", joints, [[f"<JointPosition>{_num(f)}</JointPosition>"]
                                     for f in fingers[:, side]])
    names = list(KIT_MMM_MARKERS)
    rows = markers(names, human, list(range(53)))
    for marker, frame, how in drop:
        k = names.index(marker)
        if how == "absent":
            rows[frame] = [r for r in rows[frame] if f'name="{marker}"' not in r]
        else:
            value = "nan nan nan" if how == "nan" else "0 0 0"
            rows[frame][k] = f'<MarkerPosition name="{marker}">{value}</MarkerPosition>'
    if extra_subject_marker:
        for row in rows:
            row.append(f'<MarkerPosition name="{extra_subject_marker}">1 2 3</MarkerPosition>')
    sensor("MoCapMarker", [], rows)
    lines += ["    </Sensors>", "  </Motion>"]
    # objects (A.6): ModelPose + 4 markers, written in a shuffled order
    for name in objects:
        marker_names = (object_marker_names or {}).get(name, FIXTURE_OBJECTS[name])
        variant = "cucumber_cut" if name == "cucumber_attachment" else name
        lines += [f'  <Motion name="{name}" type="object" synchronized="true">',
                  f'    <Model path="/home/user/MMMTools/data/Model/Objects/{name}/{variant}.xml"/>',
                  "    <Sensors>"]
        sensor("ModelPose", [], pose(objs[name].mean(1)))
        sensor("MoCapMarker", [], markers(marker_names, objs[name], list(rng.permutation(4))))
        lines += ["    </Sensors>", "  </Motion>"]
    # table (A.4): root position; markers optional
    lines += ['  <Motion name="kitchen_sideboard" type="object" synchronized="true">',
              '    <Model path="/home/user/MMMTools/data/Model/Objects/kitchen_sideboard/'
              'kitchen_sideboard.xml"/>', "    <Sensors>"]
    sensor("ModelPose", [], pose(table))
    if table_markers:
        corners = table[:, None] + np.array([[-700, -300, 880], [700, -300, 880], [700, 300, 880],
                                             [-700, 300, 880.0]])
        sensor("MoCapMarker", [], markers(TABLE_MARKERS, corners, [0, 1, 2, 3]))
    else:
        lines += ['      <Sensor type="MoCapMarker" version="1.0">', "        <Configuration/>",
                  "        <Data/>", "      </Sensor>"]
    lines += ["    </Sensors>", "  </Motion>"]

    story = right_segments or [(round(p * frames / 100), lab,
                                "knife_black" if lab in ("Hold", "Move", "Place") else None)
                               for p, lab in PHASES]
    contact = np.full((frames, 2), -1)
    actions = np.full((frames, 2), "Idle", dtype=object)
    bounds = [f for f, _, _ in story] + [frames]
    for (first, label, main), last in zip(story, bounds[1:], strict=True):
        actions[first:last, 1] = label
        held = main in objects and label not in ("Idle", "Approach", "Retreat")
        contact[first:last, 1] = objects.index(main) if held else -1
    if segments:  # A.7: left hand first, then right; start <= t < end in seconds
        end = f"{times[-1] + 1.0 / rate:.6g}"
        lines += ["  <Segment>", "    <Segmentation>", f'      <Segment start="0" end="{end}">',
                  "        <Annotation>Idle</Annotation>", "      </Segment>", "    </Segmentation>",
                  "    <Segmentation>"]
        for (first, label, main), last in zip(story, bounds[1:], strict=True):
            stop = stamps[last] if last < frames else end
            attr = f' main="{main}"' if main else ""
            lines += [f'      <Segment end="{stop}" start="{stamps[first]}">',
                      f"        <Annotation{attr} target=\"knife_black\">{label}</Annotation>",
                      "      </Segment>"]
        lines += ["    </Segmentation>", "  </Segment>"]
    lines.append("</MMM>")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return Recording(path=path, times=np.array([float(s) for s in stamps]), human=human,
                     fingers=fingers, objects=np.stack([objs[n] for n in objects], axis=1),
                     object_names=list(objects), table=table, contact=contact,
                     actions=actions.astype(str))


def _num(values) -> str:
    return " ".join(f"{v:.6g}" for v in np.ravel(values))
