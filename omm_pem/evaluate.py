"""The evaluator: run models over a split and write the paper's tables (``metrics.md``, DESIGN §6).

Every window enters twice, once per masked arm (the loader yields both sides). For each row the
model is called twice per batch: ``model(batch)`` gives −1:0 (its reconstruction against the true
past) and 0:2 (its forecast from that reconstruction); ``model(batch, past="ground_truth")`` gives
0:2*.
The row ``"w/ GT"`` drives OMM and PEM by the ground-truth labels (``ground_truth_labels=True``),
and ``"<row> w/ GT"`` does so for another row's model (an adapted backbone, for instance).
Results are written as ``results.json`` (machine-readable), ``results.md`` (Table 1's layout) and
``results.csv``, each atomically.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import tempfile
import time
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .data.batch import Batch
from .metrics import COLUMNS, RECONSTRUCTION, MetricAccumulator
from .model.output import ForecastOutput
from .skeleton import Skeleton

__all__ = ["Results", "evaluate", "write_results", "load_results", "render_results_markdown",
           "render_results_csv", "GROUND_TRUTH_LABEL_ROWS", "GROUND_TRUTH_SUFFIX", "ROW_TITLES",
           "uses_ground_truth_labels"]  # fmt: skip

#: Rows evaluated with ``ground_truth_labels=True`` (the paper's "w/ GT" ablation, ours so driven).
GROUND_TRUTH_LABEL_ROWS = frozenset({"w/ GT"})
#: ``"<row> w/ GT"`` is the model of ``<row>`` driven by the ground-truth labels, e.g.
#: ``"mtgcn+omm+pem w/ GT"`` (:func:`uses_ground_truth_labels`).
GROUND_TRUTH_SUFFIX = " w/ GT"
#: Display names, in the order of the paper's tables; other rows follow in the order added.
ROW_TITLES: dict[str, str] = {
    "mtgcn": "MTGCN", "cahmp": "CAHMP", "mod": "Mod", "ours": "Ours",
    "w/o OMM+PEM": "w/o OMM + PEM", "w/ GT": "w/ GT", "mtgcn+omm+pem": "MTGCN + OMM + PEM",
    "cahmp+omm+pem": "CAHMP + OMM + PEM", "mod+omm+pem": "Mod + OMM + PEM",
    "mtgcn+omm+pem w/ GT": "MTGCN + OMM + PEM w/ GT", "cahmp+omm+pem w/ GT": "CAHMP + OMM + PEM w/ GT",
    "mod+omm+pem w/ GT": "Mod + OMM + PEM w/ GT",
}  # fmt: skip
_FORMAT = "omm-pem-results/1"
_KEYS = ("human", "human_arm", "distractor", "contact", "overall", "accuracy",
         "distractor_sampled", "distractor_task")  # fmt: skip


def uses_ground_truth_labels(row: str) -> bool:
    """Whether ``row`` runs with the ground-truth motion and contact labels: ``"w/ GT"`` (ours) and
    every ``"<row> w/ GT"`` (that row's model), e.g. ``"mod+omm+pem w/ GT"``."""
    return row in GROUND_TRUTH_LABEL_ROWS or (row.endswith(GROUND_TRUTH_SUFFIX) and len(row) > len(GROUND_TRUTH_SUFFIX))


def _labelled_row(row: str) -> str | None:
    """The row whose model a ground-truth-label row runs: ``"ours"`` for ``"w/ GT"``."""
    if row in GROUND_TRUTH_LABEL_ROWS:
        return "ours"
    return row[: -len(GROUND_TRUTH_SUFFIX)] if uses_ground_truth_labels(row) else None


def _row_order(names: Iterable[str]) -> list[str]:
    known = list(ROW_TITLES)
    return sorted(names, key=lambda n: known.index(n) if n in known else len(known))


@dataclass
class Results:
    """Metrics of one or more rows (methods) over the three columns.

    Attributes:
        rows (dict): row -> column -> ``{key: mean, key_count: items}`` (``MetricAccumulator``).
        curves (dict): row -> column -> per-step curves (``at_step``, ``mean_to_step``, ``count``).
        units (str): ``"mm"`` or ``"cm"``; accuracy is in percent.
        protocol (dict): the metric options the numbers were computed with.
        windows (dict): row -> ``{"left": n, "right": n}``, windows evaluated per masked side.
        wall_time_s (float): seconds spent evaluating.
        config (dict): the run's configuration, as plain values.
    """

    rows: dict[str, dict[str, dict]]
    curves: dict[str, dict[str, dict]]
    units: str = "mm"
    protocol: dict[str, Any] = field(default_factory=dict)
    windows: dict[str, dict[str, int]] = field(default_factory=dict)
    wall_time_s: float = 0.0
    config: dict[str, Any] = field(default_factory=dict)

    def merged(self, other: Results) -> Results:
        """These rows plus ``other``'s (``other`` wins where both have a row); wall times add up.

        Raises:
            ValueError: if the units or the metric protocol differ.
        """
        for name in ("units", "protocol"):
            if getattr(self, name) != getattr(other, name):
                raise ValueError(
                    f"other.{name}: cannot merge results computed with {getattr(other, name)!r} "
                    f"into results computed with {getattr(self, name)!r}"
                )
        return Results(
            rows={**self.rows, **other.rows}, curves={**self.curves, **other.curves},
            units=self.units, protocol=dict(self.protocol),
            windows={**self.windows, **other.windows},
            wall_time_s=self.wall_time_s + other.wall_time_s,
            config={**self.config, **other.config},
        )  # fmt: skip

    def to_json(self) -> dict[str, Any]:
        """The ``results.json`` content: rows in the paper's order, then the others."""
        order = _row_order(self.rows)
        return {
            "format": _FORMAT, "units": self.units, "accuracy_units": "%",
            "protocol": self.protocol, "columns": list(COLUMNS),
            "rows": {r: self.rows[r] for r in order},
            "curves": {r: self.curves[r] for r in order if r in self.curves},
            "windows": {r: self.windows[r] for r in order if r in self.windows},
            "config": self.config, "wall_time_s": self.wall_time_s,
        }  # fmt: skip

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Results:
        """Inverse of :meth:`to_json`."""
        if data.get("format") != _FORMAT:
            raise ValueError(f"results: expected format {_FORMAT!r}, got {data.get('format')!r}")
        return cls(
            rows=dict(data["rows"]), curves=dict(data.get("curves", {})), units=data["units"],
            protocol=dict(data.get("protocol", {})), windows=dict(data.get("windows", {})),
            wall_time_s=float(data.get("wall_time_s", 0.0)), config=dict(data.get("config", {})),
        )  # fmt: skip


def _row_models(model: nn.Module | Mapping[str, nn.Module], rows: tuple[str, ...]) -> dict:
    if isinstance(model, nn.Module):
        return {row: model for row in rows}
    models = {}
    for row in rows:
        # "w/ GT" is ours, "<row> w/ GT" is <row>, run with ground-truth labels unless given its own weights
        base = _labelled_row(row)
        chosen = model.get(row, model.get(base) if base is not None else None)
        if chosen is None:
            raise ValueError(f"model: no module for row {row!r}; got modules for {sorted(model)}")
        models[row] = chosen
    return models


def _forward(model: nn.Module, batch: Batch, past: str, labels: bool) -> ForecastOutput:
    out = model(batch, past=past, ground_truth_labels=labels)
    if not isinstance(out, ForecastOutput):
        raise ValueError(f"model: expected a ForecastOutput, got {type(out).__name__}")
    return out


def evaluate(
    model: nn.Module | Mapping[str, nn.Module],
    loader_or_batches: Iterable[Batch],
    *,
    rows: tuple[str, ...] = ("ours",),
    skeleton: Skeleton | None,
    units: str = "mm",
    device: torch.device | str | None = None,
    columns: tuple[str, ...] = COLUMNS,
    visible_object: str = "exclude",
    three_way: bool = False,
    aggregate: str = "pooled",
    progress: bool = False,
) -> Results:
    """Evaluate one model (or one per row) over every batch of a split.

    Args:
        model (nn.Module | Mapping[str, nn.Module]): called as ``model(batch, *, past,
            ground_truth_labels) -> ForecastOutput``; one module for every row, or one per row
            (``"w/ GT"`` falls back to ``"ours"``, ``"<row> w/ GT"`` to ``"<row>"``).
        loader_or_batches (Iterable[Batch]): windows with side left and side right.
        rows (tuple[str, ...]): row names; ``"w/ GT"`` and ``"<row> w/ GT"`` run with ground-truth
            labels (:func:`uses_ground_truth_labels`).
        skeleton (Skeleton | None): gives the arm joints of ``human_arm``.
        units (str): ``"mm"`` (KIT MoCap, synthetic) or ``"cm"`` (KIT RGBD).
        device (torch.device | str | None): where to run; by default the first model's device.
        columns (tuple[str, ...]): the columns to compute; 0:2* costs a second forward pass.
        visible_object, three_way, aggregate: see :class:`~omm_pem.metrics.MetricAccumulator`.
        progress (bool): show a progress bar.

    Returns:
        Results: one row per name in ``rows``.
    """
    unknown = [c for c in columns if c not in COLUMNS]
    if unknown or not rows:
        raise ValueError(f"columns/rows: expected columns from {list(COLUMNS)} and at least one "
                         f"row, got columns {list(columns)} and rows {list(rows)}")  # fmt: skip
    models = _row_models(model, tuple(rows))
    if device is None:
        first = next(iter(models.values()))
        device = next((p.device for p in first.parameters()), torch.device("cpu"))
    options = dict(skeleton=skeleton, units=units, visible_object=visible_object,
                   three_way=three_way, aggregate=aggregate)  # fmt: skip
    accumulators = {row: MetricAccumulator(**options) for row in rows}
    labelled = {row: uses_ground_truth_labels(row) for row in rows}
    training = {id(m): (m, m.training) for m in models.values()}
    for m, _ in training.values():
        m.to(device).eval()
    sides = torch.zeros(2, dtype=torch.long)
    batches = loader_or_batches
    if progress:
        from tqdm.auto import tqdm

        batches = tqdm(batches, desc="evaluate", unit="batch")
    start = time.perf_counter()
    try:
        with torch.no_grad():
            for batch in batches:
                batch = batch.to(device)
                sides += torch.bincount(batch.side.cpu(), minlength=2)[:2]
                for row, m in models.items():
                    labels = labelled[row]
                    if RECONSTRUCTION in columns or "0:2" in columns:
                        out = _forward(m, batch, "reconstruction", labels)
                        for column in (c for c in (RECONSTRUCTION, "0:2") if c in columns):
                            accumulators[row].update(batch, out, column)
                    if "0:2*" in columns:
                        out = _forward(m, batch, "ground_truth", labels)
                        accumulators[row].update(batch, out, "0:2*")
    finally:
        for m, was_training in training.values():
            m.train(was_training)
    wall = time.perf_counter() - start
    if sides[0] != sides[1]:
        warnings.warn(f"loader_or_batches: the protocol masks each arm once per window; got "
                      f"{int(sides[0])} left and {int(sides[1])} right", stacklevel=2)  # fmt: skip
    computed = {row: acc.compute() for row, acc in accumulators.items()}
    counts = {"left": int(sides[0]), "right": int(sides[1])}
    return Results(
        rows={row: c["columns"] for row, c in computed.items()},
        curves={row: c["curves"] for row, c in computed.items()},
        units=units, protocol=next(iter(computed.values()))["protocol"],
        windows={row: dict(counts) for row in rows}, wall_time_s=wall,
    )  # fmt: skip


# -- rendering -----------------------------------------------------------------------------------
def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _table(header: list[str], body: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(cells) + " |" for cells in body]


def _grid(rows: Mapping, order: list[str], groups: list[tuple[str, str, str]], cell) -> list[str]:
    """A table with one line per row and a column per (group, paper column)."""
    header = ["Method"] + [f"{title} {column}" for title, _, _ in groups for column in COLUMNS]
    body = [
        [ROW_TITLES.get(r, r)]
        + [cell(rows[r].get(col, {}), key, kind) for _, key, kind in groups for col in COLUMNS]
        for r in order
    ]
    return _table(header, body)


def _curve_table(curves: Mapping, order: list[str], convention: str, digits: int) -> list[str]:
    """Human and overall of column 0:2 at every fifth frame and the last one."""
    with_curve = [r for r in order if "0:2" in curves.get(r, {})]
    if not with_curve:
        return []
    steps = curves[with_curve[0]]["0:2"]["steps"]
    shown = sorted({s for s in steps if s % 5 == 0} | {steps[-1]})
    keys = ("human", "overall")
    header = ["Method"] + [f"{key.capitalize()} t={s}" for key in keys for s in shown]
    body = []
    for r in with_curve:
        curve = curves[r]["0:2"][convention]
        cells = [_fmt(curve[key][s - 1] if key in curve else None, digits)
                 for key in keys for s in shown]  # fmt: skip
        body.append([ROW_TITLES.get(r, r), *cells])
    return _table(header, body)


def render_results_markdown(results_json: Mapping[str, Any]) -> str:
    """Markdown in the layout of the paper's Table 1, with item counts and horizon curves.

    Args:
        results_json (Mapping): the content of ``results.json`` (:meth:`Results.to_json`).

    Returns:
        str: the document; ``"-"`` marks values that are not defined.
    """
    units, rows = results_json["units"], results_json["rows"]
    protocol = results_json.get("protocol", {})
    digits = 1 if units == "mm" else 2
    order = _row_order(rows)
    pooled = protocol.get("aggregate", "pooled") == "pooled"
    visible = {"exclude": "excluded", "contact": "counted as contact"}
    lines = [
        "# Results", "",
        f"Positions in {units}, accuracy in %. Each value is the mean over the frames of its "
        "column (−1:0: the observed second, reconstructed; 0:2: forecast from the model's "
        "reconstruction; 0:2*: forecast from the ground-truth bimanual past), "
        f"{'pooled over items' if pooled else 'averaged over windows'} of every window with "
        f"each arm masked once. Human: {protocol.get('human', 'all joints')}. At −1:0 the "
        f"visible hand's object is {visible.get(protocol.get('visible_object', 'exclude'))}; "
        "overall pools both object categories.", "",
    ]  # fmt: skip

    def mean(values: Mapping, key: str, kind: str) -> str:
        return _fmt(values.get(key), 1 if kind == "%" else digits)

    def count(values: Mapping, key: str, kind: str) -> str:
        return str(values.get(f"{key}_count", 0))

    main = [(f"{title} ({units})", key, units) for title, key in
            (("Distractor", "distractor"), ("Contact", "contact"), ("Overall", "overall"))]
    main += [("Accuracy (%)", "accuracy", "%"), (f"Human ({units})", "human", units)]
    lines += _grid(rows, order, main, mean)
    counted = [(f"{title} items", key, "") for title, key in (("Distractor", "distractor"),
               ("Contact", "contact"), ("Accuracy", "accuracy"), ("Human", "human"))]
    lines += ["", "## Item counts", ""] + _grid(rows, order, counted, count)
    extra = [(f"Human arm ({units})", "human_arm", units)]
    if protocol.get("three_way"):
        extra += [(f"Sampled distractors ({units})", "distractor_sampled", units),
                  (f"Task objects not in contact ({units})", "distractor_task", units)]
    lines += ["", "## Arm joints and object split", "",
              "Human arm: the masked arm at −1:0, both arms at 0:2 and 0:2*.", ""]
    lines += _grid(rows, order, extra, mean)
    curves = results_json.get("curves", {})
    for convention, label in (("at_step", "at frame t"), ("mean_to_step", "mean to t")):
        table = _curve_table(curves, order, convention, digits)
        if table:
            lines += ["", f"## Forecast 0:2, {label} ({units})", ""] + table
    return "\n".join(lines) + "\n"


def render_results_csv(results_json: Mapping[str, Any]) -> str:
    """One line per row: every mean as ``key column``, then every item count."""
    rows = results_json["rows"]
    present = {k for r in rows.values() for col in r.values() for k in col}
    keys = [k for k in _KEYS if k in present]
    names = [f"{k} {c}" for k in keys for c in COLUMNS]
    names += [f"{k}_count {c}" for k in keys for c in COLUMNS]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["method", "units", *names])
    for r in _row_order(rows):
        cells = [rows[r].get(c, {}).get(k) for k in keys for c in COLUMNS]
        cells += [rows[r].get(c, {}).get(f"{k}_count", 0) for k in keys for c in COLUMNS]
        writer.writerow([r, results_json["units"], *("" if v is None else v for v in cells)])
    return out.getvalue()


# -- files ---------------------------------------------------------------------------------------
def _plain(value: Any) -> Any:
    """Configs as JSON values: dataclasses and mappings to dicts, paths and devices to strings."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def _check_finite(value: Any, where: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"results: {where} is {value}; expected a finite number or null")
    if isinstance(value, Mapping):
        for k, v in value.items():
            _check_finite(v, f"{where}/{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_finite(v, f"{where}[{i}]")


def _write_atomic(path: Path, text: str) -> None:
    """Write via a temporary file in the same folder and ``os.replace``: all or nothing."""
    handle = tempfile.NamedTemporaryFile(
        "w", encoding="utf-8", dir=path.parent, prefix=f".{path.name}.", suffix=".tmp", delete=False
    )
    try:
        with handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(handle.name, path)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise


def load_results(path: str | os.PathLike) -> Results:
    """Read a ``results.json`` (or the folder holding it)."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    try:
        return Results.from_json(json.loads(path.read_text(encoding="utf-8")))
    except (json.JSONDecodeError, KeyError) as error:
        raise ValueError(f"path: {path} is not a valid results.json ({error})") from error


def write_results(
    results: Results,
    out_dir: str | os.PathLike,
    *,
    config: Any = None,
    wall_time: float | None = None,
    merge: bool = False,
) -> dict[str, Path]:
    """Write ``results.json``, ``results.md`` and ``results.csv`` into ``out_dir``.

    Everything is rendered before the first file is replaced, and each file is replaced atomically,
    so a failure leaves the earlier results intact.

    Args:
        results (Results): what to write.
        out_dir (str | PathLike): target folder, created if missing.
        config (Any): the run's configuration (dataclass or mapping); replaces ``results.config``.
        wall_time (float | None): seconds to record; ``results.wall_time_s`` when None.
        merge (bool): add these rows to an existing ``results.json`` in ``out_dir`` instead of
            replacing it (later backbones, ablations).

    Returns:
        dict[str, Path]: the written files by kind (``"json"``, ``"markdown"``, ``"csv"``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = dataclasses.replace(
        results,
        config=_plain(config) if config is not None else results.config,
        wall_time_s=float(wall_time) if wall_time is not None else results.wall_time_s,
    )
    if merge and (out_dir / "results.json").exists():
        results = load_results(out_dir / "results.json").merged(results)
    payload = results.to_json()
    _check_finite(payload, "results.json")
    texts = {
        "json": ("results.json", json.dumps(payload, indent=2, allow_nan=False) + "\n"),
        "markdown": ("results.md", render_results_markdown(payload)),
        "csv": ("results.csv", render_results_csv(payload)),
    }
    written = {}
    for kind, (name, text) in texts.items():
        _write_atomic(out_dir / name, text)
        written[kind] = out_dir / name
    return written
