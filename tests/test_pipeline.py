"""The main job end to end at the tiny preset: both models, the three rows, the files, the GIF."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omm_pem.config import ConfigError
from omm_pem.pipeline import ROWS, machine_info, pick_window, run_main_job

#: Two tasks (so that windows get distractors), windows every second, one epoch.
SMALL = ["data.tasks=[Cut, Pour]", "data.window.stride_s=1.0", "train.epochs=1"]


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp("job") / "tiny"
    return run_main_job(out, preset="tiny", seed=1, device="cpu", overrides=SMALL, progress=False)


def test_job_writes_every_file(job):
    names = {p.name for p in job.iterdir()}
    assert {"results.json", "results.md", "results.csv", "summary.txt", "forecast.gif",
            "forecast_ablation.gif", "forecast_compare.gif", "ours", "ablation"} <= names  # fmt: skip
    assert {"best.pt", "last.pt", "config.yaml"} <= {p.name for p in (job / "ours").iterdir()}
    files = sorted(p.name for p in (job / "data").glob("*.npz"))
    assert len(files) == 6 and files[0] == "0000_Cut_subject_0_take_0.npz"  # 2 tasks x 3 takes


def test_written_data_gives_the_synthetic_windows(tmp_path):
    from omm_pem.config import apply_overrides, preset
    from omm_pem.data.sources import build_datasets
    from omm_pem.pipeline import _write_dataset

    config = apply_overrides(preset("tiny"), SMALL)
    direct, written = build_datasets(config), build_datasets(_write_dataset(config, tmp_path / "data", False))
    for split in ("train", "val"):
        a, b = getattr(direct, split), getattr(written, split)
        assert [p.name for p in a.prepared] == [p.name for p in b.prepared] and len(a) == len(b)
        for i in range(0, len(a), 7):
            for key, value in a[i].items():
                if key != "meta" and value is not None:
                    np.testing.assert_array_equal(value, b[i][key])


def test_results_have_the_three_rows_and_the_run(job):
    data = json.loads((job / "results.json").read_text())
    assert list(data["rows"]) == list(ROWS)
    ours, ablation, gt = (data["rows"][r] for r in ROWS)
    assert ablation["0:2"]["accuracy"] is None  # no contact classifier without the PEM
    assert gt["-1:0"]["accuracy"] == gt["0:2"]["accuracy"] == 100.0
    assert ours["0:2"]["distractor_count"] > 0 and ours["0:2"]["contact_count"] > 0
    run = data["config"]["run"]
    assert run["preset"] == "tiny" and run["seed"] == 1 and run["machine"]["nproc"] >= 1
    assert set(run["timings_s"]) >= {"data_s", "train_ours_s", "train_ablation_s", "evaluate_s", "total_s"}
    assert run["parameters"]["ours"] > run["parameters"]["w/o OMM+PEM"]
    experiments = data["config"]["experiments"]
    assert experiments["ours"]["modules"] == "omm+pem" and experiments["w/o OMM+PEM"]["modules"] == "none"
    assert experiments["ours"]["data"]["seed"] == experiments["ours"]["train"]["seed"] == 1
    assert "| w/ GT |" in (job / "summary.txt").read_text()


def test_gif_frames(job):
    from PIL import Image

    widths = {}
    for name in ("forecast.gif", "forecast_ablation.gif", "forecast_compare.gif"):
        with Image.open(job / name) as gif:
            assert gif.n_frames == 4 + 4
            widths[name] = gif.size[0]
    assert widths["forecast_compare.gif"] * 2 == widths["forecast.gif"] * 3  # ground truth, ours, ablation
    files = json.loads((job / "results.json").read_text())["config"]["run"]["gif"]["files"]
    assert set(files) == {"ours", "w/o OMM+PEM", "compare"}


def test_rerun_refuses_and_keeps_the_results(job):
    before = (job / "results.json").read_bytes()
    with pytest.raises(ConfigError, match="already holds a job"):
        run_main_job(job, preset="tiny", overrides=SMALL, progress=False)
    assert (job / "results.json").read_bytes() == before


def test_bad_preset():
    with pytest.raises(ConfigError, match="quick"):
        run_main_job("unused", preset="quik")


class _Windows:
    """The parts of a WindowDataset that :func:`pick_window` reads."""

    class config:
        length, observed = 4, 2

    def __init__(self, contacts):
        self.prepared = [type("P", (), {"contact": np.array(c)})() for c in contacts]
        self.windows = np.array([[i, 0] for i in range(len(contacts))])


def test_pick_window_prefers_a_held_object_in_the_future():
    free = [[-1, -1]] * 4
    held_right = [[-1, -1], [-1, -1], [-1, 0], [-1, 0]]
    index = pick_window(_Windows([free, held_right]))
    assert index == 2 * 1 + 1  # window 1, right arm masked


def test_machine_info_is_plain():
    info = machine_info()
    assert isinstance(info["cpu"], str) and info["torch_threads"] >= 1
    json.dumps(info)


def _results_page():
    """docs/scripts/make_results_page.py, loaded as a module."""
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "docs" / "scripts" / "make_results_page.py"
    spec = importlib.util.spec_from_file_location("make_results_page", script)
    page = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(page)
    return page


def test_results_page_renders_the_job(job, tmp_path):
    page = _results_page()
    assert page.main(["--results", str(job / "results.json"), "--out", str(tmp_path / "r.md"), "--gif", "x.gif"]) == 0
    text = (tmp_path / "r.md").read_text()
    assert "omm-pem" in text or "run_main_job" in text
    assert "| w/ GT |" in text and "![ours" in text and "## Against the paper's claims" in text
    rows = json.loads((job / "results.json").read_text())["rows"]
    checks = page.claims(rows)
    assert len(checks) == 13 and all(holds in (True, False) for *_, holds in checks[:9])
    ours, ablation = rows["ours"]["0:2"]["overall"], rows["w/o OMM+PEM"]["0:2"]["overall"]
    assert dict(((c, col), h) for c, col, *_, h in checks)[("overall: ours < w/o OMM+PEM", "0:2")] == (ours < ablation)


def test_results_page_backbone_claims_and_order():
    page = _results_page()

    def row(distractor, overall, human):
        return {c: {"distractor": distractor, "overall": overall, "human": human} for c in page.COLUMNS}

    rows = {"mtgcn": row(100.0, 50.0, 30.0), "mtgcn+omm+pem": row(5.0, 40.0, 31.0),  # 5 %: holds
            "cahmp": row(100.0, 60.0, 20.0), "cahmp+omm+pem": row(5.1, 61.0, 19.0),  # neither holds
            "mod": row(10.0, 70.0, 25.0)}  # no Mod + OMM + PEM row: no claims for Mod
    checks = page.backbone_claims(rows)
    assert len(checks) == 12
    verdict = {(claim.split(":")[0], claim.split(":")[1].split()[0], col): holds for claim, col, *_, holds in checks}
    assert verdict[("distractor", "MTGCN", "0:2")] and verdict[("overall", "MTGCN", "-1:0")]
    assert not verdict[("distractor", "CAHMP", "0:2*")] and not verdict[("overall", "CAHMP", "0:2")]
    order = page.backbone_order(rows)
    assert order[2].startswith("| -1:0 | MTGCN (50.0) < CAHMP (60.0) < Mod (70.0) | CAHMP (20.0) < Mod (25.0)")
    assert page.backbone_order({"mtgcn": rows["mtgcn"]}) == []


def test_results_page_distractor_floor():
    page = _results_page()

    def row(distractor, sampled=None):
        extra = {} if sampled is None else {"distractor_sampled": sampled, "distractor_task": 2 * distractor}
        return {c: {"distractor": distractor, **extra} for c in page.COLUMNS}

    rows = {"mtgcn": row(40.0), "mtgcn+omm+pem": row(4.0), "cahmp": row(10.0), "cahmp+omm+pem": row(1.0)}
    assert page.distractor_floor(rows) == []  # no ground-truth-label row for any backbone
    rows["mtgcn+omm+pem w/ GT"] = row(2.0)
    lines = page.distractor_floor(rows)
    assert len(lines) == 2 + 3  # CAHMP has no labelled row, the reference model no rows at all
    assert lines[2] == "| MTGCN + OMM + PEM | -1:0 | 40.0 | 4.0 | 10.0 % | 2.0 | 5.0 % |"
    split = {name: row(r["0:2"]["distractor"], sampled=r["0:2"]["distractor"] / 4) for name, r in rows.items()}
    cells = page.distractor_floor(split, "cm")[2].split(" | ")
    assert "(cm)" in page.distractor_floor(split, "cm")[0]
    assert cells[-2:] == ["1.0 / 0.5 / 10.0", "8.0 / 4.0 / 80.0 |"]
