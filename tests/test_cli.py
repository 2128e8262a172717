"""The ``omm-pem`` command line: every subcommand at tiny sizes, and one-line errors for bad input."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import types

import numpy as np
import pytest

from omm_pem import cli, cli_commands
from omm_pem.allocator import hugepage_tunables
from omm_pem.data.sequence import Sequence

#: A run of seconds: one task, one subject, windows every second, one epoch of three batches.
SMALL = ["--preset", "tiny", "--set", "data.tasks=[Cut]", "--set", "data.window.stride_s=1.0",
         "--set", "train.epochs=1"]  # fmt: skip


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code: int, err: str, *fragments: str) -> None:
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in err, err


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A synthetic set written by ``synth`` and a checkpoint trained by ``train``, shared by the tests."""
    root = tmp_path_factory.mktemp("cli")
    assert cli.main(["synth", "--out", str(root / "data"), *SMALL]) == 0
    assert cli.main(["train", *SMALL, "--out", str(root / "run"), "--no-progress"]) == 0
    return root


def test_help_explains_every_option(capsys):
    parser = cli.build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(subparsers.choices) == {"synth", "train", "evaluate", "forecast", "visualize", "bench", "run"}
    for name, sub in [("omm-pem", parser), *subparsers.choices.items()]:
        for action in sub._actions:
            assert action.help, f"{name}: option {action.option_strings or action.dest} has no help"
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["forecast", "--help"])
    assert exit_info.value.code == 0
    assert "--recording" in capsys.readouterr().out


def test_python_m_entry_point():
    done = subprocess.run([sys.executable, "-m", "omm_pem", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "synth" in done.stdout and "visualize" in done.stdout


def test_synth_npz_and_no_overwrite(workspace, capsys):
    files = sorted((workspace / "data").rglob("*.npz"))
    assert [f.relative_to(workspace / "data").as_posix() for f in files] == [
        "Cut/subject_0/take_0.npz", "Cut/subject_0/take_1.npz", "Cut/subject_0/take_2.npz"]
    seq = Sequence.load(files[0])
    assert seq.meta["take"] == 0 and seq.human.shape[1:] == (53, 3)
    before = files[0].read_bytes()
    code, _, err = run(capsys, "synth", "--out", workspace / "data", *SMALL)
    assert_one_line_error(code, err, "already exist", "--overwrite")
    assert files[0].read_bytes() == before


def test_synth_mmm_reads_back(tmp_path, capsys):
    from omm_pem.data.kit_mocap import load_recording

    code, out, _ = run(capsys, "synth", "--format", "mmm", "--out", tmp_path, *SMALL, "--set", "data.takes=1")
    assert code == 0 and "1 recordings" in out
    (path,) = tmp_path.rglob("*.xml")
    assert path.relative_to(tmp_path).as_posix() == "Cut/files_motions_0/Cut_00.xml"
    assert load_recording(path).skeleton.num_joints == 53


def test_train_wrote_a_run_and_refuses_to_overwrite(workspace, capsys):
    run_dir = workspace / "run"
    assert {"config.yaml", "best.pt", "last.pt", "metrics.csv"} <= {p.name for p in run_dir.iterdir()}
    before = (run_dir / "last.pt").read_bytes()
    code, _, err = run(capsys, "train", *SMALL, "--out", run_dir, "--no-progress")
    assert_one_line_error(code, err, "already holds a run")
    assert (run_dir / "last.pt").read_bytes() == before


@pytest.mark.skipif(hugepage_tunables({}) is None, reason="huge pages on request: needs glibc 2.35+ and THP 'madvise'")
def test_train_with_the_allocator_setting_starts_again_with_huge_pages_once(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    argv = [sys.executable, "-m", "omm_pem", "train", *SMALL, "--set", "train.malloc_mmap_threshold_mb=4",
            "--out", str(tmp_path / "run"), "--no-progress"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr
    tunables = "glibc.malloc.hugetlb=1:glibc.malloc.tcache_count=0"
    assert done.stderr.count(f"starting again with GLIBC_TUNABLES={tunables}") == 1
    assert done.stdout.count("trained 1 epochs") == 1 and (tmp_path / "run" / "best.pt").is_file()


def test_main_called_with_arguments_never_starts_the_process_again(monkeypatch, tmp_path, capsys):
    import omm_pem.allocator
    import omm_pem.train

    calls = []
    monkeypatch.setattr(omm_pem.allocator, "exec_with_malloc_tunables", lambda argv, **kw: calls.append(argv))
    done = types.SimpleNamespace(history=[], best_checkpoint=None, last_checkpoint=None)  # what train() prints
    monkeypatch.setattr(omm_pem.train, "train", lambda config, **kw: calls.append(config) or done)
    argv = ["train", *SMALL, "--set", "train.malloc_mmap_threshold_mb=4", "--out", str(tmp_path), "--no-progress"]
    assert cli.main(argv) == 0  # as a script of the user's would call it
    assert len(calls) == 1 and calls[0].train.malloc_mmap_threshold_mb == 4  # trained, no restart
    monkeypatch.setattr(sys, "argv", ["omm-pem", *argv])
    assert cli.main() == 0  # the process's own command line
    assert calls[1] == [sys.executable, *sys.orig_argv[1:]]


def _exec_recorder(calls):
    """A stand-in for ``exec_with_malloc_tunables`` that notes what it was asked for."""
    return lambda argv, hugepages=True, tcache=False: calls.append(("exec", hugepages, tcache))


#: --set options for the allocator tunables, and what ``exec_with_malloc_tunables`` is asked for
#: (nothing where neither tunable is wanted).
TUNABLE_CASES = (
    ([], [("exec", True, False)]),
    (["train.malloc_hugepages=false"], [("exec", False, False)]),
    (["train.malloc_tcache=true"], [("exec", True, True)]),
    (["train.malloc_hugepages=false", "train.malloc_tcache=true"], []),
)


def test_train_starts_again_with_the_malloc_tunables_unless_told_not_to(monkeypatch, tmp_path):
    """``omm-pem train`` asks for malloc's huge pages and for its per-thread cache off by default;
    ``train.malloc_hugepages=false`` and ``train.malloc_tcache=true`` leave either alone, and both
    together keep the process as it is."""
    import omm_pem.allocator
    import omm_pem.train

    calls = []
    monkeypatch.setattr(omm_pem.allocator, "exec_with_malloc_tunables", _exec_recorder(calls))
    done = types.SimpleNamespace(history=[], best_checkpoint=None, last_checkpoint=None)
    monkeypatch.setattr(omm_pem.train, "train", lambda config, **kw: calls.append("trained") or done)
    for extra, want in TUNABLE_CASES:
        calls.clear()
        sets = [a for pair in (("--set", e) for e in extra) for a in pair]
        monkeypatch.setattr(sys, "argv", ["omm-pem", "train", *SMALL, *sets, "--out", str(tmp_path), "--no-progress"])
        assert cli.main() == 0 and calls == [*want, "trained"]


def test_the_main_job_starts_again_with_the_malloc_tunables_unless_told_not_to(monkeypatch, tmp_path):
    """``omm-pem run`` trains in its own process, so it asks for malloc's tunables as ``omm-pem
    train`` does, and never when ``main`` is called with arguments."""
    import omm_pem.allocator
    import omm_pem.pipeline

    calls = []
    monkeypatch.setattr(omm_pem.allocator, "exec_with_malloc_tunables", _exec_recorder(calls))
    monkeypatch.setattr(omm_pem.pipeline, "run_main_job", lambda out, **kw: calls.append(kw["overrides"]))
    args = ["run", "--preset", "tiny", "--out", str(tmp_path)]
    for extra, want in TUNABLE_CASES:
        calls.clear()
        sets = [a for pair in (("--set", e) for e in extra) for a in pair]
        monkeypatch.setattr(sys, "argv", ["omm-pem", *args, *sets])
        assert cli.main() == 0 and calls == [*want, extra]
    calls.clear()
    assert cli.main(args) == 0 and calls == [[]]


def test_bench_starts_again_with_the_malloc_tunables_as_train_would(monkeypatch):
    """``omm-pem bench`` measures a process like the one ``omm-pem train`` trains in: started again
    with the same malloc tunables, and never when ``main`` is called with arguments."""
    import omm_pem.allocator
    import omm_pem.bench

    calls = []
    monkeypatch.setattr(omm_pem.allocator, "exec_with_malloc_tunables", _exec_recorder(calls))
    monkeypatch.setattr(omm_pem.bench, "run_from_args", lambda args, config: calls.append("bench") or 0)
    for extra, want in TUNABLE_CASES:
        calls.clear()
        sets = [a for pair in (("--set", e) for e in extra) for a in pair]
        monkeypatch.setattr(sys, "argv", ["omm-pem", "bench", "--quick", *sets])
        assert cli.main() == 0 and calls == [*want, "bench"]
    calls.clear()
    assert cli.main(["bench", "--quick"]) == 0 and calls == ["bench"]


def test_evaluate_writes_the_table(workspace, tmp_path, capsys):
    code, out, _ = run(capsys, "evaluate", workspace / "run" / "best.pt", "--rows", "ours", "w/ GT", "--out", tmp_path)
    assert code == 0 and "| Ours |" in out and "| w/ GT |" in out
    data = json.loads((tmp_path / "results.json").read_text())
    assert list(data["rows"]) == ["ours", "w/ GT"]
    assert data["rows"]["w/ GT"]["0:2"]["accuracy"] == 100.0
    assert data["windows"]["ours"]["left"] == data["windows"]["ours"]["right"] > 0


def test_evaluate_splits_the_distractors_and_runs_a_backbone_row_with_labels(workspace, tmp_path, capsys):
    code, out, _ = run(capsys, "evaluate", workspace / "run", "--rows", "mine", "mine w/ GT",
                       "--set", "eval.three_way=true", "--out", tmp_path)  # fmt: skip
    assert code == 0 and "| mine w/ GT |" in out
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["protocol"]["three_way"] is True
    assert data["rows"]["mine w/ GT"]["0:2"]["accuracy"] == 100.0
    assert data["rows"]["mine"]["0:2"]["accuracy"] < 100.0
    for column in data["rows"]["mine"].values():  # the two parts pool to the distractor mean
        parts = [(column[f"distractor_{k}"] or 0.0, column[f"distractor_{k}_count"]) for k in ("sampled", "task")]
        assert sum(n for _, n in parts) == column["distractor_count"] > 0
        pooled = sum(m * n for m, n in parts) / column["distractor_count"]
        assert pooled == pytest.approx(column["distractor"], rel=1e-5)


def test_forecast_from_a_recording_and_from_a_saved_window(workspace, tmp_path, capsys):
    recording = workspace / "data" / "Cut" / "subject_0" / "take_2.npz"
    code, out, _ = run(capsys, "forecast", workspace / "run", "--recording", recording, "--start", "1.0",
                       "--side", "left", "--out", tmp_path / "fc", "--save-window", tmp_path / "w.npz")  # fmt: skip
    assert code == 0 and "wrote" in out
    data = json.loads((tmp_path / "fc.json").read_text())
    assert data["source"]["recording"] == str(recording) and data["side"] == [0]
    assert np.array(data["human"]).shape == (1, 8, 53, 3)
    assert np.array(data["contact"]).shape == (1, 8, 2)
    with np.load(tmp_path / "fc.npz") as z:
        assert z["human_world"].shape == (1, 8, 53, 3)
        from_recording = z["human"]
    code, _, _ = run(capsys, "forecast", workspace / "run" / "best.pt", "--window", tmp_path / "w.npz",
                     "--out", tmp_path / "again")  # fmt: skip
    assert code == 0
    with np.load(tmp_path / "again.npz") as z:
        np.testing.assert_allclose(z["human"], from_recording, atol=1e-3)  # same window, same forecast


def test_visualize_frame_count(workspace, tmp_path, capsys):
    from PIL import Image

    code, out, _ = run(capsys, "visualize", workspace / "run" / "best.pt", "--index", "1", "--out", tmp_path / "v.gif")
    assert code == 0 and "8 frames" in out
    with Image.open(tmp_path / "v.gif") as gif:
        assert gif.n_frames == 4 + 4  # tiny preset: T1 + T2


def test_visualize_compares_checkpoints_in_one_gif(workspace, tmp_path, capsys):
    from PIL import Image

    run_dir = workspace / "run"
    code, out, _ = run(capsys, "visualize", run_dir / "best.pt", "--compare", run_dir / "last.pt", "--label", "best",
                       "--compare-label", "last", "--index", "1", "--out", tmp_path / "c.gif")  # fmt: skip
    assert code == 0 and "8 frames, 3 panels: ground truth, best, last" in out
    code, _, _ = run(capsys, "visualize", run_dir, "--index", "1", "--out", tmp_path / "one.gif")
    with Image.open(tmp_path / "c.gif") as compared, Image.open(tmp_path / "one.gif") as single:
        assert compared.n_frames == single.n_frames == 4 + 4
        assert compared.size[0] * 2 == single.size[0] * 3  # one panel more
    code, out, _ = run(capsys, "visualize", run_dir, "--compare", run_dir, "--index", "1", "--out", tmp_path / "d.gif")
    assert code == 0 and "omm-pem (OMM + PEM), omm-pem (OMM + PEM)'" in out  # default labels, kept apart


def test_visualize_compare_errors(workspace, tmp_path, capsys):
    from omm_pem.checkpoint import read_checkpoint, save_checkpoint

    run_dir = workspace / "run"
    state = read_checkpoint(run_dir / "best.pt")
    state["config"]["data"]["window"]["future"] = 5
    save_checkpoint(state, tmp_path / "other.pt")
    code, _, err = run(capsys, "visualize", run_dir, "--compare", tmp_path / "other.pt", "--index", "1",
                       "--out", tmp_path / "x.gif")  # fmt: skip
    assert_one_line_error(code, err, "--compare", "other.pt", "future: 4 vs 5")
    code, _, err = run(capsys, "visualize", run_dir, "--compare", run_dir, "--compare-label", "a", "--compare-label",
                       "b", "--index", "1", "--out", tmp_path / "x.gif")  # fmt: skip
    assert_one_line_error(code, err, "--compare-label", "2 labels for 1")
    assert not (tmp_path / "x.gif").exists()


def test_model_labels():
    from omm_pem.config import apply_overrides, preset

    base = preset("tiny")
    label = lambda *o: cli_commands.model_label(apply_overrides(base, list(o)))  # noqa: E731
    assert label() == "omm-pem (OMM + PEM)"
    assert label("modules=none") == "w/o OMM + PEM"
    assert label("model_name=cahmp") == "CAHMP + OMM + PEM" and label("model_name=mod", "modules=none") == "Mod"
    assert label("model.bimanual_input=true") == "omm-pem (OMM + PEM), bimanual input"


def test_bench_dispatches_to_the_benchmark_module(monkeypatch, capsys):
    import omm_pem.bench as bench

    seen = {}
    monkeypatch.setattr(bench, "run_from_args", lambda args, config: seen.setdefault("quick", args.quick) and 0)
    code, _, _ = run(capsys, "bench", "--quick")
    assert code == 0 and seen == {"quick": True}


def test_options_before_and_after_the_command_combine(capsys):
    args = cli._merged(cli.build_parser().parse_args(
        ["--set", "train.lr=0.5", "train", "--preset", "tiny", "--set", "train.epochs=3"]))
    config = cli.resolve_config(args)
    assert config.train.lr == 0.5 and config.train.epochs == 3 and config.model.hidden == 16


# -- bad input ---------------------------------------------------------------------------------
def test_unknown_config_key_lists_close_matches(capsys):
    code, _, err = run(capsys, "train", "--preset", "tiny", "--set", "train.lrr=1e-3")
    assert_one_line_error(code, err, "train.lrr", "train.lr")


def test_missing_config_file_and_preset(tmp_path, capsys):
    code, _, err = run(capsys, "train", "--config", tmp_path / "nope.yaml")
    assert_one_line_error(code, err, "nope.yaml")
    code, _, err = run(capsys, "train", "--preset", "quik")
    assert_one_line_error(code, err, "quick")


def test_missing_dataset_path(tmp_path, capsys):
    code, _, err = run(capsys, "train", "--preset", "tiny", "--set", "data.source=npz",
                       "--set", f"data.root={tmp_path / 'absent'}", "--out", tmp_path / "run")  # fmt: skip
    assert_one_line_error(code, err, "data.root", "absent")
    assert not (tmp_path / "run").exists()


def test_missing_and_corrupt_checkpoint(workspace, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text("earlier")
    code, _, err = run(capsys, "evaluate", tmp_path / "none.pt", "--out", out)
    assert_one_line_error(code, err, "none.pt", "does not exist")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes((workspace / "run" / "best.pt").read_bytes()[:300])
    for command in (["evaluate", corrupt, "--out", out], ["visualize", corrupt, "--index", "0", "--out", out / "x.gif"],
                    ["forecast", corrupt, "--window", "w.npz", "--out", out / "fc"]):  # fmt: skip
        code, _, err = run(capsys, *command)
        assert_one_line_error(code, err, "corrupt.pt")
    assert (out / "results.json").read_text() == "earlier" and sorted(p.name for p in out.iterdir()) == ["results.json"]


def test_bad_forecast_input(workspace, tmp_path, capsys):
    ckpt = workspace / "run" / "best.pt"
    code, _, err = run(capsys, "forecast", ckpt, "--out", tmp_path / "fc")
    assert_one_line_error(code, err, "--recording", "--window")
    code, _, err = run(capsys, "forecast", ckpt, "--recording", tmp_path / "gone.npz", "--out", tmp_path / "fc")
    assert_one_line_error(code, err, "gone.npz")
    recording = workspace / "data" / "Cut" / "subject_0" / "take_2.npz"
    code, _, err = run(capsys, "forecast", ckpt, "--recording", recording, "--start", "999", "--out", tmp_path / "fc")
    assert_one_line_error(code, err, "start_time")
    assert not list(tmp_path.iterdir())


def test_argparse_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["forecast"])
    assert exit_info.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(ValueError, match="none.pt"):
        cli.main(["evaluate", str(tmp_path / "none.pt"), "--debug"])


def test_model_and_modules_shortcuts(tmp_path, capsys):
    """``train --model NAME --modules WHICH`` is ``--set model_name=NAME --set modules=WHICH``, applied
    after every --set; a backbone trains and records its choice, an unknown name is refused."""
    args = cli._merged(cli.build_parser().parse_args(
        ["train", "--preset", "tiny", "--set", "modules=none", "--model", "cahmp", "--modules", "omm"]))
    config = cli.resolve_config(args)
    assert (config.model_name, config.modules) == ("cahmp", "omm")
    code, _, _ = run(capsys, "train", *SMALL, "--model", "mtgcn", "--modules", "pem", "--out", tmp_path / "m",
                     "--no-progress")
    assert code == 0
    saved = (tmp_path / "m" / "config.yaml").read_text()
    assert "model_name: mtgcn" in saved and "modules: pem" in saved
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", "--model", "lstm"])
    assert exit_info.value.code == 2
    assert "--model" in capsys.readouterr().err
