"""``omm-pem bench`` reports every stable key, with sane values, and writes its JSON atomically.

The timings themselves are never asserted: they are what the benchmark measures.
"""

from __future__ import annotations

import json
import subprocess

import pytest

from omm_pem import bench
from omm_pem.allocator import glibc_malloc, hugepage_tunables
from omm_pem.cli import main
from omm_pem.config import ExperimentConfig

TINY = dict(node_dim=8, hidden=8, head_hidden=8, refiner_hidden=8, refiner_width=8, bps_size=16, future=3)
KEYS = ("device", "threads", "infer_b1_ms", "infer_b128_samples_per_s", "train_b128_samples_per_s",
        "train_b128_flops_per_sample", "train_b128_flop_fraction", "train_b128_peak_mb",
        "plain_heads_train_b128_samples_per_s", "mmm_parse_mb_per_s", "elementtree_parse_mb_per_s",
        "windows_per_s")


@pytest.fixture(scope="module")
def result():
    return bench.run_benchmark(quick=True, device="cpu", threads=1, repeats=1, model=TINY)


def test_every_stable_key_is_reported(result):
    missing = [k for k in KEYS if k not in result]
    assert not missing
    assert result["device"].startswith("cpu") and result["threads"] == 1 and result["model"] == TINY
    for key in KEYS[2:]:
        assert result[key] > 0, key
    assert result["train_b128_forward_ms"] + result["train_b128_backward_ms"] < result["train_b128_step_ms"] + 1e-9
    assert 0 < result["train_b128_flop_fraction"] < 2
    assert result["plain_heads_train_b128_flops_per_sample"] < result["train_b128_flops_per_sample"]
    assert set(result["fast_paths"]) == {"whole_window_encoding", "dense_message_passing", "messages_written_backward",
                                         "lean_gru_training_pass",
                                         "refiner_selected_only_eval", "refiner_folded_eval_b1",
                                         "batched_teacher_forcing",
                                         "bps_table_training_pass", "pose_table_training_pass",
                                         "pack_objects_training_pass"}
    assert all(v["speedup"] > 0 for v in result["fast_paths"].values())
    # --quick: one lean configuration, its memory only (the full run also times each, and measures
    # recompute_gru alone and both switches without the allocator setting)
    lean = result["low_memory_variant"] if glibc_malloc() else result["recompute_variant"]
    assert "recompute_gru_variant" not in result and "train_b128_samples_per_s" not in lean
    for runs in (result["train_b128_peak_mb_runs"], lean["train_b128_peak_mb_runs"]):
        for run in runs:  # the high-water mark after each training step
            assert len(run) == result["train_b128_peak_steps"] == 3 and min(run) > 0  # quick
    assert result["train_b128_peak_mb"] >= result["train_b128_first_step_peak_mb"] > 0
    assert lean["recompute_gru"] is True and lean["recompute_refiner"] is True
    allocator = ", malloc_mmap_threshold_mb=4.0" if glibc_malloc() else ""
    settings = "recompute_gru=True, recompute_refiner=True" + allocator
    assert settings in bench.format_report(result)
    # what the tensors held (glibc's malloc, read after every ATen call) lies below the resident peak,
    # which adds torch's own code and the allocator's kept pages
    assert 0 < result["train_b128_live_peak_mb"] < result["train_b128_peak_mb"]
    assert 0 < lean["train_b128_live_peak_mb"] < result["train_b128_live_peak_mb"]
    assert result["train_b128_fresh_process_samples_per_s"] is None  # --quick: one process, the watched one
    assert "matmul rate" in bench.format_report(result)
    assert result["infer_b1_compiled_ms"] is None  # --quick does not compile (it takes minutes)
    assert "compiled inference: not measured" in bench.format_report(result)


@pytest.mark.skipif(not glibc_malloc(), reason="the C library is not glibc")
def test_fresh_processes_apply_the_allocator_setting_and_are_timed():
    import torch

    low = bench.train_memory(8, torch.device("cpu"), runs=2, steps=2, malloc_mmap_threshold_mb=4, **TINY)
    assert low["train_b128_fresh_process_samples_per_s"] > 0  # the second process's second step
    assert len(low["train_b128_peak_mb_runs"]) == 2 and low["train_b128_live_peak_mb"] > 0
    # the processes start as `omm-pem train` would start itself again: with malloc's huge pages
    # where the tunable changes anything, or with it off when asked
    assert low["malloc_hugepages_tunable"] == hugepage_tunables()
    off = bench.train_memory(8, torch.device("cpu"), runs=1, steps=1, malloc_mmap_threshold_mb=4,
                             malloc_hugepages=False, **TINY)
    want_off = None if hugepage_tunables() is None else hugepage_tunables().removesuffix("=1") + "=0"
    assert off["malloc_hugepages_tunable"] == want_off
    plain = bench.train_memory(8, torch.device("cpu"), runs=1, steps=1, **TINY)
    assert plain["malloc_hugepages_tunable"] is None  # without the threshold the environment is left alone
    huge = bench.train_memory(8, torch.device("cpu"), runs=1, steps=1, malloc_hugepages=True, **TINY)
    assert huge["malloc_hugepages_tunable"] == hugepage_tunables()  # asked for: on without a threshold too
    with pytest.raises(subprocess.CalledProcessError):  # the setting is applied in each process, checked
        bench.train_memory(8, torch.device("cpu"), runs=1, steps=1, malloc_mmap_threshold_mb=64, **TINY)


def test_the_huge_page_settings_compare_against_this_processs_own(monkeypatch):
    """A bench started again with huge pages (as ``omm-pem bench`` is, like ``omm-pem train``)
    measures the defaults without them in fresh processes, and one without them measures the
    defaults with them; an explicit setting replaces the process's own in its processes' tunables,
    while a threshold alone keeps it."""
    import torch

    import omm_pem.allocator as allocator

    cpu = torch.device("cpu")
    monkeypatch.setattr(allocator, "hugepage_mode", lambda *a: "madvise")
    monkeypatch.setattr(allocator, "_glibc_version", lambda libc: (2, 39))
    monkeypatch.setattr(allocator, "_glibc", lambda: object())
    own = f"glibc.malloc.arena_max=2:{allocator.HUGEPAGE_TUNABLE}=1"
    monkeypatch.setenv("GLIBC_TUNABLES", own)
    assert bench._process_hugepages(cpu) is True and bench._process_hugepages(torch.device("cuda")) is None
    with_them = bench._memory_variants({}, cpu, quick=False, hugepages=True)
    assert with_them["no_hugepages_variant"] == {"malloc_hugepages": False} and "hugepages_variant" not in with_them
    without = bench._memory_variants({}, cpu, quick=False, hugepages=False)
    assert without["hugepages_variant"] == {"malloc_hugepages": True} and "no_hugepages_variant" not in without
    assert set(with_them) | set(without) <= set(bench.MEMORY_VARIANTS)  # each has its row on the page
    assert bench._allocator_env(None, False)["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=0"
    assert bench._allocator_env(12.0, None) is None  # as `omm-pem train` would: the process's own stands
    assert bench._allocator_env(12.0, True) is None and bench._allocator_env(None, None) is None
    # the per-thread cache off, or glibc's own in place of the process's setting
    off = f"{allocator.TCACHE_TUNABLE}=0"
    assert bench._allocator_env(12.0, None, False)["GLIBC_TUNABLES"] == f"{own}:{off}"
    assert bench._allocator_env(None, None, True) is None  # glibc's own cache: as this process has it
    monkeypatch.setenv("GLIBC_TUNABLES", f"{own}:{off}")
    assert bench._allocator_env(None, None, False) is None
    assert bench._allocator_env(None, None, True)["GLIBC_TUNABLES"] == own
    no_huge = "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=0"
    assert bench._allocator_env(None, False, True)["GLIBC_TUNABLES"] == no_huge
    monkeypatch.setenv("GLIBC_TUNABLES", own)
    monkeypatch.setattr(allocator, "hugepage_mode", lambda *a: "always")  # the tunable decides nothing
    assert bench._process_hugepages(cpu) is None and bench._allocator_env(None, False) is None
    assert not {"hugepages_variant", "no_hugepages_variant"} & set(bench._memory_variants({}, cpu, False, None))
    assert set(bench._memory_variants({}, cpu, quick=True, hugepages=True)) == {"low_memory_variant"}


def test_the_settings_fresh_processes_run_in_turn(monkeypatch):
    """One process of each setting per round, the first round watched for the live peak, and each
    setting's result gathered from its own processes only."""
    import torch

    calls = []

    def once(batch_size, device, steps, watch, threshold, env, **config):
        calls.append((config["tag"], watch, threshold))
        size = {"a": 100.0, "b": 200.0}[config["tag"]] + len(calls)
        return [size], (size if watch else None), [1.0, 0.5 if config["tag"] == "a" else 0.25]

    monkeypatch.setattr(bench, "_train_memory_once", once)
    out = bench.train_memory_in_turn(8, torch.device("cpu"), {"a": {"tag": "a"},
                                                              "b": {"tag": "b", "malloc_mmap_threshold_mb": 4}},
                                     runs=3, steps=2)  # fmt: skip
    assert [(tag, watch) for tag, watch, _ in calls] == [("a", True), ("b", True), ("a", False), ("b", False),
                                                         ("a", False), ("b", False)]  # fmt: skip
    assert [threshold for tag, _, threshold in calls if tag == "b"] == [4, 4, 4]
    assert out["a"]["train_b128_peak_mb_runs"] == [[101.0], [103.0], [105.0]]
    assert out["b"]["train_b128_live_peak_mb"] == 202.0 and out["b"]["train_b128_peak_mb"] == 204.0
    assert out["a"]["train_b128_fresh_process_samples_per_s"] == 16.0  # 8 samples in 0.5 s
    assert out["b"]["train_b128_fresh_process_samples_per_s"] == 32.0


def test_the_longer_runs_report_their_peak_and_when_it_last_rose(monkeypatch):
    """One unwatched process per setting, with the setting's own allocator threshold, and the step
    after which the high-water mark last rose by more than 1 MB."""
    import torch

    calls = []
    marks = {"a": [500.0, 600.0, 600.5, 640.0, 640.0], "b": [700.0, 700.0, 700.0, 700.0, 700.0]}

    def once(batch_size, device, steps, watch, threshold, env, **config):
        calls.append((config["tag"], steps, watch, threshold))
        return marks[config["tag"]], None, [1.0] * steps

    monkeypatch.setattr(bench, "_train_memory_once", once)
    out = bench.train_memory_long_run(8, torch.device("cpu"), {"a": {"tag": "a"},
                                                               "b": {"tag": "b", "malloc_mmap_threshold_mb": 12}},
                                      steps=5)  # fmt: skip
    assert calls == [("a", 5, False, None), ("b", 5, False, 12)]
    assert out["a"]["train_b128_long_run_peak_mb"] == 640.0 and out["a"]["train_b128_long_run_last_rise_step"] == 4
    assert out["b"]["train_b128_long_run_last_rise_step"] == 1 and out["b"]["train_b128_long_run_steps"] == 5
    assert out["a"]["train_b128_long_run_marks"] == marks["a"]
    line = bench._long_run_line(out["a"])
    assert "over 5 steps" in line and "640 MB" in line and "after step 4" in line


def test_recomputed_work_counts_once_in_the_useful_flops():
    import torch

    # the plain paths recompute nothing; the defaults' lean GRUs and blocks, and both recomputing
    # switches, take some products again in the backward pass
    plain = bench.train_step(8, torch.device("cpu"), 1, 0, lean_gru=False, lean_refiner=False, **TINY)
    for switches in ({}, {"recompute_gru": True, "recompute_refiner": True}):
        counted = bench.train_step(8, torch.device("cpu"), 1, 0, **switches, **TINY)
        assert counted["flops_per_sample"] == pytest.approx(plain["flops_per_sample"], rel=1e-9), switches


def test_matmul_rate_counts_two_n_cubed():
    import torch

    assert bench.matmul_rate(torch.device("cpu"), sizes=(32,), repeats=2) > 1e6


def test_cli_writes_json_with_the_chosen_model(tmp_path, monkeypatch, capsys):
    seen = {}

    def fake(quick, device, threads, repeats, data, model, compiled, **allocator):
        seen.update(quick=quick, data=data, model=model, compiled=compiled, allocator=allocator)
        return {"fake": 1.0}

    monkeypatch.setattr(bench, "run_benchmark", fake)
    monkeypatch.setattr(bench, "format_report", lambda result: "report")
    out = tmp_path / "sub" / "bench.json"
    code = main(["bench", "--quick", "--no-data", "--set", "model.hidden=32", "--json", str(out)])
    assert code == 0
    # the defaults' allocator settings as `omm-pem train` would have them with the same config
    train = ExperimentConfig().train
    assert seen == {"quick": True, "data": False, "model": {"hidden": 32}, "compiled": None,
                    "allocator": {"malloc_mmap_threshold_mb": train.malloc_mmap_threshold_mb,
                                  "malloc_tcache": train.malloc_tcache}}
    assert json.loads(out.read_text()) == {"fake": 1.0}
    assert not [p for p in out.parent.iterdir() if p.name.endswith(".tmp")]
    assert main(["bench", "--quick", "--preset", "quick"]) == 0  # a preset alone chooses the model too
    assert seen["model"]["hidden"] == 128 and seen["model"]["bps_size"] == 256
    assert main(["bench"]) == 0 and seen["model"] == {}  # the defaults: the paper's model
    assert main(["bench", "--no-compile"]) == 0 and seen["compiled"] is False
    assert main(["bench", "--set", "train.malloc_tcache=true", "--set", "train.malloc_mmap_threshold_mb=null"]) == 0
    assert seen["allocator"] == {"malloc_mmap_threshold_mb": None, "malloc_tcache": True}


def test_benchmarks_page_renders_every_section(result, tmp_path):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "docs" / "scripts" / "make_benchmarks_page.py"
    spec = importlib.util.spec_from_file_location("make_benchmarks_page", script)
    page = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(page)
    (tmp_path / "b.json").write_text(json.dumps(result))
    assert page.main(["--bench", str(tmp_path / "b.json"), "--out", str(tmp_path / "b.md"), "--notes", "none"]) == 0
    text = (tmp_path / "b.md").read_text()
    for section in ("## Against the targets", "## Training", "## Memory", "## Inference", "## Fast paths",
                    "## Data path"):
        assert section in text
    assert f"read {result['infer_b1_weight_mb']:.1f} MB of weights" in text and "; compiled" not in text
    tunable = result["low_memory_variant"]["malloc_hugepages_tunable"] if glibc_malloc() else None
    lean_row = "| `recompute_gru=True`, `recompute_refiner=True`" + (
        ", `train.malloc_mmap_threshold_mb=4`" if glibc_malloc() else "") + (
        f", `GLIBC_TUNABLES={tunable}` |" if tunable else " |")
    assert lean_row in text
    assert "- malloc: " in text  # the benchmark's own process, which the rows without a tunable share
    huge = page.render_page({**result, "malloc_hugepages": True, "glibc_tunables": "glibc.malloc.hugetlb=1"})
    assert "- malloc: with glibc's transparent huge pages (`GLIBC_TUNABLES=glibc.malloc.hugetlb=1`)" in huge
    rows = page.targets(result)
    assert len(rows) == 5 and all(isinstance(met, bool) for *_, met in rows)
    # a longer process that climbs past 1 GB fails the memory target however low the shorter ones stayed
    longer = {**result, "train_b128_peak_mb": 900.0, "train_b128_long_run_peak_mb": 1030.0,
              "train_b128_long_run_steps": 40, "train_b128_long_run_last_rise_step": 33}
    memory_row = page.targets(longer)[3]
    assert memory_row[1].startswith("900 MB, 1030 MB over 40 steps (") and memory_row[3] is False
    assert page.targets({**longer, "train_b128_long_run_peak_mb": 990.0})[3][3] is True
    defaults_row = next(line for line in page.render_page(longer).splitlines() if line.startswith("| defaults |"))
    assert defaults_row.endswith("| 1030 MB over 40 steps, last rising after step 33 |")
    quick_row = next(line for line in text.splitlines() if line.startswith("| defaults |"))
    assert quick_row.endswith("|  |")  # --quick runs no longer process: the cell stays empty
    assert f"{result['infer_b1_ms']:.1f} ms" in text and "compiled" not in rows[0][1]  # --quick: not compiled
    compiled = {**result, "infer_b1_compiled_ms": 2.0, "infer_b1_compiled_eager_ms": 6.0, "infer_b1_compile_s": 90.0,
                "infer_b1_compiled_per_step_ms": 3.0, "infer_b1_compile_per_step_s": 30.0,
                "infer_b1_compiled_copies_ms": 2.5, "infer_b1_compile_copies_s": 80.0,
                "infer_b1_compiled_max_abs_diff": 1e-6, "infer_b1_compiled_mode": "default"}
    assert page.targets(compiled)[0][1:] == (f"{result['infer_b1_ms']:.1f} ms eager, 2.0 ms compiled",
                                             "authors: 40 ms", True)
    assert "(3.00x)" in page.render_page(compiled) and "(3.00x)" in bench.format_report(compiled)
    assert "(`unroll=False`) took 3.00 ms (1.50x the unrolled graph's time)" in page.render_page(compiled)
    assert "one graph per rollout step 3.00 ms" in bench.format_report(compiled)
    assert "(`share_constants=False`: a packed copy of each weight for every rollout step, as TorchInductor makes " \
           "them) it took 2.50 ms (1.25x)" in page.render_page(compiled)
    assert "without shared constants 2.50 ms (compiling 80 s)" in bench.format_report(compiled)
    assert "float32 rounding of fused kernels" in page.render_page(compiled)
    wrong = {**compiled, "infer_b1_compiled_max_abs_diff": 23.2}  # what a miscompiled graph gave
    assert "more than float32 rounding explains" in page.render_page(wrong)
    assert "MORE than float32 rounding" in bench.format_report(wrong)
    gbs = result["infer_b1_weight_mb"] * 2**20 / 2.0 / 1e6  # the weights read in the 2.0 ms compiled
    assert f"; compiled, {gbs:.1f} GB/s" in page.render_page(compiled)


def test_flop_counter_counts_in_place_products_as_their_out_of_place_form():
    import torch

    a, b, c = torch.randn(4, 5), torch.randn(5, 6), torch.randn(4, 6)
    with bench.flop_counter() as counted:
        torch.addmm(c, a, b)
    with bench.flop_counter() as in_place:
        c.clone().addmm_(a, b)
    assert counted.get_total_flops() == in_place.get_total_flops() == 2 * 4 * 5 * 6


def test_weight_traffic_counts_each_products_weight_once():
    import torch

    linear, cell = torch.nn.Linear(5, 3), torch.nn.GRUCell(4, 6)
    with torch.no_grad(), bench.WeightTraffic() as counted:
        linear(torch.randn(2, 5))  # one product: the 3 x 5 weight, whatever the rows
        linear(torch.randn(7, 5))
        cell(torch.randn(1, 4))  # two products, W_ih (18 x 4) and W_hh (18 x 6)
        torch.mv(torch.randn(8, 3), torch.randn(3))
    assert counted.bytes == 4 * (2 * 15 + 18 * 4 + 18 * 6 + 24)
    with torch.inference_mode(), bench.WeightTraffic(), pytest.raises(RuntimeError, match="torch.no_grad"):
        cell(torch.randn(1, 4))  # arrives whole: its products cannot be counted


def test_weight_reading_of_a_forecast_and_the_machine(result):
    import torch

    model, _ = bench._model_and_batch(1, torch.device("cpu"), **TINY)
    params = sum(p.numel() * 4 for p in model.parameters())
    assert result["stream_buffer_mb"] * 2**20 == params and result["stream_read_gb_per_s"] > 0
    # the forecasting stage reads its matrices at each of the 3 future steps (its BPS products once)
    fc = sum(p.numel() * 4 for name, p in model.named_parameters() if name.startswith("fc_") and p.dim() == 2)
    assert result["infer_b1_weight_mb"] * 2**20 > 2 * fc
    expected = result["infer_b1_weight_mb"] * 2**20 / (result["stream_read_gb_per_s"] * 1e9) * 1e3
    assert result["infer_b1_weight_read_ms"] == pytest.approx(expected)
    assert "MB of weights" in bench.format_report(result)


def test_inference_is_measured_on_new_data_each_call():
    """Φ keeps its products with a BPS table while the same tensor comes back; the benchmark gives
    every call its own BPS, so its FLOPs are those of a first call on new data."""
    import torch

    model, batch = bench._model_and_batch(2, torch.device("cpu"), **TINY)
    copies = list(bench._new_data(batch, 3))
    assert len({c.bps.data_ptr() for c in copies} | {batch.bps.data_ptr()}) == 4
    assert all(torch.equal(c.bps, batch.bps) and c.human is batch.human for c in copies)
    model.eval()
    with torch.inference_mode(), bench.flop_counter() as first:
        model(batch)
    measured = bench.inference(2, torch.device("cpu"), repeats=2, warmup=1, **TINY)
    assert measured["flops_per_sample"] == first.get_total_flops() / 2


def test_compiled_inference_times_every_path_in_turn_on_new_data(monkeypatch):
    """The bookkeeping of the compiled measurement, with the eager model standing in for the
    compiled ones, unrolled and per step (compiling itself is tested in test_compiled.py)."""
    import torch

    from omm_pem import model as model_package

    calls = []

    class Standin:
        def __init__(self, model, mode, unroll, share_constants):
            self.model, self.name = model, {(True, True): "compiled", (True, False): "copies"}.get(
                (unroll, share_constants), "per_step")

        def __call__(self, batch):
            calls.append((self.name, batch.bps.data_ptr()))
            with torch.no_grad():
                return self.model(batch)

    monkeypatch.setattr(model_package, "CompiledForecaster", Standin)
    measured = bench.compiled_inference(1, torch.device("cpu"), repeats=3, warmup=1, mode="default", **TINY)
    assert measured["mode"] == "default" and measured["max_abs_diff"] == 0.0  # the same eager model
    for key in ("seconds", "copies_seconds", "per_step_seconds", "eager_seconds", "compile_s", "copies_compile_s",
                "per_step_compile_s"):
        assert measured[key] > 0, key
    # the first calls (compiling), then in turn, in blocks of COMPILED_BLOCK calls; warmup + repeats = 4
    # counted calls of each need two blocks (the eager model's calls are not recorded by the stand-ins)
    block = bench.COMPILED_BLOCK
    turn = [name for name in ("compiled", "copies", "per_step") for _ in range(block)]
    assert [name for name, _ in calls] == ["compiled", "copies", "per_step"] + turn * 2
    assert len({ptr for _, ptr in calls[3:]}) == len(calls) - 3  # new data each time


def test_every_fast_path_is_timed_in_turn_with_its_plain_path(monkeypatch):
    """Each fast path and the plain path it replaces take turns in one measurement: with a stand-in
    for the turn-taking timer that gives the first function 1 s and the second 3 s (each called
    once, so both paths still run), every speed-up reads 3; a pair timed apart would not pass here."""
    import torch

    def apart(*args, **kwargs):
        raise AssertionError("a fast path timed apart from its plain path")

    def in_turn(fns, device, repeats, warmup):
        assert len(fns) == 2
        for fn in fns:
            fn()
        return [1.0, 3.0]

    monkeypatch.setattr(bench, "_median_time", apart)
    monkeypatch.setattr(bench, "_median_times_in_turn", in_turn)
    measured = bench.fast_paths(torch.device("cpu"), repeats=1, warmup=0, **TINY)
    assert set(measured) >= {"whole_window_encoding", "messages_written_backward", "refiner_folded_eval_b1"}
    assert {key: v["speedup"] for key, v in measured.items()} == {key: 3.0 for key in measured}
