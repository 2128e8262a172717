"""Write docs/results.md from docs/results.json (the main job's results and its run record).

Usage::

    python docs/scripts/make_results_page.py [--results docs/results.json] [--out docs/results.md]
                                             [--gif img/quick_forecast.gif] [--notes docs/results_notes.md]
                                             [--compare-gif img/forecast_compare.gif]

The page states how the numbers were made (command, machine, wall time), shows the table in the
paper's layout (:func:`omm_pem.evaluate.render_results_markdown`), checks the paper's claims
against the measured rows, links the GIF, and ends with the analysis in ``--notes`` (written by
hand for the run at hand: rerun the script, and revise the notes, after replacing results.json).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from omm_pem._atomic import atomic_write
from omm_pem.evaluate import ROW_TITLES as NAMES
from omm_pem.evaluate import render_results_markdown

COLUMNS = ("-1:0", "0:2", "0:2*")
BUDGET_S = 20 * 60  # the quick job is meant to finish within this on 2 CPU cores


def _value(rows: dict, row: str, column: str, key: str) -> float | None:
    return rows.get(row, {}).get(column, {}).get(key)


def claims(rows: dict) -> list[tuple[str, str, float | None, float | None, str, bool | None]]:
    """(claim, column, ours, reference, comparison, holds) for each claim of the paper we can test.

    The claims (``paper.md``, Table 1 and its discussion): the OMM suppresses distractors (ours at
    most 5 % of the ablation's distractor error), ours is better overall, the human pose is not
    worse (within 2 %), contact classification is accurate in reconstruction (at least 90 %), and
    ground-truth labels do not hurt (w/ GT overall at most ours).
    """
    out = []

    def add(claim, column, ours, ref, text, test):
        holds = None if ours is None or ref is None else bool(test(ours, ref))
        out.append((claim, column, ours, ref, text, holds))

    for c in COLUMNS:
        add("distractor: ours <= 5% of w/o OMM+PEM", c, _value(rows, "ours", c, "distractor"),
            _value(rows, "w/o OMM+PEM", c, "distractor"), "<= 0.05 x", lambda a, b: a <= 0.05 * b)
    for c in COLUMNS:
        add("overall: ours < w/o OMM+PEM", c, _value(rows, "ours", c, "overall"),
            _value(rows, "w/o OMM+PEM", c, "overall"), "<", lambda a, b: a < b)
    for c in COLUMNS:
        add("human: ours <= 1.02 x w/o OMM+PEM", c, _value(rows, "ours", c, "human"),
            _value(rows, "w/o OMM+PEM", c, "human"), "<= 1.02 x", lambda a, b: a <= 1.02 * b)
    add("contact accuracy of ours >= 90%", "-1:0", _value(rows, "ours", "-1:0", "accuracy"), 90.0, ">=",
        lambda a, b: a >= b)
    for c in COLUMNS:
        add("overall: w/ GT <= ours", c, _value(rows, "w/ GT", c, "overall"), _value(rows, "ours", c, "overall"),
            "<=", lambda a, b: a <= b)
    return out


BACKBONES = ("mtgcn", "cahmp", "mod")
#: The plain backbones from best to worst in the paper's Table 1 (KIT MoCap), the same for the
#: overall object error and the human error in every column.
PAPER_ORDER = ("mod", "cahmp", "mtgcn")


def backbone_claims(rows: dict) -> list[tuple[str, str, float | None, float | None, str, bool | None]]:
    """The modules' promise on each backbone (issue 5): with OMM + PEM, distractor error at most
    5 % of the plain backbone's and lower overall error, in every column. Rows absent: no claims."""
    out = []
    for name in BACKBONES:
        wrapped = f"{name}+omm+pem"
        if name not in rows or wrapped not in rows:
            continue
        tests = (("distractor", "<= 0.05 x", lambda a, b: a <= 0.05 * b), ("overall", "<", lambda a, b: a < b))
        for key, text, test in tests:
            for c in COLUMNS:
                a, ref = _value(rows, wrapped, c, key), _value(rows, name, c, key)
                holds = None if a is None or ref is None else bool(test(a, ref))
                claim = f"{key}: {NAMES[name]} + OMM + PEM {'<= 5% of' if key == 'distractor' else '<'} {NAMES[name]}"
                out.append((claim, c, a, ref, text, holds))
    return out


def backbone_order(rows: dict) -> list[str]:
    """Markdown lines: the plain backbones ordered by overall and by human error per column, beside
    the paper's order; empty when a backbone row is missing."""
    if not all(name in rows for name in BACKBONES):
        return []
    paper = " < ".join(NAMES[n] for n in PAPER_ORDER)
    lines = ["| column | overall, here | human, here | paper (both) |", "|---|---|---|---|"]
    for c in COLUMNS:
        cells = []
        for key in ("overall", "human"):
            ranked = sorted(BACKBONES, key=lambda n: _value(rows, n, c, key))
            cells.append(" < ".join(f"{NAMES[n]} ({_value(rows, n, c, key):.1f})" for n in ranked))
        lines.append(f"| {c} | {cells[0]} | {cells[1]} | {paper} |")
    return lines


#: (without the modules, with them, with them driven by the ground-truth labels): the reference
#: model and each backbone.
MODULE_ROWS = (("w/o OMM+PEM", "ours", "w/ GT"),) + tuple((n, f"{n}+omm+pem", f"{n}+omm+pem w/ GT") for n in BACKBONES)


def distractor_floor(rows: dict, units: str = "mm") -> list[str]:
    """Markdown lines: each model's distractor error with the modules, from its learned gate and from
    the ground-truth labels, as a share of the same model's without them; with the three-way split,
    the share of the sampled distractors beside it. Empty when no adapted backbone has a
    ground-truth-label row."""
    if not any(labelled in rows for _, _, labelled in MODULE_ROWS[1:]):
        return []
    split = any("distractor_sampled" in col for r in rows.values() for col in r.values())
    header = ["model", "column", f"without ({units})", f"learned gate ({units})", "share",
              f"ground-truth labels ({units})", "share"]  # fmt: skip
    if split:
        header += [f"sampled distractors, learned / labels / without ({units})",
                   f"idle task objects, learned / labels / without ({units})"]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def share(a: float | None, b: float | None) -> str:
        return "-" if a is None or not b else f"{100 * a / b:.1f} %"

    def mm(row: str, c: str, key: str) -> str:
        value = _value(rows, row, c, key)
        return "-" if value is None else f"{value:.1f}"

    for plain, wrapped, labelled in MODULE_ROWS:
        if not all(r in rows for r in (plain, wrapped, labelled)):
            continue
        for c in COLUMNS:
            base = _value(rows, plain, c, "distractor")
            cells = [NAMES.get(wrapped, wrapped), c, mm(plain, c, "distractor"), mm(wrapped, c, "distractor"),
                     share(_value(rows, wrapped, c, "distractor"), base), mm(labelled, c, "distractor"),
                     share(_value(rows, labelled, c, "distractor"), base)]  # fmt: skip
            if split:
                cells += [" / ".join(mm(r, c, key) for r in (wrapped, labelled, plain))
                          for key in ("distractor_sampled", "distractor_task")]  # fmt: skip
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def render_page(results: dict, gif: str | None, notes: str | None = None, compare_gif: str | None = None) -> str:
    """The Markdown of docs/results.md."""
    run = results.get("config", {}).get("run", {})
    machine, timings = run.get("machine", {}), run.get("timings_s", {})
    total = timings.get("total_s")
    load = machine.get("load_average") or []
    load_end = machine.get("load_average_end") or []
    lines = [
        "# Results of the main job",
        "",
        "Generated by `python docs/scripts/make_results_page.py` from `docs/results.json`, the "
        "`results.json` of the run described here; do not edit by hand.",
        "",
        "## How the numbers were made",
        "",
        f"- Command: `{run.get('command', '?')}` (preset `{run.get('preset', '?')}`, seed {run.get('seed', '?')}, "
        f"device {run.get('device', '?')}).",
        f"- Machine: {machine.get('cpu', '?')}, {machine.get('nproc', '?')} cores (`nproc`), torch "
        f"{machine.get('torch', '?')} with {machine.get('torch_threads', '?')} threads, Python "
        f"{machine.get('python', '?')}; load average (1, 5, 15 min) {[round(x, 2) for x in load]} at the start "
        f"and {[round(x, 2) for x in load_end]} at the end.",
        f"- Wall time: {total / 60:.1f} min in all" if total is not None else "- Wall time: ?",
    ]
    if timings:
        lines[-1] += " (" + ", ".join(f"{k.removesuffix('_s').replace('_', ' ')} {v:.0f} s"
                                      for k, v in timings.items() if k != "total_s") + ")."  # fmt: skip
    if run.get("cpu_time_s") is not None:
        lines.append(f"- CPU time of the job's process (all threads): {run['cpu_time_s'] / 60:.1f} min.")
    if total is not None:
        verdict = "within it" if total <= BUDGET_S else "over it"
        lines.append(f"- Budget: the quick job is meant to finish in at most {BUDGET_S // 60} min on 2 CPU "
                     f"cores; this run took {total / 60:.1f} min of wall time, {verdict}.")  # fmt: skip
    data = run.get("data", {})
    if data:
        lines.append(f"- Data: synthetic recordings {data.get('recordings')}; windows {data.get('windows')} "
                     "(validation windows masked once per arm).")  # fmt: skip
    for row, info in run.get("trained", {}).items():
        lines.append(f"- `{row}`: {run.get('parameters', {}).get(row, '?'):,} parameters, {info.get('epochs')} "
                     f"epochs, best validation loss {_fmt(info.get('best_val_loss'))} at epoch "
                     f"{info.get('best_epoch')}, {info.get('train_wall_s', 0) / 60:.1f} min of training.")  # fmt: skip
    table = render_results_markdown(results).splitlines()
    table = ["#" + line if line.startswith("#") else line for line in table]  # one level below the title
    table[0] = "## The table"
    lines += ["", *table, "", "## Against the paper's claims", "",
              "The claims are relative (ours against the ablation on the same data), so they can be tested "
              "on the synthetic set although its absolute errors are not KIT MoCap's.", "",
              "| claim | column | value | reference | test | holds |", "|---|---|---|---|---|---|"]  # fmt: skip
    for claim, column, value, ref, test, holds in claims(results["rows"]) + backbone_claims(results["rows"]):
        verdict = "n/a" if holds is None else ("yes" if holds else "**no**")
        lines.append(f"| {claim} | {column} | {_fmt(value)} | {_fmt(ref)} | {test} | {verdict} |")
    order = backbone_order(results["rows"])
    if order:
        lines += ["", "### The plain backbones against each other", "",
                  "Ordered from the lowest error; the paper's Table 1 has Mod < CAHMP < MTGCN for both the "
                  "overall object error and the human error in every column.", "", *order]
    floor = distractor_floor(results["rows"], results.get("units", "mm"))
    if floor:
        lines += ["", "### Distractors with the ground-truth labels", "",
                  "Each model with OMM + PEM, its gates driven once by its own classifiers and once by the "
                  "ground-truth motion and contact labels (rows `<row> w/ GT`), against the same model "
                  "without the modules; the share is the distractor error with the modules over that "
                  "without. With the true labels no gate opens on a still object, so what remains is the "
                  "error of objects put down earlier in the window, which keep the pose their proposal "
                  "carried them to.", "", *floor]  # fmt: skip
    backbone_runs = results.get("config", {}).get("backbone_rows", {})
    if backbone_runs:
        lines += ["", "### How the backbone rows were made", "",
                  "Each backbone row is its own training with the `quick` preset on the same synthetic data "
                  "(one torch thread each, two runs at a time on the 2 cores), evaluated on the same "
                  "validation windows:", "", "| row | parameters | training (s) | evaluation (s) | command |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for row, info in backbone_runs.items():
            params = info.get("parameters")
            lines.append(f"| {row} | {params:,} | {info.get('train_wall_s')} | {info.get('eval_wall_s')} | "
                         f"`{info.get('command')}` |" if params else f"| {row} | ? | ? | ? | ? |")
    window = run.get("gif", {}).get("window", {})
    if gif:
        lines += ["", "## One validation window", "",
                  f"![ours: ground truth (left) and prediction (right)]({gif})", "",
                  f"`{window.get('sequence', '?')}`, window starting at {window.get('start_s', '?')} s, "
                  f"{window.get('side', '?')} arm masked (the window whose masked hand is in contact longest). "
                  "Observed frames show the reconstruction, then the forecast; the bars below compare the "
                  "true and predicted object in contact per hand (white: not classified)."]  # fmt: skip
    if compare_gif:
        lines += ["", f"![ground truth, ours and w/o OMM + PEM on the same window]({compare_gif})", "",
                  "The same window with the ablation beside ours (the job's `forecast_compare.gif`): without the "
                  "modules no contact is classified, so its bars stay white."]  # fmt: skip
    if notes:
        lines += ["", notes.strip()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    here = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", default=str(here / "results.json"), help="the results.json to render")
    parser.add_argument("--out", default=str(here / "results.md"), help="the page to write")
    parser.add_argument("--gif", default="img/quick_forecast.gif", help="GIF link, relative to the page")
    parser.add_argument("--compare-gif", default="img/forecast_compare.gif",
                        help="GIF of ours beside the ablation, relative to the page; left out if the file is missing")
    parser.add_argument("--notes", default=str(here / "results_notes.md"),
                        help="Markdown appended at the end (the analysis of this run), if the file exists")
    args = parser.parse_args(argv)
    results = json.loads(Path(args.results).read_text(encoding="utf-8"))
    notes = Path(args.notes).read_text(encoding="utf-8") if Path(args.notes).is_file() else None
    out = Path(args.out)
    compare = args.compare_gif if (out.parent / args.compare_gif).is_file() else None
    text = render_page(results, args.gif, notes, compare)
    atomic_write(out, lambda handle: handle.write(text))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
