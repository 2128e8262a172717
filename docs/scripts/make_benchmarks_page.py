"""Write docs/benchmarks.md from docs/benchmarks.json (the ``--json`` output of ``omm-pem bench``).

Usage::

    omm-pem bench --json docs/benchmarks.json
    python docs/scripts/make_benchmarks_page.py [--bench docs/benchmarks.json] [--out docs/benchmarks.md]
                                                [--notes docs/benchmarks_notes.md]

Every number on the page comes from the JSON; the notes (written by hand for the run at hand)
are appended at the end.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from omm_pem._atomic import atomic_write
from omm_pem.bench import MEMORY_VARIANTS, ROUNDING_TOLERANCE

#: Figures for the authors' public implementation (about 3.0 M parameters) on a machine of the
#: kind the benchmark ran on (2 cores, torch 2.13 CPU, 2 threads). Not measured by this project.
AUTHORS = {"train_b128_step_s": 3.4, "train_b128_samples_per_s": 38.0, "train_b128_peak_mb": 1800.0,
           "infer_b1_ms": 40.0, "infer_b128_s": 1.1}

FAST_PATHS = {
    "whole_window_encoding": "whole-window encoding (messages of all T steps in one call, one GRU call) "
                             "against stepping the GRU one step at a time",
    "dense_message_passing": "dense masked max over the complete graph against PyG's `EdgeConv` on an edge list",
    "messages_written_backward": "the dense messages' backward pass written out (two indices per channel "
                                 "kept) against autograd's through them (forward and backward, F_dec's "
                                 "teacher-forced window, batch 128)",
    "lean_gru_training_pass": "the graph GRU with its backward pass written out (`lean_gru`) against "
                              "autograd through `nn.GRU` (forward and backward, F_dec's teacher-forced "
                              "window, batch 128; a path for memory, not for speed)",
    "refiner_selected_only_eval": "evaluation with Φ for the selected object only against Φ for every "
                                  "(side, object) pair (whole model, batch 128)",
    "refiner_folded_eval_b1": "evaluation with Φ's BatchNorms folded into its products (fc1 and skip stacked) "
                              "against the BatchNorms as they are (whole model, batch 1)",
    "batched_teacher_forcing": "teacher-forced forecasting decoded in one batched call against step by step "
                               "(forecasting stage, batch 128)",
    "bps_table_training_pass": "Φ's products with the BPS once per object (a table row per object and "
                               "window) against once per (frame, side, object) (forward and backward, "
                               "whole model, batch 128)",
    "pose_table_training_pass": "Φ's first-layer products with each frame's pose once for all its (side, object) "
                                "pairs (`pose_table`) against the centred pose once per pair (forward and "
                                "backward, whole model, batch 128)",
    "pack_objects_training_pass": "the object heads (the OMM's φ_c1 and φ_p, the contact classifier and Φ) "
                                  "on the real objects only (`pack_objects`) against every object slot "
                                  "(forward and backward, whole model, batch 128)",
}


def targets(b: dict) -> list[tuple[str, str, str, bool]]:
    """(target, measured, reference, met) rows."""
    rate = b["matmul_flops_per_s"]
    plain, authors = b["plain_heads_train_b128_samples_per_s"], AUTHORS["train_b128_samples_per_s"]
    mmm, tree = b["mmm_parse_mb_per_s"], b["elementtree_parse_mb_per_s"]
    b1, compiled = b["infer_b1_ms"], b.get("infer_b1_compiled_ms")
    b1_text = f"{b1:.1f} ms" if compiled is None else f"{b1:.1f} ms eager, {compiled:.1f} ms compiled"
    low, mid = b.get("low_memory_variant"), b.get("recompute_gru_allocator_variant")
    alone, cached = b.get("allocator_variant"), b.get("tcache_variant")
    settings = [f"{_peak_text(v)} {name}" for name, v in
                (("with glibc's per-thread cache on (glibc's malloc as it comes)", cached),
                 ("with the allocator setting", alone), ("with `recompute_gru` and the allocator setting", mid),
                 ("with the low-memory setting", low)) if v]
    low_text = "" if not settings else f" ({'; '.join(settings)}: below)"
    return [
        ("inference, batch 1, reconstruction + 20-step forecast: at most 10 ms (the faster shipped path)",
         b1_text, f"authors: {AUTHORS['infer_b1_ms']:.0f} ms", min(b1, compiled or b1) <= 10.0),
        ("training, batch 128: at least 50 % of the measured matmul rate in model FLOPs",
         f"{100 * b['train_b128_flop_fraction']:.1f} % of {rate / 1e9:.0f} GFLOP/s", "authors: about 25 %",
         b["train_b128_flop_fraction"] >= 0.5),
        ("plain heads (the release's work), batch 128: at least 3x the authors' samples/s",
         f"{plain:.1f} samples/s ({plain / authors:.2f}x)", f"authors: {authors:.0f} samples/s",
         plain >= 3 * authors),
        ("peak memory of batch-128 training: at most 1 GB", _peak_text(b) + low_text,
         f"authors: about {AUTHORS['train_b128_peak_mb']:.0f} MB", _highest_peak(b) <= 1024),
        ("MMM parsing at least 2x a plain ElementTree parse", f"{mmm:.1f} against {tree:.1f} MB/s "
         f"({mmm / tree:.1f}x)", "", mmm >= 2 * tree),
    ]  # fmt: skip


def _highest_peak(v: dict) -> float:
    """A setting's resident peak: the median over its fresh processes, or its longer process's where
    that went higher."""
    return max(v["train_b128_peak_mb"], v.get("train_b128_long_run_peak_mb") or 0.0)


def _long_run_text(v: dict) -> str | None:
    """The longer process's peak, e.g. "999 MB over 40 steps"; None without one."""
    if v.get("train_b128_long_run_peak_mb") is None:
        return None
    return f"{v['train_b128_long_run_peak_mb']:.0f} MB over {v['train_b128_long_run_steps']} steps"


def _peak_text(v: dict) -> str:
    """The median peak, and the longer process's where there is one."""
    longer = _long_run_text(v)
    return f"{v['train_b128_peak_mb']:.0f} MB" + ("" if longer is None else f", {longer}")


def _long_run_cell(v: dict) -> str:
    """The memory table's cell for a setting's longer process, empty without one."""
    longer = _long_run_text(v)
    return "" if longer is None else f"{longer}, last rising after step {v['train_b128_long_run_last_rise_step']}"


def _rounding(diff: float) -> str:
    """What a difference between the compiled and the eager forecasts means."""
    if diff <= ROUNDING_TOLERANCE:
        return " (float32 rounding of fused kernels)"
    return (f", **more than float32 rounding explains** (above {ROUNDING_TOLERANCE:g}): either a decision "
            "(a contact or a gate) near its threshold went the other way, or the compiled graph computes "
            "something else; look before trusting its times")


def _compiled_paragraph(b: dict) -> str:
    """How the compiled models were timed, what compiling took, and how far they are from eager."""
    fast, eager = b["infer_b1_compiled_ms"], b["infer_b1_compiled_eager_ms"]
    text = (f"The compiled model (`CompiledForecaster`, the whole forward pass unrolled into one graph) was "
            f"timed in turn with the eager one on the same new data, in blocks of consecutive calls whose first "
            f"call is not counted: {fast:.2f} against {eager:.2f} ms "
            f"({eager / fast:.2f}x); its first call, which compiles, took {b['infer_b1_compile_s']:.0f} s")
    if b.get("infer_b1_compiled_copies_ms") is not None:
        copies = b["infer_b1_compiled_copies_ms"]
        text += (f". Compiled without shared constants (`share_constants=False`: a packed copy of each weight "
                 f"for every rollout step, as TorchInductor makes them) it took {copies:.2f} ms "
                 f"({copies / fast:.2f}x), and its first call {b['infer_b1_compile_copies_s']:.0f} s")
    if b.get("infer_b1_compiled_per_step_ms") is not None:
        per_step = b["infer_b1_compiled_per_step_ms"]
        text += (f". In the same turns, the same model compiled with one graph per rollout step "
                 f"(`unroll=False`) took {per_step:.2f} ms ({per_step / fast:.2f}x the unrolled graph's time), "
                 f"and its first call {b['infer_b1_compile_per_step_s']:.0f} s")
    diff = b["infer_b1_compiled_max_abs_diff"]
    return text + f". The compiled forecasts differed from the eager ones by at most {diff:.1e}{_rounding(diff)}."


def weight_reading(b: dict) -> str:
    """The batch-1 paragraph: the weights a forecast reads against the rate this machine reads memory."""
    mb, rate = b["infer_b1_weight_mb"], b["stream_read_gb_per_s"]
    paths = [("eager", b["infer_b1_ms"])]
    if b.get("infer_b1_compiled_ms") is not None:
        paths.append(("compiled", b["infer_b1_compiled_ms"]))
    speeds = [(name, mb * 2**20 / ms / 1e6) for name, ms in paths]  # bytes per ms / 1e6 = GB/s
    achieved = "; ".join(f"{name}, {gbs:.1f} GB/s ({100 * gbs / rate:.1f} % of it)" for name, gbs in speeds)
    return (f"What batch 1 must read: one forecast's matrix products read {mb:.1f} MB of weights (counted with "
            "`omm_pem.bench.WeightTraffic`, each product's weight operand once; the model's parameters are "
            f"{b['stream_buffer_mb']:.1f} MB). This machine reads memory at {rate:.1f} GB/s "
            "(`omm_pem.bench.stream_rate`: a sum over a buffer the size of the parameters, the set a forecast "
            f"cycles through), so reading those weights takes at least {b['infer_b1_weight_read_ms']:.2f} ms. "
            f"The forecasts above read them at: {achieved}.")


DEFAULT_MODEL = "the defaults: the paper's model at KIT MoCap sizes"


def _settings(variant: dict) -> str:
    """A variant's settings as they are written in a config: the model's switches, the trainer's allocator."""
    switches = ("lean_gru", "lean_refiner", "recompute_gru", "recompute_refiner")
    parts = [f"`{k}={variant[k]}`" for k in switches if k in variant]
    if "malloc_mmap_threshold_mb" in variant:
        threshold = variant["malloc_mmap_threshold_mb"]
        parts.append(f"`train.malloc_mmap_threshold_mb={'null' if threshold is None else f'{threshold:g}'}`")
    if "malloc_tcache" in variant:
        parts.append(f"`train.malloc_tcache={str(variant['malloc_tcache']).lower()}`")
    if variant.get("malloc_hugepages_tunable"):
        parts.append(f"`GLIBC_TUNABLES={variant['malloc_hugepages_tunable']}`")
    return ", ".join(parts)


def _malloc_text(b: dict) -> str:
    """The bullet on the benchmark process's allocator."""
    own = b.get("malloc_hugepages")
    if own is None:
        text = ("glibc's transparent huge pages not asked for either way "
                "(or the tunable decides nothing here).")
    else:
        text = (f"{'with' if own else 'without'} glibc's transparent huge pages "
                f"(`GLIBC_TUNABLES={b.get('glibc_tunables') or ''}`)"
                + ("; `omm-pem bench` starts itself again with them, as `omm-pem train` does." if own else "."))
    threshold, tcache = b.get("malloc_mmap_threshold_mb"), b.get("malloc_tcache")
    if threshold is not None:
        text += (f" The defaults' threshold `train.malloc_mmap_threshold_mb={threshold:g}` holds in this process "
                 "and in the defaults' fresh ones.")
    if tcache is not None:
        tunables = b.get("malloc_hugepages_tunable") or b.get("glibc_tunables") or ""
        text += (f" The defaults' fresh processes ran with `train.malloc_tcache={str(tcache).lower()}` "
                 f"(`GLIBC_TUNABLES={tunables}`).")
    return text


def render_page(b: dict, notes: str | None = None) -> str:
    """The Markdown of docs/benchmarks.md."""
    rate = b["matmul_flops_per_s"]
    load = [round(x, 2) for x in b.get("load_average_start", [])]
    load_end = [round(x, 2) for x in b.get("load_average_end", [])]
    lines = [
        "# Benchmarks", "",
        "Generated by `python docs/scripts/make_benchmarks_page.py` from `docs/benchmarks.json`, the output of "
        "`omm-pem bench --json docs/benchmarks.json`; do not edit by hand. Speed targets are measured here, "
        "never asserted in tests.", "",
        "## How the numbers were made", "",
        f"- Machine: {b['device']}, torch {b['torch']}, {b['threads']} threads; load average (1, 5, 15 min) "
        f"{load} at the start and {load_end} at the end; {b['wall_s']:.0f} s in all.",
        f"- malloc: {_malloc_text(b)}",
        f"- Model: {b['parameters']:,} parameters ({b.get('model') or DEFAULT_MODEL}); "
        f"the plain-heads ablation {b['plain_heads_parameters']:,}. Batches are random windows with the batch "
        "contract's padding (1 to 8 real objects of 8 slots).",
        f"- Every time is the median of {b['repeats']} runs after warm-up (batch 1 inference: of "
        f"{3 * b['repeats']}); FLOPs are counted with `torch.utils.flop_counter` (a multiply-add is 2); the "
        f"reference rate is this machine's best float32 matrix-multiply rate over n = 512, 1024 and 2048, "
        f"measured at the start and the end of the run: {rate / 1e9:.1f} GFLOP/s.",
        f"- Peak memory: the peak resident set size of a fresh process that builds the model and trains it for "
        f"{b.get('train_b128_peak_steps', 1)} steps at batch 128 (forward, backward, Adam; torch itself included, "
        "about 260 MB), the median over fresh processes "
        f"({', '.join(f'{max(r):.0f}' for r in b.get('train_b128_peak_mb_runs', []))} MB); after the first step "
        f"alone it was {b.get('train_b128_first_step_peak_mb', b['train_b128_peak_mb']):.0f} MB.",
        "", "## Against the targets", "", "| target | measured | reference | met |", "|---|---|---|---|",
    ]  # fmt: skip
    for target, measured, ref, met in targets(b):
        lines.append(f"| {target} | {measured} | {ref} | {'yes' if met else '**no**'} |")
    lines += ["", "## Training", "",
              "| model | batch | forward (ms) | backward (ms) | optimiser (ms) | samples/s | MFLOP/sample | "
              "fraction of the matmul rate |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for bs in (32, 128):
        if f"train_b{bs}_step_ms" in b:
            lines.append(f"| reference (OMM + PEM) | {bs} | {b[f'train_b{bs}_forward_ms']:.0f} | "
                         f"{b[f'train_b{bs}_backward_ms']:.0f} | {b[f'train_b{bs}_optimizer_ms']:.1f} | "
                         f"{b[f'train_b{bs}_samples_per_s']:.1f} | {b[f'train_b{bs}_flops_per_sample'] / 1e6:.0f} | "
                         f"{100 * b[f'train_b{bs}_flop_fraction']:.1f} % |")  # fmt: skip
    lines.append(f"| plain heads (w/o OMM + PEM) | 128 | | | | {b['plain_heads_train_b128_samples_per_s']:.1f} | "
                 f"{b['plain_heads_train_b128_flops_per_sample'] / 1e6:.0f} | "
                 f"{100 * b['plain_heads_train_b128_flop_fraction']:.1f} % |")  # fmt: skip
    lines += ["", "## Memory", "",
              "Batch-128 training. The resident peak is that of a fresh process (torch's own code and data "
              "included) over the steps above, the median over processes; the live peak is the most that the "
              "tensors and torch's other allocations held at any moment (glibc's `mallinfo2`, read after every "
              "ATen call, in the first of those processes): the difference is mostly freed memory that "
              "the allocator keeps resident. The switches trade time for memory; the FLOPs counted are the "
              "useful ones (what is recomputed counts once). The allocator setting "
              "`train.malloc_mmap_threshold_mb` (glibc's malloc maps every block of at least that many MB that "
              "its heap has no room for on its own and returns it when freed; each row names its value) "
              "holds for a whole process, so the speed of a row with it is that of the steps after the first "
              "in those fresh processes (the last column, for every row). The fresh processes of all the rows "
              "ran in turn, one of each row per round, so that the last column compares the rows on a host "
              "whose speed drifts. "
              "`omm-pem train` starts itself again with glibc's tunables: its per-thread cache of small freed "
              "chunks off (`train.malloc_tcache`, off by default) and, where the kernel hands out transparent "
              "huge pages only on request, huge pages (`train.malloc_hugepages`, on by default; both "
              "`omm_pem.allocator.exec_with_malloc_tunables`); the rows show the `GLIBC_TUNABLES` value their "
              "processes started with where it differs from the benchmark's own (`glibc.malloc.hugetlb=0`: "
              "without huge pages; `=1`: with them; `glibc.malloc.tcache_count=0`: the cache off); the rows "
              "without one, the first included, ran as the "
              "benchmark's own process did (above: malloc), in this process and in their fresh ones.",
              "",
              "The defaults and the settings under 1 GB also ran once for longer, in one more fresh process "
              "each: their column gives that process's peak and the step after which its high-water mark "
              "last rose (by more than 1 MB). The peak keeps rising for tens of steps as the heap fragments, "
              "so the shorter processes' peak is a lower bound of a training run's; a target counts as met "
              "only where the longer run stays under it too.",
              "",
              "| configuration | samples/s | fraction of the matmul rate | resident peak | after the first step "
              "| live peak | samples/s in the fresh processes | longer run |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    configs = [("defaults", b)] + [(_settings(b[key]), b[key]) for key in MEMORY_VARIANTS if key in b]
    for name, v in configs:
        fraction, speed = v.get("train_b128_flop_fraction"), v.get("train_b128_samples_per_s")
        live, fresh = v.get("train_b128_live_peak_mb"), v.get("train_b128_fresh_process_samples_per_s")
        lines.append(f"| {name} | {'' if speed is None else f'{speed:.1f}'} | "
                     f"{'' if fraction is None else f'{100 * fraction:.1f} %'} | {v['train_b128_peak_mb']:.0f} MB "
                     f"({', '.join(f'{max(r):.0f}' for r in v.get('train_b128_peak_mb_runs', []))}) | "
                     f"{v.get('train_b128_first_step_peak_mb', v['train_b128_peak_mb']):.0f} MB | "
                     f"{'' if live is None else f'{live:.0f} MB'} | "
                     f"{'' if fresh is None else f'{fresh:.1f}'} | {_long_run_cell(v)} |")  # fmt: skip
    lines += ["", "## Inference", "", "| batch | time | samples/s | MFLOP/sample |", "|---|---|---|---|",
              f"| 1 | {b['infer_b1_ms']:.1f} ms | {1e3 / b['infer_b1_ms']:.1f} | |",
              f"| 128 | {128 / b['infer_b128_samples_per_s'] * 1e3:.0f} ms | {b['infer_b128_samples_per_s']:.0f} | "
              f"{b['infer_flops_per_sample'] / 1e6:.0f} |",
              *([f"| 1, compiled (`CompiledForecaster`, `{b['infer_b1_compiled_mode']}`) | "
                 f"{b['infer_b1_compiled_ms']:.1f} ms | {1e3 / b['infer_b1_compiled_ms']:.1f} | |"]
                if b.get("infer_b1_compiled_ms") is not None else []),
              *([f"| 1, compiled without shared constants (`share_constants=False`) | "
                 f"{b['infer_b1_compiled_copies_ms']:.1f} ms | {1e3 / b['infer_b1_compiled_copies_ms']:.1f} | |"]
                if b.get("infer_b1_compiled_copies_ms") is not None else []),
              *([f"| 1, compiled one graph per rollout step (`unroll=False`) | "
                 f"{b['infer_b1_compiled_per_step_ms']:.1f} ms | {1e3 / b['infer_b1_compiled_per_step_ms']:.1f} | |"]
                if b.get("infer_b1_compiled_per_step_ms") is not None else []),
              "", "Full reconstruction (10 observed frames) and 20-step autoregressive forecast, evaluation mode.",
              *(["", _compiled_paragraph(b)] if b.get("infer_b1_compiled_ms") is not None else []),
              *(["", weight_reading(b)] if "infer_b1_weight_mb" in b else []),
              "", "## Fast paths against the plain paths they replace", "",
              "Measured in the same run on the same inputs, each fast path in turn with its plain path (one call "
              "of each per round, so that a host whose speed drifts slows both alike); each fast path is a switch "
              "and is tested for equality with its plain path.", "",
              "| fast path | fast (ms) | plain (ms) | plain / fast |", "|---|---|---|---|"]  # fmt: skip
    for name, v in b["fast_paths"].items():
        lines.append(f"| {FAST_PATHS.get(name, name)} | {v['fast_s'] * 1e3:.1f} | {v['plain_s'] * 1e3:.1f} | "
                     f"{v['speedup']:.2f}x |")
    lines += ["", "## Data path", "", "Measured in a fresh process (`omm_pem.bench.data_path_fresh_process`).", "",
              "| what | rate |", "|---|---|",
              f"| synthetic generation | {b['synthetic_recordings_per_s']:.1f} recordings/s |",
              f"| MMM parsing (`parse_mmm`), a {b['mmm_file_mb']:.1f} MB synthetic recording "
              f"| {b['mmm_parse_mb_per_s']:.1f} MB/s |",
              "| plain ElementTree parse and extraction of the same file "
              f"| {b['elementtree_parse_mb_per_s']:.1f} MB/s |",
              f"| windowing (extract + collate, BPS off) | {b['windows_per_s']:,.0f} windows/s |"]  # fmt: skip
    if notes:
        lines += ["", notes.strip()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    here = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bench", default=str(here / "benchmarks.json"), help="the omm-pem bench JSON")
    parser.add_argument("--out", default=str(here / "benchmarks.md"), help="the page to write")
    parser.add_argument("--notes", default=str(here / "benchmarks_notes.md"),
                        help="Markdown appended at the end, if the file exists")
    args = parser.parse_args(argv)
    bench = json.loads(Path(args.bench).read_text(encoding="utf-8"))
    notes = Path(args.notes).read_text(encoding="utf-8") if Path(args.notes).is_file() else None
    out = Path(args.out)
    text = render_page(bench, notes)
    atomic_write(out, lambda handle: handle.write(text))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
