"""Every script in ``examples/`` runs as a user runs it, at tiny sizes, and writes what it says.

Each script is started with this interpreter in a subprocess whose working folder is a temporary
one, not the checkout, so that ``import omm_pem`` finds the installed package rather than the
source folder beside the scripts. A script added to ``examples/`` is picked up automatically: it
must accept ``--tiny`` (seconds at tiny sizes) and exit with status 0; the scripts known here also
have their output checked.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCRIPTS = sorted(EXAMPLES.glob("*.py"))
#: Arguments per script; every other script gets ``--tiny``.
ARGS = {"wrap_your_decoder.py": []}


def _run(script: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ""}
    done = subprocess.run([sys.executable, str(script), *ARGS.get(script.name, ["--tiny"])], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, f"{script.name} failed:\n{done.stdout}\n{done.stderr}"
    return done


def _gif(path: Path) -> tuple[int, tuple[int, int]]:
    from PIL import Image

    with Image.open(path) as gif:
        return gif.n_frames, gif.size


def check_train_synthetic(out: str, root: Path) -> None:
    run = root / "runs" / "train_synthetic"
    assert "| Ours |" in out and "| w/ GT |" in out
    assert len(list((run / "data").glob("*.npz"))) == 6  # 2 tasks x 1 subject x 3 takes
    assert {"best.pt", "last.pt", "config.yaml", "metrics.csv"} <= {p.name for p in (run / "ours").iterdir()}
    rows = json.loads((run / "results.json").read_text())["rows"]
    assert list(rows) == ["ours", "w/ GT"] and rows["w/ GT"]["0:2"]["accuracy"] == 100.0


def check_unimanual_vs_bimanual(out: str, root: Path) -> None:
    assert "| unimanual |" in out and "| bimanual |" in out
    rows = json.loads((root / "runs" / "unimanual_vs_bimanual" / "results.json").read_text())["rows"]
    uni, bi = rows["unimanual"], rows["bimanual"]
    assert uni["-1:0"]["overall"] is not None and bi["-1:0"]["overall"] is None  # no reconstruction stage
    assert bi["0:2"]["overall"] == bi["0:2*"]["overall"]  # both forecast from the true past
    params = [int(line.split(": ")[1].split(" ")[0].replace(",", "")) for line in out.splitlines()[:2]]
    assert params[0] > params[1]  # the bimanual model has one stage


def check_forecast_one_recording(out: str, root: Path) -> None:
    run = root / "runs" / "forecast_one_recording"
    assert list((run / "recording").rglob("*.xml"))  # the recording went through MMM XML
    with np.load(run / "forecast.npz") as f:
        assert f["human"].shape == (1, 8, 53, 3) and f["objects"].shape[:2] == (1, 8)
        assert f["contact"].shape == (1, 8, 2) and f["alpha"].shape == (1, 8, f["objects"].shape[2])
        assert np.isfinite(f["human_world"]).all()
    assert json.loads((run / "forecast.json").read_text())["format"] == "omm-pem-forecast/1"
    table = out.split("time s |", 1)[1].splitlines()[1:5]
    assert [line.split(" | ")[0] for line in table] == ["+0.1", "+0.2", "+0.3", "+0.4"]  # the T2 forecast frames


def check_visualize(out: str, root: Path) -> None:
    run = root / "runs" / "visualize"
    (frames, single), (compare_frames, compare) = _gif(run / "forecast.gif"), _gif(run / "forecast_compare.gif")
    assert frames == compare_frames == 4 + 4  # tiny preset: T1 + T2
    assert compare[0] * 2 == single[0] * 3  # ground truth and two models against ground truth and one
    assert "omm-pem (OMM + PEM), w/o OMM + PEM" in out


def check_wrap_your_decoder(out: str, root: Path) -> None:
    assert "all bitwise still: True" in out


CHECKS = {
    "train_synthetic.py": check_train_synthetic,
    "unimanual_vs_bimanual.py": check_unimanual_vs_bimanual,
    "forecast_one_recording.py": check_forecast_one_recording,
    "visualize.py": check_visualize,
    "wrap_your_decoder.py": check_wrap_your_decoder,
}


def test_every_checked_example_exists():
    assert set(CHECKS) <= {p.name for p in SCRIPTS}
    assert len(SCRIPTS) >= 5


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_example_runs(script, tmp_path):
    done = _run(script, tmp_path)
    check = CHECKS.get(script.name)
    if check is not None:
        check(done.stdout, tmp_path)


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_example_says_how_to_run_it(script):
    text = script.read_text(encoding="utf-8")
    assert text.startswith('"""') and "Run it:" in text.split('"""')[1]
    assert 'if __name__ == "__main__":' in text
