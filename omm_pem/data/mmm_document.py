"""The parsed form of an MMM 2.0 file: Motions, their sensors' arrays, and the segmentations.

:func:`omm_pem.data.mmm.parse_mmm` produces an :class:`MMMDocument`; the element names follow
``data_formats.md`` A.3. Units are the file's: mm, rad, s.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

__all__ = ["MMMFormatError", "MMMSensor", "MMMMotion", "MMMSegment", "MMMDocument"]


class MMMFormatError(ValueError):
    """A file is not a readable MMM 2.0 document; the message names the file and the element.

    Attributes:
        path (str): the file.
        element (str | None): where in the document, e.g. ``Motion '1480'/Sensor MoCapMarker``.
        line (int | None): the line, where the XML parser knows it.
    """

    def __init__(self, path: str | os.PathLike, message: str, element: str | None = None,
                 line: int | None = None) -> None:
        self.path, self.element, self.line = str(path), element, line
        where = "".join([f" (at {element})" if element else "", f" (line {line})" if line else ""])
        super().__init__(f"{path}: {message}{where}")


@dataclass(frozen=True)
class MMMSensor:
    """One ``Sensor``: its measurement times and values.

    Attributes:
        kind (str): ``ModelPose``, ``Kinematic`` or ``MoCapMarker``.
        times (np.ndarray): ``Measurement@timestep`` in seconds, (T,).
        names (tuple[str, ...]): Kinematic joint names (``Configuration/Joint@name``) or marker
            names (every ``MarkerPosition@name`` seen, in first-seen order); empty for ModelPose.
        values (np.ndarray): ModelPose (T, 2, 3) as [RootPosition mm, RootRotation rad];
            Kinematic (T, n) rad; MoCapMarker (T, M, 3) mm, NaN where a measurement lacks a marker.
    """

    kind: str
    times: np.ndarray
    names: tuple[str, ...]
    values: np.ndarray


@dataclass(frozen=True)
class MMMMotion:
    """One ``Motion`` (subject, object or table).

    Attributes:
        name (str): ``Motion@name``.
        type (str | None): ``Motion@type``.
        model_path (str | None): ``Model@path``.
        processor (dict[str, float]): ``ModelProcessorConfig`` children (Height m, Mass kg,
            HandLength) on the subject; empty elsewhere.
        sensors (tuple[MMMSensor, ...]): in file order.
    """

    name: str
    type: str | None
    model_path: str | None
    processor: dict[str, float] = field(default_factory=dict)
    sensors: tuple[MMMSensor, ...] = ()

    def sensors_of(self, kind: str) -> list[MMMSensor]:
        """The sensors of one type, in file order."""
        return [s for s in self.sensors if s.kind == kind]


@dataclass(frozen=True)
class MMMSegment:
    """One ``Segment`` of a hand: ``start`` ≤ t < ``end`` (s), its label and objects."""

    start: float
    end: float
    label: str
    main: str | None
    target: str | None


@dataclass(frozen=True)
class MMMDocument:
    """A parsed MMM file.

    Attributes:
        path (str): the file.
        name (str | None), version (str | None): ``MMM@name``, ``MMM@version``.
        motions (tuple[MMMMotion, ...]): in file order.
        segmentations (tuple[tuple[MMMSegment, ...], ...] | None): the ``Segmentation`` elements
            in file order (the first is the left hand, A.7); None when there is no ``Segment``.
    """

    path: str
    name: str | None
    version: str | None
    motions: tuple[MMMMotion, ...]
    segmentations: tuple[tuple[MMMSegment, ...], ...] | None
