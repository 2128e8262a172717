"""Evaluation metrics: MPJPE for the human and the object categories, and contact accuracy.

The definitions follow ``metrics.md`` §2. The per-entity, per-frame error is the mean Euclidean
distance (not squared) over the entity's points, e = (1/|P|) Σ_p ‖p̂_t − p_t‖₂, in millimetres after
un-scaling (``Batch.unit_mm``), then in the report unit. Object items (window, side, frame, real
object) fall into two categories, whose pooled means and item counts are reported:

- **contact**: held in the ground truth at that frame by the masked hand (−1:0) or by either hand
  (0:2, 0:2*); at −1:0 the object held only by the *visible* hand is observed and excluded by
  default (``visible_object="contact"`` counts it as contact instead);
- **distractor**: every other real object; ``three_way=True`` also splits it into sampled
  distractors (``Batch.is_distractor``) and task objects not in contact.

**overall** is the pooled mean over both categories, i.e. their count-weighted mean. Accuracy counts
(window, side, frame, hand) items: the masked hand at −1:0, both hands at 0:2 and 0:2*.
"""

from __future__ import annotations

import torch

from .data.batch import Batch
from .model.output import ForecastOutput, StageOutput
from .skeleton import Skeleton

__all__ = [
    "COLUMNS", "RECONSTRUCTION", "REDUCTIONS", "UNITS_MM", "point_distances", "point_error",
    "human_error", "object_error", "object_categories", "contact_correct", "pooled_mean",
    "MetricAccumulator",
]  # fmt: skip

#: Column names: reconstruction, forecast from the reconstruction, forecast from the true past.
COLUMNS: tuple[str, ...] = ("-1:0", "0:2", "0:2*")
RECONSTRUCTION = "-1:0"
REDUCTIONS: tuple[str, ...] = ("window_mean", "per_frame", "cumulative_mean")
#: Millimetres per report unit: Table 1 (KIT MoCap, synthetic) in mm, Table 2 (KIT RGBD) in cm.
UNITS_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0}
_VISIBLE_OBJECT = ("exclude", "contact")
_AGGREGATES = ("pooled", "per_window")


def _check_choice(name: str, value: str, choices: tuple[str, ...] | dict) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {value!r}")


def point_distances(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Euclidean distance ‖p̂ − p‖₂ of every point, in float64.

    Shape:
        pred, target: (..., P, D); returns (..., P).
    """
    if pred.shape != target.shape:
        raise ValueError(
            f"pred: expected the target's shape {tuple(target.shape)}, got {tuple(pred.shape)}"
        )
    return torch.linalg.vector_norm(pred.to(torch.float64) - target.to(torch.float64), dim=-1)


def point_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance (not squared) over the points of each entity (``metrics.md`` §2).

    Shape:
        pred, target: (..., P, D); returns (...), float64.
    """
    return point_distances(pred, target).mean(dim=-1)


def _joint_mean(distances: torch.Tensor, joints: torch.Tensor | None) -> torch.Tensor:
    """Mean over all joints, or over ``joints`` ((A,) shared or (B, A) per window)."""
    if joints is not None:
        B, T, _ = distances.shape
        joints = joints.to(distances.device)
        if joints.dim() == 1:
            joints = joints.expand(B, -1)
        distances = distances.gather(2, joints[:, None, :].expand(B, T, -1))  # (B, T, A)
    return distances.mean(dim=-1)


def human_error(
    pred: torch.Tensor, target: torch.Tensor, joints: torch.Tensor | None = None
) -> torch.Tensor:
    """e(human, t) over all joints, or over ``joints`` (the same for all windows, or per window).

    Shape:
        pred, target: (B, T, J, D); joints: (A,) or (B, A) long; returns (B, T) float64.
    """
    return _joint_mean(point_distances(pred, target), joints)


def object_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """e(object, t): the mean over the K markers of each object.

    Shape:
        pred, target: (B, T, N, K, D); returns (B, T, N) float64.
    """
    return point_error(pred, target)


def object_categories(
    contact: torch.Tensor,
    object_mask: torch.Tensor,
    *,
    column: str,
    side: torch.Tensor | None = None,
    visible_object: str = "exclude",
    is_distractor: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Assign every (window, frame, real object) item to a category (``metrics.md`` §2).

    Args:
        contact (Tensor): ground-truth object per hand, N for none, over the column's frames.
        object_mask (Tensor): True for real objects; padded slots are in no category.
        column (str): one of :data:`COLUMNS`; −1:0 uses the masked hand only.
        side (Tensor | None): the masked side per window, required for −1:0.
        visible_object (str): at −1:0, ``"exclude"`` the visible hand's (observed) object or count
            it as ``"contact"``.
        is_distractor (Tensor | None): when given, ``distractor_sampled`` and ``distractor_task``
            split ``distractor`` (the three-way split).

    Returns:
        ``contact``, ``distractor``, ``excluded`` (and the split) as bool masks.

    Shape:
        contact: (B, T, 2) long; object_mask, is_distractor: (B, N) bool; side: (B,) long;
        each mask: (B, T, N).
    """
    _check_choice("column", column, COLUMNS)
    _check_choice("visible_object", visible_object, _VISIBLE_OBJECT)
    B, T, _ = contact.shape
    N = object_mask.shape[1]
    held = contact.unsqueeze(-1) == torch.arange(N, device=contact.device)  # (B, T, 2, N)
    real = object_mask[:, None, :]  # (B, 1, N)
    excluded = torch.zeros(B, T, N, dtype=torch.bool, device=contact.device)
    if column == RECONSTRUCTION:
        if side is None:
            raise ValueError("side: required for column '-1:0' (the masked hand), got None")
        hand = side.to(contact.device).view(B, 1, 1, 1).expand(B, T, 1, N)
        by_masked = held.gather(2, hand).squeeze(2)  # (B, T, N)
        by_visible = held.gather(2, 1 - hand).squeeze(2) & ~by_masked
        in_contact = by_masked | by_visible if visible_object == "contact" else by_masked
        if visible_object == "exclude":
            excluded = by_visible
    else:
        in_contact = held.any(dim=2)
    in_contact, excluded = in_contact & real, excluded & real
    categories = {"contact": in_contact, "distractor": real & ~in_contact & ~excluded,
                  "excluded": excluded}  # fmt: skip
    if is_distractor is not None:
        sampled = is_distractor.to(contact.device)[:, None, :]
        categories["distractor_sampled"] = categories["distractor"] & sampled
        categories["distractor_task"] = categories["distractor"] & ~sampled
    return categories


def contact_correct(
    predicted: torch.Tensor,
    contact: torch.Tensor,
    sides: torch.Tensor,
    *,
    column: str,
    side: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which (window, frame, hand) contact predictions are right, and which items count.

    At −1:0 only the masked hand counts (the observed hand is not classified, Fig. 3); at 0:2 and
    0:2* every refined hand counts.

    Shape:
        predicted: (B, T, S) long in [0, N]; contact: (B, T, 2); sides: (B, S); side: (B,);
        returns correct, valid: (B, T, S) bool.
    """
    _check_choice("column", column, COLUMNS)
    B, T, S = predicted.shape
    target = contact.gather(2, sides[:, None, :].expand(B, T, S).to(contact.device))
    valid = torch.ones(B, T, S, dtype=torch.bool, device=predicted.device)
    if column == RECONSTRUCTION:
        if side is None:
            raise ValueError("side: required for column '-1:0' (the masked hand), got None")
        valid = valid & (sides == side.view(B, 1)).to(predicted.device)[:, None, :]
    return (predicted == target) & valid, valid


def _sums(
    values: torch.Tensor, mask: torch.Tensor | None, keep: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Float64 sums and int64 item counts over every dim but ``keep``, each of length T or B."""
    values = values.to(torch.float64)
    if mask is None:
        mask = torch.ones_like(values, dtype=torch.bool)
    dims = [d for d in range(values.dim()) if d != keep]
    # where, not multiplication: an excluded item holding inf or NaN must not leak into the sum
    sums = torch.where(mask, values, torch.zeros((), dtype=values.dtype, device=values.device))
    return sums.sum(dims), mask.sum(dims)


def pooled_mean(
    values: torch.Tensor, mask: torch.Tensor | None = None, *, reduction: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pooled mean over items, with item counts; NaN where no item counts.

    Args:
        values (Tensor): per-item errors, frames on dim 1.
        mask (Tensor | None): items that count (all when None).
        reduction (str): ``"window_mean"`` (one number over all frames), ``"per_frame"``
            (MPJPE@t, "at frame t") or ``"cumulative_mean"`` (pooled over frames 1..t, "mean to t").

    Shape:
        values, mask: (B, T, ...); returns () or (T,) float64 means and int64 counts.
    """
    _check_choice("reduction", reduction, REDUCTIONS)
    sums, counts = _sums(values, mask, keep=1)
    if reduction == "window_mean":
        sums, counts = sums.sum(), counts.sum()
    elif reduction == "cumulative_mean":
        sums, counts = sums.cumsum(0), counts.cumsum(0)
    return sums / counts, counts


def _mean(total: float, count: int) -> float | None:
    return None if count == 0 else total / count


class _Tally:
    """Running sums of one metric in one column: per frame, and per (window, side)."""

    def __init__(self, values: torch.Tensor, mask: torch.Tensor | None) -> None:
        self.sums, self.counts = _sums(values, mask, keep=1)  # (T,) each
        self.window_sum, self.windows = self._window_terms(values, mask)

    @staticmethod
    def _window_terms(
        values: torch.Tensor, mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # tensors, not Python numbers: no device synchronisation per batch
        sums, counts = _sums(values, mask, keep=0)  # (B,) each
        has_items = counts > 0
        means = torch.where(has_items, sums / counts.clamp(min=1), torch.zeros_like(sums))
        return means.sum(), has_items.sum()

    def add(self, values: torch.Tensor, mask: torch.Tensor | None, where: str) -> None:
        sums, counts = _sums(values, mask, keep=1)
        if sums.shape != self.sums.shape:
            raise ValueError(
                f"output: {where} had {self.sums.shape[0]} frames in earlier batches, "
                f"got {sums.shape[0]}"
            )
        window_sum, windows = self._window_terms(values, mask)
        self.sums, self.counts = self.sums + sums, self.counts + counts
        self.window_sum, self.windows = self.window_sum + window_sum, self.windows + windows


class MetricAccumulator:
    """Exact pooled sums of every metric, per column and per frame, over many batches.

    Args:
        skeleton (Skeleton | None): gives the arm joints for ``human_arm`` (the masked arm at −1:0,
            both arms at 0:2 and 0:2*); without it and ``arm_index``, ``human_arm`` is null.
        arm_index (Tensor | None): (2, A) arm joint indices, instead of ``skeleton``.
        units (str): report unit, ``"mm"`` or ``"cm"``.
        visible_object (str): at −1:0, ``"exclude"`` the visible hand's object or count it as
            ``"contact"``.
        three_way (bool): also report ``distractor_sampled`` and ``distractor_task``, which split
            ``distractor`` (needs ``Batch.is_distractor``).
        aggregate (str): ``"pooled"`` over items (the default) or ``"per_window"``: the mean of
            the per-(window, side) means, windows without items skipped.

    Example:
        >>> acc = MetricAccumulator(skeleton=Skeleton.kit_mmm(), units="mm")
        >>> # for batch in loader: acc.update(batch, model(batch), "0:2")
        >>> sorted(acc.compute()["columns"])
        ['-1:0', '0:2', '0:2*']
    """

    def __init__(
        self,
        *,
        skeleton: Skeleton | None = None,
        arm_index: torch.Tensor | None = None,
        units: str = "mm",
        visible_object: str = "exclude",
        three_way: bool = False,
        aggregate: str = "pooled",
    ) -> None:
        _check_choice("units", units, UNITS_MM)
        _check_choice("visible_object", visible_object, _VISIBLE_OBJECT)
        _check_choice("aggregate", aggregate, _AGGREGATES)
        if arm_index is None and skeleton is not None:
            arm_index = skeleton.arm_index
        if arm_index is not None and (arm_index.dim() != 2 or arm_index.shape[0] != 2):
            raise ValueError(f"arm_index: expected shape (2, A), got {tuple(arm_index.shape)}")
        self.arm_index = None if arm_index is None else arm_index.long().cpu()
        self.units, self.visible_object = units, visible_object
        self.three_way, self.aggregate = three_way, aggregate
        self.object_keys = ["distractor", "contact", "overall"]
        if three_way:
            self.object_keys += ["distractor_sampled", "distractor_task"]
        self.keys = ["human", "human_arm", *self.object_keys, "accuracy"]
        self.reset()

    def reset(self) -> None:
        """Forget everything accumulated."""
        self._tallies: dict[str, dict[str, _Tally]] = {column: {} for column in COLUMNS}

    def _add(self, column: str, key: str, values: torch.Tensor, mask: torch.Tensor | None) -> None:
        tally = self._tallies[column].get(key)
        if tally is None:
            self._tallies[column][key] = _Tally(values, mask)
        else:
            tally.add(values, mask, where=f"column {column!r}")

    def update(
        self, batch: Batch, output: ForecastOutput | StageOutput | None, column: str
    ) -> None:
        """Add one batch's items for one column.

        Args:
            batch (Batch): the windows, each with its masked side.
            output (ForecastOutput | StageOutput | None): the model's output; for a
                ``ForecastOutput`` the stage is picked by the column (reconstruction for −1:0). A
                missing stage (e.g. no reconstruction in a bimanual-input model) adds nothing.
            column (str): ``"-1:0"`` (against ``batch.past``), ``"0:2"`` or ``"0:2*"`` (against
                ``batch.future``).
        """
        _check_choice("column", column, COLUMNS)
        stage = output
        if isinstance(output, ForecastOutput):
            stage = output.reconstruction if column == RECONSTRUCTION else output.forecast
        if stage is None:
            return
        frames = batch.past if column == RECONSTRUCTION else batch.future
        human, objects, contact = frames("human"), frames("objects"), frames("contact")
        for name, target in (("human", human), ("objects", objects)):
            if getattr(stage, name).shape != target.shape:
                raise ValueError(
                    f"output.{name}: expected shape {tuple(target.shape)} for column "
                    f"{column!r}, got {tuple(getattr(stage, name).shape)}"
                )
        if self.three_way and batch.is_distractor is None:
            raise ValueError("batch.is_distractor: required with three_way=True, got None")
        scale = batch.unit_mm / UNITS_MM[self.units]  # model units -> report units
        distances = point_distances(stage.human, human) * scale  # (B, T, J), once for both keys
        self._add(column, "human", _joint_mean(distances, None), None)
        if self.arm_index is not None:
            if column == RECONSTRUCTION:
                arms = self.arm_index[batch.side.cpu()]  # (B, A): the masked arm
            else:
                arms = self.arm_index.reshape(-1)  # (2A,): both arms
            self._add(column, "human_arm", _joint_mean(distances, arms), None)
        categories = object_categories(
            contact, batch.object_mask, column=column, side=batch.side,
            visible_object=self.visible_object,
            is_distractor=batch.is_distractor if self.three_way else None,
        )  # fmt: skip
        categories["overall"] = categories["contact"] | categories["distractor"]
        errors = object_error(stage.objects, objects) * scale  # (B, T, N)
        for key in self.object_keys:
            self._add(column, key, errors, categories[key])
        predicted = stage.contact_prediction()
        if predicted is not None:
            correct, valid = contact_correct(
                predicted, contact, stage.sides, column=column, side=batch.side
            )
            self._add(column, "accuracy", correct.to(torch.float64) * 100.0, valid)

    def _curve(self, tallies: dict[str, _Tally]) -> dict:
        steps = next(iter(tallies.values())).sums.shape[0]
        curve: dict = {"steps": list(range(1, steps + 1)), "at_step": {}, "mean_to_step": {},
                       "count": {}}  # fmt: skip
        for key, tally in tallies.items():
            sums, counts = tally.sums.cpu(), tally.counts.cpu()
            pairs = zip(sums.tolist(), counts.tolist(), strict=True)
            cumulative = zip(sums.cumsum(0).tolist(), counts.cumsum(0).tolist(), strict=True)
            curve["at_step"][key] = [_mean(s, c) for s, c in pairs]
            curve["mean_to_step"][key] = [_mean(s, c) for s, c in cumulative]
            curve["count"][key] = counts.tolist()
        return curve

    def compute(self) -> dict:
        """Window means, item counts and per-step curves, as plain JSON-safe values.

        Returns:
            ``{"units", "accuracy_units", "protocol", "columns": {column: {key: mean,
            key_count: items}}, "curves": {column: {"steps", "at_step", "mean_to_step",
            "count"}}}``. A mean is None where no item counts. ``at_step`` is MPJPE@t ("at frame
            t"); ``mean_to_step`` is pooled over frames 1..t ("mean to t"), its last entry the
            window mean. Accuracy is in percent.
        """
        columns: dict[str, dict] = {}
        for column in COLUMNS:
            values: dict = {}
            for key in self.keys:
                tally = self._tallies[column].get(key)
                items = 0 if tally is None else int(tally.counts.sum())
                if self.aggregate == "per_window":
                    windows = 0 if tally is None else int(tally.windows)
                    values[key] = None if tally is None else _mean(float(tally.window_sum), windows)
                    values[f"{key}_windows"] = windows
                else:
                    values[key] = None if tally is None else _mean(float(tally.sums.sum()), items)
                values[f"{key}_count"] = items
            columns[column] = values
        curves = {c: self._curve(t) for c, t in self._tallies.items() if t}
        protocol = {
            "aggregate": self.aggregate, "visible_object": self.visible_object,
            "three_way": self.three_way, "human": "all joints", "reduction": "window_mean",
        }  # fmt: skip
        return {"units": self.units, "accuracy_units": "%", "protocol": protocol,
                "columns": columns, "curves": curves}  # fmt: skip
