"""``SyntheticConfig``: the knobs of the synthetic generator."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SyntheticConfig"]


@dataclass(frozen=True)
class SyntheticConfig:
    """How synthetic recordings are drawn.

    Attributes:
        frame_rate (float): frames per second of the recording (the window pipeline resamples).
        duration (tuple[float, float]): range of the recording length to aim for, s; the main
            action's length absorbs the draw, so recordings land within about ±1.5 s of it.
        noise_mm (float): standard deviation of Gaussian marker noise, mm. It is added to every
            body marker and to object markers at the frames their object is held; objects that
            nobody holds stay bitwise still unless ``noise_still_objects``.
        noise_still_objects (bool): also add noise to objects at frames nobody holds them.
        dropout (float): expected fraction of body-marker frames lost to occlusion, 0 … 1. Lost
            frames come in gaps and are filled by linear interpolation in time from the marker's
            neighbouring frames (end values held at the edges), as gap-filled MoCap data is, so
            the recording stays finite.
        dropout_gap (tuple[int, int]): shortest and longest gap in frames.
        fingers (bool): include the 2 × 19 finger angles (otherwise ``fingers`` is None and the
            skeleton has no finger names).
        timing_spread (float): 0 … 1, how much of each phase-duration range is drawn from
            (0: always the middle, 1: the full range).
        amplitude_spread (float): the same for amplitudes, radii, periods and angles of motions.
        placement_spread (float): the same for object placements and yaws and the stance.
        swap_hands (float): probability that the left hand uses the tool and the right holds
            (KIT subjects are right-handed, so the default is small).
        tremor_mm (float): amplitude of the slow physiological drift of each hand target, mm.
    """

    frame_rate: float = 30.0
    duration: tuple[float, float] = (8.0, 20.0)
    noise_mm: float = 0.0
    noise_still_objects: bool = False
    dropout: float = 0.0
    dropout_gap: tuple[int, int] = (2, 10)
    fingers: bool = True
    timing_spread: float = 1.0
    amplitude_spread: float = 1.0
    placement_spread: float = 1.0
    swap_hands: float = 0.15
    tremor_mm: float = 0.6

    def __post_init__(self) -> None:
        if not self.frame_rate > 0:
            raise ValueError(f"frame_rate: expected > 0, got {self.frame_rate!r}")
        lo, hi = self.duration
        if not 4.0 <= lo <= hi:
            raise ValueError(f"duration: expected (lo, hi) with 4 <= lo <= hi seconds, got {self.duration!r}")
        if self.noise_mm < 0 or self.tremor_mm < 0:
            raise ValueError(f"noise_mm/tremor_mm: expected >= 0, got {self.noise_mm!r}/{self.tremor_mm!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: expected a fraction in [0, 1), got {self.dropout!r}")
        g0, g1 = self.dropout_gap
        if not 1 <= g0 <= g1:
            raise ValueError(f"dropout_gap: expected 1 <= shortest <= longest frames, got {self.dropout_gap!r}")
        for name in ("timing_spread", "amplitude_spread", "placement_spread", "swap_hands"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}: expected a value in [0, 1], got {value!r}")
