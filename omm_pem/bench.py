"""``omm-pem bench``: what the model and the data path cost on this machine, measured honestly.

At KIT MoCap sizes with the default model (``ForecasterConfig()``) it measures

- a training step at batch 32 and 128, forward, backward and optimiser step separately, for the
  full model and for the plain-heads ablation (the equal-work comparison with the authors' release);
- inference: the full reconstruction + 20-step forecast at batch 1 (latency) and 128 (throughput);
  at batch 1 also compiled (:class:`~omm_pem.CompiledForecaster`: unrolled, unrolled without
  shared constants, and one graph per rollout step), timed in turn with the eager model, unless
  ``--quick`` or ``--no-compile`` (compiling takes minutes);
- FLOPs per sample, counted with ``torch.utils.flop_counter``, and the achieved FLOP rate as a
  fraction of this machine's own float32 matrix-multiply rate, measured in the same run;
- for batch 1, where the matrix products have a few rows, the bytes of weights a forecast's
  products read (:class:`WeightTraffic`) and the time this machine takes to read that much memory
  (:func:`stream_rate`, measured in the same run): a lower bound on the forecast's time;
- peak memory of batch-128 training over :data:`PEAK_STEPS` optimiser steps (3 with
  ``--quick``), and after the first, in fresh processes, those of every setting in turn
  (:func:`train_memory_in_turn`), and for the defaults and the settings under 1 GB over
  :data:`LONG_PEAK_STEPS` steps in one more process each (:func:`train_memory_long_run`, not with
  ``--quick``); the peak is, on a CPU, the peak resident set size of that
  process, torch included, and on CUDA ``torch.cuda.max_memory_allocated``; beside it the live peak
  (:func:`train_memory`: what was allocated, before the allocator's kept pages), also, on a CPU,
  with ``nn.GRU`` in place of the lean graph GRUs (``lean_gru=False``), with Φ's blocks keeping
  their inner layers' activations (``lean_refiner=False``), with the
  memory-for-time switches ``recompute_gru`` and ``recompute_refiner``, and on a CPU with glibc
  with the low-memory setting: both switches and ``train.malloc_mmap_threshold_mb`` =
  :data:`LOW_MEMORY_MMAP_THRESHOLD_MB`, timed in its own processes, which get malloc's huge pages
  as ``omm-pem train`` would (:func:`omm_pem.allocator.hugepage_tunables`), and, where those
  change anything, the same setting without them, and the defaults the other way round from
  this process (without huge pages where it has them, with them where it has not); also the
  defaults with glibc's per-thread cache on (``train.malloc_tcache=True``, glibc's malloc as it
  comes), with a threshold of :data:`ALLOCATOR_MMAP_THRESHOLD_MB` alone, and ``recompute_gru``
  alone with a threshold of :data:`RECOMPUTE_GRU_MMAP_THRESHOLD_MB` (with ``--quick``: the
  low-memory setting alone, memory only);
- each fast path against the plain path it replaces (whole-window encoding vs step-by-step,
  dense vs PyG message passing, refiner for the selected object vs all, batched teacher-forced
  decoding vs stepping, Φ's products with each frame's pose once vs once per (side, object), the
  object heads on the real objects vs every slot in training);
- the data path: synthetic generation, MMM parsing (and a plain ElementTree parse of the same file),
  windowing.

Every time is the median of repeated runs after warm-up; the thread count is stated. CUDA timings
synchronise the device around each measured region.

``omm-pem bench`` runs in a process like the one ``omm-pem train`` trains in: it starts itself
again with malloc's tunables where they change anything (glibc's per-thread cache off unless
``train.malloc_tcache``, huge pages unless ``train.malloc_hugepages`` is false; ``--set``), or
where ``GLIBC_TUNABLES`` sets them already leaves them; the result's ``malloc_hugepages`` says what
this process had (None: not asked for either way), ``glibc_tunables`` its tunables, and
``malloc_tcache`` and ``malloc_mmap_threshold_mb`` the defaults' allocator settings. :func:`run_benchmark` called from
Python measures the process it is called in.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

if TYPE_CHECKING:
    from .config import ExperimentConfig

__all__ = ["run_benchmark", "add_arguments", "main", "matmul_rate", "stream_rate", "WeightTraffic", "weight_reading",
           "ROUNDING_TOLERANCE", "data_path", "data_path_fresh_process", "MEMORY_VARIANTS"]


#: The largest difference between compiled and eager forecasts (in the data's units) that float32
#: rounding of fused kernels explains; the measured ones are about 1e-5.
ROUNDING_TOLERANCE = 1e-3


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_time(fn: Callable[[], Any], device: torch.device, repeats: int, warmup: int) -> float:
    """The median seconds of ``repeats`` calls of ``fn`` after ``warmup`` uncounted ones."""
    return _median_times_in_turn([fn], device, repeats, warmup)[0]


def _median_times_in_turn(fns: Sequence[Callable[[], Any]], device: torch.device, repeats: int,
                          warmup: int) -> list[float]:
    """:func:`_median_time` of each of ``fns``, their calls taking turns (one each per round), so
    that a change in the machine's speed during the measurement hits them all alike."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, kept in zip(fns, times, strict=True):
            _sync(device)
            start = time.perf_counter()
            fn()
            _sync(device)
            kept.append(time.perf_counter() - start)
    return [statistics.median(kept) for kept in times]


def matmul_rate(device: torch.device, sizes: tuple[int, ...] = (512, 1024, 2048), repeats: int = 10) -> float:
    """This machine's float32 matrix-multiply rate, FLOP/s: the best over square sizes n of the
    median rate of n × n products (2n³ FLOPs each). The best, so that a fraction of it is not
    flattered by a size the library happens to be slow at."""
    best = 0.0
    for n in sizes:
        a = torch.randn(n, n, device=device)
        b = torch.randn(n, n, device=device)
        seconds = _median_time(lambda: torch.mm(a, b), device, repeats, warmup=3)  # noqa: B023
        best = max(best, 2 * n**3 / seconds)
    return best


def _addmm_flops(self_shape, a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
    """``self + a @ b``: 2·m·k·n, as ``torch.utils.flop_counter`` counts ``addmm``."""
    (m, k), n = a_shape, b_shape[1]
    return 2 * m * k * n


def flop_counter():
    """``torch.utils.flop_counter.FlopCounterMode`` that also counts the in-place ``addmm_`` (the
    model accumulates products into one buffer with it; PyTorch's counter has no formula for it
    and would count those products as zero)."""
    from torch.utils.flop_counter import FlopCounterMode

    return FlopCounterMode(display=False, custom_mapping={torch.ops.aten.addmm_: _addmm_flops})


class WeightTraffic(TorchDispatchMode):
    """Within the block, the bytes of the weight operand of every matrix product, each product
    counted once: ``B`` of ``A @ B`` (``mm``, ``addmm``, ``addmm_``, ``bmm``, ``baddbmm``,
    ``matmul``), the weight of ``linear`` and the matrix of ``mv`` and ``addmv``.

    For a batch-1 forecast this is the memory its products must read besides their few input rows.
    Where the weights of a rollout step do not stay in a core's cache until the next step, every
    product reads its weights again, and the forecast takes at least these bytes over the rate at
    which the machine reads memory (:func:`stream_rate`).

    Count under ``torch.no_grad``: there the GRUs arrive as their products. Under
    ``torch.inference_mode`` a GRU arrives whole, and the mode raises ``RuntimeError``.

    Attributes:
        bytes (int): the total so far.
    """

    _LAST = {"mm", "addmm", "addmm_", "bmm", "baddbmm", "baddbmm_", "matmul"}  # the weight is the last matrix
    _FIRST = {"mv", "addmv", "addmv_"}  # the matrix comes before the vector
    #: ops whose products cannot be read from their arguments (they decompose under torch.no_grad)
    _WHOLE = {"gru", "gru_cell", "lstm", "lstm_cell", "rnn_tanh", "rnn_relu", "rnn_tanh_cell", "rnn_relu_cell",
              "einsum", "bilinear"}

    def __init__(self) -> None:
        super().__init__()
        self.bytes = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name in self._WHOLE:
            raise RuntimeError(f"WeightTraffic: aten.{name} arrived whole, as under torch.inference_mode; "
                               "count under torch.no_grad(), where it arrives as its products")
        weight = None
        if name == "linear":
            weight = args[1]
        elif name in self._LAST or name in self._FIRST:
            matrices = [a for a in args if isinstance(a, torch.Tensor) and a.dim() >= 2]
            weight = matrices[-1] if name in self._LAST else matrices[0]
        if weight is not None:
            self.bytes += weight.numel() * weight.element_size()
        return func(*args, **(kwargs or {}))


def stream_rate(device: torch.device, nbytes: int, repeats: int = 20) -> float:
    """This machine's rate of reading memory, bytes/s: the median time of summing a float32
    buffer of ``nbytes`` (a sum reads every byte once and does next to no arithmetic), the best of
    three rounds."""
    buffer = torch.randn(max(1, nbytes // 4), device=device)
    return max(buffer.numel() * 4 / _median_time(buffer.sum, device, repeats, warmup=3) for _ in range(3))


def _model_and_batch(batch_size: int, device: torch.device, **config):
    from .data.random_batch import random_batch
    from .model import BimanualForecaster, ForecasterConfig

    cfg = ForecasterConfig(**config)
    torch.manual_seed(0)
    model = BimanualForecaster(cfg).to(device)
    batch = random_batch(batch_size, num_joints=cfg.num_joints, fingers=cfg.fingers, num_objects=cfg.num_objects,
                         markers=cfg.markers, num_classes=cfg.num_classes, bps_size=cfg.bps_size,
                         observed=cfg.observed, future=cfg.future, seed=0).to(device)
    return model, batch


def _loss_fn(model, device):
    from .losses import ForecastLoss

    return ForecastLoss(torch.tensor(model.config.arm_index)).to(device)


def train_step(batch_size: int, device: torch.device, repeats: int, warmup: int, **config) -> dict[str, float]:
    """Median forward, backward and optimiser times of one training step, and FLOPs per sample."""
    from .grabnet import GrabNetRefiner, ResBlock
    from .graph_gru import GraphGRU

    model, batch = _model_and_batch(batch_size, device, **config)
    model.train()
    loss_fn = _loss_fn(model, device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    parts: dict[str, list[float]] = {"forward": [], "backward": [], "optimizer": []}
    for i in range(warmup + repeats):
        _sync(device)
        t0 = time.perf_counter()
        loss = loss_fn(model(batch), batch)["total"]
        _sync(device)
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        _sync(device)
        t2 = time.perf_counter()
        opt.step()
        _sync(device)
        t3 = time.perf_counter()
        if i >= warmup:
            for name, value in zip(parts, (t1 - t0, t2 - t1, t3 - t2), strict=True):
                parts[name].append(value)
    # Useful FLOPs: what is recomputed in the backward pass (``recompute_gru``, ``recompute_refiner``,
    # the n third of the recurrent product that the lean GRUs take again, the products that Φ's
    # lean blocks take again) is counted once.
    switches = [(m, "recompute") for m in model.modules() if isinstance(m, (GraphGRU, GrabNetRefiner))]
    switches += [(m, "lean") for m in model.modules() if isinstance(m, (GraphGRU, ResBlock))]
    flags = [getattr(m, name) for m, name in switches]
    for m, name in switches:
        setattr(m, name, False)
    with flop_counter() as counter:
        loss = loss_fn(model(batch), batch)["total"]
        loss.backward()
    for (m, name), flag in zip(switches, flags, strict=True):
        setattr(m, name, flag)
    result = {name: statistics.median(values) for name, values in parts.items()}
    result["step"] = sum(result.values())
    result["samples_per_s"] = batch_size / result["step"]
    result["flops_per_sample"] = counter.get_total_flops() / batch_size
    result["parameters"] = sum(p.numel() for p in model.parameters())
    return result


def _new_data(batch, calls: int):
    """``calls`` batches equal to ``batch``, each with its own BPS tensor: Φ keeps its products with
    a BPS table for as long as the same tensor comes back (a rollout), so timing the same batch
    over and over would credit it with work that new data does not spare."""
    if batch.bps is None:
        return iter([batch] * calls)
    return iter([dataclasses.replace(batch, bps=batch.bps.clone()) for _ in range(calls)])


def inference(batch_size: int, device: torch.device, repeats: int, warmup: int, **config) -> dict[str, float]:
    """Median time of the full reconstruction + forecast in evaluation mode, on new data each call."""
    model, batch = _model_and_batch(batch_size, device, **config)
    model.eval()
    batches = _new_data(batch, warmup + repeats + 1)
    with torch.inference_mode():
        seconds = _median_time(lambda: model(next(batches)), device, repeats, warmup)
        with flop_counter() as counter:
            model(next(batches))
    return {"seconds": seconds, "samples_per_s": batch_size / seconds,
            "flops_per_sample": counter.get_total_flops() / batch_size}


def weight_reading(device: torch.device, **config) -> dict[str, float]:
    """What a batch-1 forecast must read: the bytes of its products' weights (:class:`WeightTraffic`,
    one forecast on new data, as :func:`inference` times it) and of the model's parameters."""
    model, batch = _model_and_batch(1, device, **config)
    model.eval()
    first, counted = _new_data(batch, 2)
    with torch.no_grad():
        model(first)  # Φ folds its BatchNorms into its weights once per model, as before the timed calls
        with WeightTraffic() as traffic:  # the work inference() times; its products decomposed
            model(counted)
    return {"weight_bytes": traffic.bytes,
            "parameter_bytes": sum(p.numel() * p.element_size() for p in model.parameters())}


#: Consecutive calls of one model in :func:`compiled_inference`'s turns; the first of each block
#: is not counted, as it refills the caches that the other models' calls emptied.
COMPILED_BLOCK = 4


def compiled_inference(batch_size: int, device: torch.device, repeats: int, warmup: int,
                       mode: str = "max-autotune-no-cudagraphs", **config) -> dict[str, float]:
    """:class:`~omm_pem.CompiledForecaster` (unrolled, the default) against the same compiled
    without shared constants (``share_constants=False``: a packed copy of each weight per rollout
    step), compiled one graph per rollout step (``unroll=False``) and the eager model, on the same
    new data, in this run: each one's first call (it compiles), the medians of later calls, and the
    largest difference between the compiled and the eager forecasts (of any compiled model).

    The models take turns in blocks of :data:`COMPILED_BLOCK` calls, so that a change in the
    machine's load hits all of them; the first call of a block is not counted. A forecaster in
    use runs one model again and again, with its weights in cache, and the unshared graph's 60 MB
    of constants would otherwise empty the cache before each call of the others."""
    from .model import CompiledForecaster

    model, batch = _model_and_batch(batch_size, device, **config)
    model.eval()
    with torch.no_grad():
        want = model(batch).forecast
    runs: dict[str, Callable[[Any], Any]] = {}
    compile_s: dict[str, float] = {}
    diff = 0.0
    for name, unroll, share in (("compiled", True, True), ("copies", True, False), ("per_step", False, True)):
        runs[name] = CompiledForecaster(model, mode=mode, unroll=unroll, share_constants=share)
        start = time.perf_counter()
        out = runs[name](batch)
        _sync(device)
        compile_s[name] = time.perf_counter() - start
        diff = max(diff, (out.forecast.human - want.human).abs().max().item(),
                   (out.forecast.objects - want.objects).abs().max().item())
    runs["eager"] = model
    counted = COMPILED_BLOCK - 1
    turns = -(-(warmup + repeats) // counted)  # enough blocks for warmup + repeats counted calls
    batches = _new_data(batch, len(runs) * turns * COMPILED_BLOCK)
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    with torch.no_grad():
        for _ in range(turns):
            for name, run in runs.items():
                for call in range(COMPILED_BLOCK):
                    _sync(device)
                    t0 = time.perf_counter()
                    run(next(batches))
                    _sync(device)
                    if call:
                        seconds[name].append(time.perf_counter() - t0)
    median = {name: statistics.median(values[warmup:]) for name, values in seconds.items()}
    return {"seconds": median["compiled"], "copies_seconds": median["copies"], "per_step_seconds": median["per_step"],
            "eager_seconds": median["eager"], "compile_s": compile_s["compiled"],
            "copies_compile_s": compile_s["copies"], "per_step_compile_s": compile_s["per_step"],
            "max_abs_diff": diff, "mode": mode}


def fast_paths(device: torch.device, repeats: int, warmup: int, **config) -> dict[str, dict[str, float]]:
    """Each fast path against the plain path it replaces, on the same inputs, in this run."""
    from .grabnet import GrabNetRefiner
    from .graph_gru import GraphGRU, edge_messages
    from .model import ForecasterConfig

    out: dict[str, dict[str, float]] = {}
    c = ForecasterConfig(**config)
    B, T, E, C, H = 128, c.observed + c.future - 1, c.num_objects + 1, c.node_dim, c.hidden
    v = torch.randn(B, T, E, C, device=device)
    mask = torch.ones(B, E, dtype=torch.bool, device=device)
    mask[: B // 2, 5:8] = False
    gru = GraphGRU(C, H).to(device)
    ref = GraphGRU(C, H, message="pyg").to(device)
    ref.load_state_dict(gru.state_dict())

    def stepping():
        h = gru.initial_state(gru.messages(v[:, 0], mask))
        for t in range(T):
            h = gru.step(v[:, t], mask, h)

    # every fast path and its plain one take turns, one call each per round (_median_times_in_turn):
    # the host's drift between two runs one after the other can exceed the difference
    with torch.no_grad():
        out["whole_window_encoding"] = _pair_in_turn(lambda: gru.encode(v, mask), stepping, device, repeats, warmup)
        out["dense_message_passing"] = _pair_in_turn(lambda: gru.messages(v, mask), lambda: ref.messages(v, mask),
                                                     device, repeats, warmup)  # fmt: skip
    x, seed = v.clone().requires_grad_(True), torch.randn(B, T, E, 2 * C, device=device)

    def messages_and_gradient(written: bool) -> Callable[[], Any]:  # as F_dec's teacher-forced training pass
        return lambda: torch.autograd.grad(edge_messages(x, mask.view(B, 1, E), written_backward=written), x, seed)

    out["messages_written_backward"] = _pair_in_turn(messages_and_gradient(True), messages_and_gradient(False),
                                                     device, repeats, warmup)  # fmt: skip
    if device.type == "cpu":  # the lean GRU runs on a CPU only; elsewhere both are nn.GRU
        weights = torch.randn(B, T, E, H, device=device)

        def gru_and_gradients():  # as F_dec's teacher-forced training pass
            torch.autograd.grad((gru.encode(x, mask)[0] * weights).sum(), [x, *gru.parameters()])

        # plain: autograd through nn.GRU
        out["lean_gru_training_pass"] = _switch_in_turn([gru], "lean", gru.lean, gru_and_gradients,
                                                        device, repeats, warmup)

    model, batch = _model_and_batch(128, device, **config)
    model.eval()
    one, one_batch = _model_and_batch(1, device, **config)
    one.eval()
    pem = model.fc_heads.pem
    batches = _new_data(batch, 2 * (repeats + warmup))  # made outside inference mode, as a loader's are
    ones = _new_data(one_batch, 2 * (3 * repeats + warmup))
    with torch.inference_mode():
        out["refiner_selected_only_eval"] = _switch_in_turn(  # plain: Φ for every (side, object) pair
            [pem], "selected_in_eval", pem.selected_in_eval, lambda: model(next(batches)), device, repeats, warmup)
        refiners = [m for m in one.modules() if isinstance(m, GrabNetRefiner)]
        out["refiner_folded_eval_b1"] = _switch_in_turn(  # plain: the BatchNorms as they are
            refiners, "fold_in_eval", True, lambda: one(next(ones)), device, 3 * repeats, warmup)
        past = batch.past("human"), batch.past("fingers"), batch.past("objects")
        out["batched_teacher_forcing"] = _pair_in_turn(
            lambda: model.forecast(batch, *past, teacher_forcing=True, batched=True),
            lambda: model.forecast(batch, *past, teacher_forcing=True, batched=False), device, repeats, warmup)
    model.train()
    loss_fn = _loss_fn(model, device)
    pems = [heads.pem for heads in (getattr(model, "rec_heads", None), model.fc_heads) if heads is not None]

    def training_pass():
        loss_fn(model(batch), batch)["total"].backward()

    out["bps_table_training_pass"] = _switch_in_turn(  # plain: one BPS row per (row, side, object)
        pems, "bps_table", model.config.bps_table, training_pass, device, repeats, warmup)
    out["pose_table_training_pass"] = _switch_in_turn(  # plain: the pose gathered per (row, side, object)
        pems, "pose_table", model.config.pose_table, training_pass, device, repeats, warmup)
    packers = [m for m in model.modules() if hasattr(m, "pack_objects")]  # the PEMs (Φ, φ_c2), the OMMs
    out["pack_objects_training_pass"] = _switch_in_turn(  # plain: every object slot, padded or not
        packers, "pack_objects", model.config.pack_objects, training_pass, device, repeats, warmup)
    return out


def _pair_in_turn(fast_fn: Callable[[], Any], plain_fn: Callable[[], Any], device: torch.device, repeats: int,
                  warmup: int) -> dict[str, float]:
    """A fast path's and its plain path's median seconds, timed in turn (:func:`_median_times_in_turn`)."""
    fast, slow = _median_times_in_turn([fast_fn, plain_fn], device, repeats, warmup)
    return {"fast_s": fast, "plain_s": slow, "speedup": slow / fast}


def _switch_in_turn(modules: Sequence[torch.nn.Module], name: str, setting: bool, fn: Callable[[], Any],
                    device: torch.device, repeats: int, warmup: int) -> dict[str, float]:
    """``fn`` with the attribute ``name`` of every module True (fast) and False (plain), timed in
    turn (:func:`_median_times_in_turn`); the attribute is left at ``setting``."""
    def switched(on: bool) -> Callable[[], Any]:
        def run():
            for m in modules:
                setattr(m, name, on)
            fn()
        return run

    try:
        return _pair_in_turn(switched(True), switched(False), device, repeats, warmup)
    finally:
        for m in modules:
            setattr(m, name, setting)


#: Training steps (forward, backward, Adam step) per fresh process when measuring peak memory. On a
#: CPU with glibc's allocator the peak resident set keeps rising over the first steps, with no more
#: live tensors: freed activations leave holes in the heap that later steps do not fit into. On the
#: development machine, by 100–200 MB from the first step to the fifth, by another 15–45 MB up to
#: the thirtieth, and by under 10 MB more up to the sixtieth. One step, or five, would understate
#: what training holds; twelve still miss the last tens of MB.
PEAK_STEPS = 12

#: Fresh processes per setting when measuring peak memory (one with ``--quick``): the peaks below
#: are the medians over them.
PEAK_RUNS = 3

#: Training steps of the one longer process that the defaults and the settings under 1 GB get
#: besides (:func:`train_memory_long_run`; not with ``--quick``): the peak of :data:`PEAK_STEPS`
#: steps is a lower bound of what a training run reaches.
LONG_PEAK_STEPS = 40

#: The settings that :func:`run_benchmark` runs for :data:`LONG_PEAK_STEPS` steps too.
LONG_RUN_SETTINGS = ("defaults", "tcache_variant", "allocator_variant", "recompute_gru_allocator_variant")

#: The benchmark's low-memory setting (``low_memory_variant``): both memory switches, and glibc's
#: malloc mapping every block of at least this many MB on its own (``train.malloc_mmap_threshold_mb``).
LOW_MEMORY_MMAP_THRESHOLD_MB = 4.0

#: The defaults with the allocator setting alone (``allocator_variant``): malloc mapping every block
#: of at least this many MB on its own. It computes what the defaults compute.
ALLOCATOR_MMAP_THRESHOLD_MB = 12.0

#: A setting between the defaults and the low-memory one (``recompute_gru_allocator_variant``): the
#: graph GRUs' recomputation alone, and malloc mapping every block of at least this many MB on its
#: own. Fewer blocks are mapped than at :data:`ALLOCATOR_MMAP_THRESHOLD_MB`, so fewer pages fault in every step.
RECOMPUTE_GRU_MMAP_THRESHOLD_MB = 16.0


def train_memory(batch_size: int, device: torch.device, runs: int = PEAK_RUNS, steps: int = PEAK_STEPS,
                 malloc_mmap_threshold_mb: float | None = None, malloc_hugepages: bool | None = None,
                 **config) -> dict[str, Any]:
    """Peak memory of ``steps`` training steps at ``batch_size``, each of ``runs`` in a fresh process
    (the peak varies by tens to hundreds of MB between processes).

    - ``train_b128_peak_mb_runs``: per process, the high-water mark after each step (CPU: the
      resident set, torch's own code and data included; CUDA: ``torch.cuda.max_memory_allocated``);
      ``train_b128_peak_mb`` is the median over processes of their largest mark (Linux's ``VmHWM``
      is recorded lazily and can read a few hundred kB lower after a step than after the one
      before), ``train_b128_first_step_peak_mb`` that of the first step's.
    - ``train_b128_live_peak_mb``, from the first process: the most that was allocated at any moment
      (CUDA: the same as its peak; a CPU with glibc: the bytes malloc had handed out, read after
      every ATen call by :class:`_MallocHighWater`), which is what training needs before the
      allocator's freed-but-kept pages. None where it cannot be read (another C library). A lower
      bound: memory that a kernel allocates and frees within one call is not seen.
    - ``train_b128_fresh_process_samples_per_s``: the speed of the steps after the first in the
      other processes (the first one is slowed by its watch), the median over processes of their
      median step; None with a single process. It is the speed of a setting that holds for a whole
      process (``malloc_mmap_threshold_mb``), which :func:`train_step` in this process cannot time.

    Args:
        malloc_mmap_threshold_mb (float | None): applied in each process before the model is built
            (:func:`omm_pem.allocator.map_large_blocks`), as ``train.malloc_mmap_threshold_mb`` is.
        malloc_hugepages (bool | None): None (default): as ``omm-pem train`` starts itself again,
            with glibc's huge-page tunable on where it changes anything
            (:func:`omm_pem.allocator.hugepage_tunables`) when there is a threshold, and this
            process's environment without one; True or False: the tunable on or off either way.
            The result's ``malloc_hugepages_tunable`` is the ``GLIBC_TUNABLES`` value given to the
            processes (None: this process's environment, unchanged).
    """
    setting = {**config, "malloc_mmap_threshold_mb": malloc_mmap_threshold_mb, "malloc_hugepages": malloc_hugepages}
    return train_memory_in_turn(batch_size, device, {"setting": setting}, runs, steps)["setting"]


def train_memory_in_turn(batch_size: int, device: torch.device, settings: dict[str, dict[str, Any]],
                         runs: int = PEAK_RUNS, steps: int = PEAK_STEPS) -> dict[str, dict[str, Any]]:
    """:func:`train_memory` for several settings, their fresh processes in turn: round after round,
    one process of each setting, so that a host whose speed drifts over the minutes this takes
    slows every setting alike and their ``train_b128_fresh_process_samples_per_s`` compare.

    Args:
        settings (dict): name -> :func:`train_memory`'s keyword arguments (the model's switches,
            ``malloc_mmap_threshold_mb``, ``malloc_hugepages``).

    Returns:
        dict: name -> :func:`train_memory`'s result for that setting.
    """
    plans = {name: _memory_plan(setting) for name, setting in settings.items()}
    measured: dict[str, list] = {name: [] for name in settings}
    for round_ in range(runs):
        for name, (threshold, env, setting) in plans.items():
            measured[name].append(_train_memory_once(batch_size, device, steps, round_ == 0, threshold, env, **setting))
    results = {}
    for name, (_, env, _) in plans.items():
        (marks, live, _), others = measured[name][0], measured[name][1:]
        step_s = [statistics.median(seconds[1:]) for _, _, seconds in others if len(seconds) > 1]
        results[name] = {
            **_peak_summary([marks] + [m for m, _, _ in others]), "train_b128_live_peak_mb": live,
            "train_b128_fresh_process_samples_per_s": batch_size / statistics.median(step_s) if step_s else None,
            "malloc_hugepages_tunable": None if env is None else env["GLIBC_TUNABLES"]}
    return results


def train_memory_long_run(batch_size: int, device: torch.device, settings: dict[str, dict[str, Any]],
                          steps: int = LONG_PEAK_STEPS) -> dict[str, dict[str, Any]]:
    """One fresh process per setting, in turn, of ``steps`` training steps: how far the peak of a
    longer run climbs above that of :func:`train_memory_in_turn`'s shorter ones.

    Args:
        settings (dict): name -> :func:`train_memory`'s keyword arguments.

    Returns:
        dict: name -> ``train_b128_long_run_peak_mb`` (the process's largest high-water mark),
        ``train_b128_long_run_marks`` (the mark after each step), ``train_b128_long_run_last_rise_step``
        (the step, counted from 1, after which the mark last rose by more than 1 MB) and
        ``train_b128_long_run_steps``.
    """
    results = {}
    for name, setting in settings.items():
        threshold, env, config = _memory_plan(setting)
        marks, _, _ = _train_memory_once(batch_size, device, steps, False, threshold, env, **config)
        rises = [i + 1 for i in range(len(marks)) if i == 0 or marks[i] > marks[i - 1] + 1.0]
        results[name] = {"train_b128_long_run_peak_mb": max(marks), "train_b128_long_run_marks": marks,
                         "train_b128_long_run_last_rise_step": rises[-1], "train_b128_long_run_steps": steps}
    return results


def _memory_plan(setting: dict[str, Any]) -> tuple[float | None, dict[str, str] | None, dict[str, Any]]:
    """A memory measurement's setting split into its allocator threshold, its processes'
    environment (:func:`_allocator_env`) and the model's switches."""
    config = dict(setting)
    threshold = config.pop("malloc_mmap_threshold_mb", None)
    hugepages, tcache = config.pop("malloc_hugepages", None), config.pop("malloc_tcache", None)
    return threshold, _allocator_env(threshold, hugepages, tcache), config


def _allocator_env(malloc_mmap_threshold_mb: float | None, hugepages: bool | None,
                   tcache: bool | None = None) -> dict[str, str] | None:
    """The environment of a memory measurement's processes: None (this one's) where it needs no
    change; else this one's with ``GLIBC_TUNABLES`` changed.

    - ``glibc.malloc.hugetlb`` (where it decides anything): on or off as ``hugepages`` says, in
      place of this process's setting; with None and a threshold, as ``omm-pem train`` would start
      itself again (on, unless this process's environment sets the tunable); with None and no
      threshold, as this process has it.
    - ``glibc.malloc.tcache_count``: with ``tcache`` False 0 (the per-thread cache off), with True
      not set (glibc's own cache), each in place of this process's setting; None: as this process
      has it.
    """
    from .allocator import TCACHE_TUNABLE, glibc_malloc, hugepage_tunables

    replace = hugepages is not None
    value = os.environ.get("GLIBC_TUNABLES")
    if hugepages is not None or malloc_mmap_threshold_mb is not None:
        huge = hugepage_tunables(on=True if hugepages is None else hugepages, replace=replace)
        value = huge if huge is not None else value
    if tcache is not None and glibc_malloc():
        items = [item for item in (value or "").split(":") if item and item.partition("=")[0] != TCACHE_TUNABLE]
        value = ":".join(items + ([] if tcache else [f"{TCACHE_TUNABLE}=0"]))
    if (value or None) == os.environ.get("GLIBC_TUNABLES"):
        return None
    return {**os.environ, "GLIBC_TUNABLES": value}


def _train_memory_once(batch_size: int, device: torch.device, steps: int, watch: bool,
                       malloc_mmap_threshold_mb: float | None = None, env: dict[str, str] | None = None,
                       **config) -> tuple[list[float], float | None, list[float]]:
    """One fresh process (environment ``env``, default this one's): the high-water mark after each
    step, the live peak (``watch``) and the seconds of each step."""
    code = (
        "import contextlib, time, torch\n"
        "from omm_pem.allocator import map_large_blocks\n"
        "from omm_pem.bench import _model_and_batch, _loss_fn, _peak_rss_mb, _MallocHighWater, _sync\n"
        f"if {malloc_mmap_threshold_mb!r} is not None and not map_large_blocks({malloc_mmap_threshold_mb!r}):\n"
        "    raise SystemExit('malloc_mmap_threshold_mb: not applied, the C library is not glibc')\n"
        f"torch.set_num_threads({torch.get_num_threads()})\n"
        f"device = torch.device({str(device)!r})\n"
        f"model, batch = _model_and_batch({batch_size}, device, **{config!r})\n"
        "loss_fn = _loss_fn(model, device)\n"
        "opt = torch.optim.Adam(model.parameters(), lr=1e-4)\n"
        "model.train()\n"
        f"watch = _MallocHighWater() if {watch!r} and device.type == 'cpu' else None\n"
        f"for _ in range({steps}):\n"
        "    start = time.perf_counter()\n"
        "    with watch if watch is not None and watch.available else contextlib.nullcontext():\n"
        "        opt.zero_grad(set_to_none=True)\n"
        "        loss_fn(model(batch), batch)['total'].backward()\n"
        "        opt.step()\n"
        "    _sync(device)\n"
        "    seconds = time.perf_counter() - start\n"
        "    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == 'cuda' else _peak_rss_mb()\n"
        "    print('step', peak, seconds)\n"
        "if watch is not None: print('live', watch.peak / 2**20 if watch.available else None)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    lines = [line.split() for line in out.stdout.splitlines()]
    marks = [float(line[1]) for line in lines if line[:1] == ["step"]]
    seconds = [float(line[2]) for line in lines if line[:1] == ["step"]]
    live = next((None if line[1] == "None" else float(line[1]) for line in lines if line[:1] == ["live"]), None)
    if watch and device.type == "cuda":
        live = max(marks)
    return marks, live, seconds


class _MallocHighWater(TorchDispatchMode):
    """Within the block, the largest number of bytes glibc's malloc had handed out (in its heap and
    in separate mappings), read after every ATen call; ``available`` is False without glibc."""

    def __init__(self) -> None:
        super().__init__()
        self.peak = 0
        self._read = _mallinfo2()
        self.available = self._read is not None

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.peak = max(self.peak, self._read())
        return out


def _mallinfo2() -> Callable[[], int] | None:
    """A function returning malloc's bytes in use (glibc 2.33 or later), or None."""
    import ctypes

    from .allocator import _glibc

    class Info(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                     "fordblks", "keepcost")]

    libc = _glibc()
    if libc is None or not hasattr(libc, "mallinfo2"):  # glibc before 2.33
        return None
    mallinfo2 = libc.mallinfo2
    mallinfo2.restype = Info

    def read() -> int:
        info = mallinfo2()
        return info.uordblks + info.hblkhd  # handed out from the heap + in their own mappings

    return read


def _peak_summary(runs: list[list[float]]) -> dict[str, Any]:
    """The median over processes of the peak over all steps, and of the first step's peak."""
    return {"train_b128_peak_mb": statistics.median(max(r) for r in runs),
            "train_b128_first_step_peak_mb": statistics.median(r[0] for r in runs),
            "train_b128_peak_mb_runs": runs}


def _peak_rss_mb() -> float:
    """This process's peak resident set size in MB (2**20 bytes).

    Linux: ``VmHWM`` of ``/proc/self/status``, the high-water mark of this process's own memory.
    ``getrusage``'s ``ru_maxrss`` is not used there: it carries over the parent's resident size at
    the ``fork`` that started this interpreter, so a child of a large process reports the parent's.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    import resource

    scale = 2**20 if sys.platform == "darwin" else 1024  # bytes on macOS, kB elsewhere
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / scale


def data_path_fresh_process(quick: bool) -> dict[str, float]:
    """:func:`data_path` in a fresh interpreter, where a loader starts. Within the benchmark's own
    process, after the model measurements, the plain ElementTree parse measured 2–3 times faster
    than in a fresh process (39.8 against 12–15 MB/s on the development machine), while
    ``parse_mmm`` did not change; a fresh process gives the rates a loader sees."""
    code = f"import json; from omm_pem.bench import data_path; print(json.dumps(data_path({quick!r})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def data_path(quick: bool) -> dict[str, float]:
    """Synthetic generation, MMM parsing (ours and plain ElementTree) and windowing rates."""
    from .data.bench_data import benchmark_windowing
    from .data.mmm import benchmark_parse
    from .data.mmm_writer import write_mmm
    from .data.synthetic import TASKS, benchmark_generation, generate_sequence
    from .data.windows import WindowConfig

    result = {"synthetic_recordings_per_s": benchmark_generation(4 if quick else 20)}
    sequences = [generate_sequence(task, 7) for task in TASKS[: 3 if quick else len(TASKS)]]
    with tempfile.TemporaryDirectory() as tmp:
        path = write_mmm(sequences[0], Path(tmp) / "recording.xml")
        parse = benchmark_parse(path, repeat=2 if quick else 5)
    result.update(mmm_parse_mb_per_s=parse["mmm_parse_mb_per_s"],
                  elementtree_parse_mb_per_s=parse["elementtree_parse_mb_per_s"], mmm_file_mb=parse["file_mb"])
    result["windows_per_s"] = benchmark_windowing(sequences, WindowConfig(bps_points=0), n=256 if quick else 2000)
    return result


def run_benchmark(quick: bool = False, device: str = "auto", threads: int | None = None,
                  repeats: int | None = None, data: bool = True,
                  model: dict[str, Any] | None = None, compiled: bool | None = None,
                  malloc_mmap_threshold_mb: float | None = None, malloc_tcache: bool = False) -> dict[str, Any]:
    """Run every measurement; return a flat dict with stable keys (see the module docstring).

    Args:
        malloc_mmap_threshold_mb (float | None): the defaults' ``train.malloc_mmap_threshold_mb``:
            on a CPU with glibc, applied to this process before anything is measured, as
            ``omm-pem train`` applies it before training, and to the defaults' fresh processes.
        malloc_tcache (bool): the defaults' ``train.malloc_tcache``, for their fresh processes (this
            process has what its environment gave it; ``omm-pem bench`` starts itself again as
            ``omm-pem train`` would).
        compiled (bool | None): also measure :class:`~omm_pem.CompiledForecaster` at batch 1
            (compiling takes minutes); None: unless ``quick``.
        model (dict | None): :class:`~omm_pem.model.ForecasterConfig` fields that replace the
            defaults (the paper's model at KIT MoCap sizes), e.g. a preset's widths.
    """
    model = dict(model or {})
    model.pop("use_modules", None)  # the full model and the plain heads are both measured
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    if threads is not None:
        torch.set_num_threads(threads)
    repeats = repeats or (3 if quick else 7)
    warmup = 1 if quick else 2
    started = time.perf_counter()
    load_start = os.getloadavg()
    applied = None
    if dev.type == "cpu" and malloc_mmap_threshold_mb is not None:
        from .allocator import map_large_blocks

        applied = malloc_mmap_threshold_mb if map_large_blocks(malloc_mmap_threshold_mb) else None
    rate = matmul_rate(dev)
    cpu = f"cpu ({platform.processor() or platform.machine()})"
    result: dict[str, Any] = {
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "quick": quick,
        "repeats": repeats,
        "matmul_flops_per_s": rate,
        "model": model,
        "malloc_hugepages": _process_hugepages(dev),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
        "malloc_mmap_threshold_mb": applied,
    }
    b1 = inference(1, dev, repeats * 3, warmup, **model)
    b128 = inference(128, dev, repeats, warmup, **model)
    result.update(infer_b1_ms=b1["seconds"] * 1e3, infer_b128_samples_per_s=b128["samples_per_s"],
                  infer_flops_per_sample=b128["flops_per_sample"])
    # What bounds batch 1: the weights its matrix products read, against the rate at which this
    # machine reads memory, over a buffer the size of the model's parameters (the set a forecast
    # cycles through).
    read = weight_reading(dev, **model)
    stream = stream_rate(dev, read["parameter_bytes"])
    result.update(infer_b1_weight_mb=read["weight_bytes"] / 2**20, stream_read_gb_per_s=stream / 1e9,
                  stream_buffer_mb=read["parameter_bytes"] / 2**20,
                  infer_b1_weight_read_ms=read["weight_bytes"] / stream * 1e3)
    result["infer_b1_compiled_ms"] = None
    if compiled if compiled is not None else not quick:
        fast = compiled_inference(1, dev, repeats * 3, warmup, **model)
        result.update(infer_b1_compiled_ms=fast["seconds"] * 1e3,
                      infer_b1_compiled_eager_ms=fast["eager_seconds"] * 1e3, infer_b1_compile_s=fast["compile_s"],
                      infer_b1_compiled_per_step_ms=fast["per_step_seconds"] * 1e3,
                      infer_b1_compiled_copies_ms=fast["copies_seconds"] * 1e3,
                      infer_b1_compile_copies_s=fast["copies_compile_s"],
                      infer_b1_compile_per_step_s=fast["per_step_compile_s"],
                      infer_b1_compiled_max_abs_diff=fast["max_abs_diff"], infer_b1_compiled_mode=fast["mode"])
    for bs in ((128,) if quick else (32, 128)):
        step = train_step(bs, dev, repeats, warmup, **model)
        for key in ("forward", "backward", "optimizer", "step"):
            result[f"train_b{bs}_{key}_ms"] = step[key] * 1e3
        result[f"train_b{bs}_samples_per_s"] = step["samples_per_s"]
        result[f"train_b{bs}_flops_per_sample"] = step["flops_per_sample"]
        result[f"train_b{bs}_flop_fraction"] = step["flops_per_sample"] * bs / step["step"] / rate
        result["parameters"] = step["parameters"]
    plain = train_step(128, dev, repeats, warmup, use_modules=False, **model)
    result.update(plain_heads_train_b128_samples_per_s=plain["samples_per_s"],
                  plain_heads_train_b128_flops_per_sample=plain["flops_per_sample"],
                  plain_heads_train_b128_flop_fraction=plain["flops_per_sample"] * 128 / plain["step"] / rate,
                  plain_heads_parameters=plain["parameters"])
    runs = 1 if quick else PEAK_RUNS
    steps = 3 if quick else PEAK_STEPS
    result["train_b128_peak_steps"] = steps
    variants = _memory_variants(model, dev, quick, result["malloc_hugepages"])
    # the defaults' fresh processes and every variant's in turn, so that their speeds compare
    defaults = {**model, "malloc_mmap_threshold_mb": applied, "malloc_tcache": malloc_tcache}
    if dev.type != "cpu" or applied is None and malloc_mmap_threshold_mb is not None:
        defaults = dict(model)  # not glibc, or CUDA: no allocator settings to give
    settings = {"defaults": defaults, **{k: {**defaults, **v} for k, v in variants.items()}}
    memory = train_memory_in_turn(128, dev, settings, runs=runs, steps=steps)
    if not quick:  # a longer run of the defaults and of the settings under 1 GB
        longer = {name: settings[name] for name in LONG_RUN_SETTINGS if name in settings}
        for name, extra in train_memory_long_run(128, dev, longer).items():
            memory[name].update(extra)
    result.update(memory["defaults"])
    result["malloc_tcache"] = malloc_tcache if "malloc_tcache" in defaults else None
    for key, switches in variants.items():
        result[key] = {**switches, **memory[key]}
        if quick:
            continue
        if _whole_process(switches):  # the same useful FLOPs as the defaults
            speed, flops = result[key]["train_b128_fresh_process_samples_per_s"], result["train_b128_flops_per_sample"]
        else:
            step = train_step(128, dev, repeats, warmup, **{**model, **switches})
            speed, flops = step["samples_per_s"], step["flops_per_sample"]
        result[key].update(train_b128_samples_per_s=speed, train_b128_flops_per_sample=flops,
                           train_b128_flop_fraction=flops * speed / rate)
    result["fast_paths"] = fast_paths(dev, 1 if quick else repeats, warmup, **model)
    if data:
        result.update(data_path_fresh_process(quick))
    # Measured again at the end, the higher counts: a machine that got busier mid-run does not
    # lower the reference the fractions are taken against.
    end_rate = matmul_rate(dev)
    if end_rate > rate:
        result["matmul_flops_per_s"] = end_rate
        for part in [result, *(result[k] for k in variants)]:
            for key in [k for k in part if k.endswith("_flop_fraction")]:
                part[key] *= rate / end_rate
    result["load_average_start"], result["load_average_end"] = list(load_start), list(os.getloadavg())
    result["wall_s"] = time.perf_counter() - started
    return result


def _memory_variants(model: dict[str, Any], device: torch.device, quick: bool,
                    hugepages: bool | None) -> dict[str, dict[str, Any]]:
    """The settings :func:`run_benchmark` measures beside the defaults (``model``), by their keys in
    its result (:data:`MEMORY_VARIANTS`): the plain paths the lean ones replace; the memory-for-time
    switches (the graph GRUs' gates, then also the refiner's activations, recomputed in the backward
    pass); and on a CPU with glibc the allocator settings (``train.malloc_mmap_threshold_mb``, which
    hold for a whole process and are timed in their own processes), with huge pages as ``omm-pem
    train`` has them and, where the tunable decides them, the low-memory setting without them and
    the defaults the other way round from this process (``hugepages``: what it has, as
    :func:`_process_hugepages` says). ``quick``: the low-memory setting alone (the switches alone
    without glibc)."""
    from .allocator import glibc_malloc, hugepages_on_request

    both = {"recompute_gru": True, "recompute_refiner": True}
    low = {**both, "malloc_mmap_threshold_mb": LOW_MEMORY_MMAP_THRESHOLD_MB}
    has_low = device.type == "cpu" and glibc_malloc()
    if quick:
        return {"low_memory_variant": low} if has_low else {"recompute_variant": both}
    # nn.GRU through autograd, the plain path the lean graph GRUs replace on a CPU
    variants = {"plain_gru_variant": {"lean_gru": False}} if device.type == "cpu" else {}
    # Φ's blocks keeping their inner layers' activations, the plain path the lean blocks replace
    variants["plain_refiner_variant"] = {"lean_refiner": False}
    variants["recompute_gru_variant"] = {"recompute_gru": not model.get("recompute_gru", False)}
    variants["recompute_variant"] = both
    if not has_low:
        return variants
    variants["low_memory_variant"] = low
    # glibc's per-thread cache on (glibc as it comes), and the threshold alone
    variants["tcache_variant"] = {"malloc_tcache": True}
    variants["allocator_variant"] = {"malloc_mmap_threshold_mb": ALLOCATOR_MMAP_THRESHOLD_MB}
    variants["recompute_gru_allocator_variant"] = {
        "recompute_gru": True, "malloc_mmap_threshold_mb": RECOMPUTE_GRU_MMAP_THRESHOLD_MB}
    if hugepages_on_request():
        variants["low_memory_no_hugepages_variant"] = {**low, "malloc_hugepages": False}
        # with huge pages the heap's pages, faulted in again wherever glibc returned them to the
        # system between steps, come 2 MB at a time
        if hugepages:
            variants["no_hugepages_variant"] = {"malloc_hugepages": False}
        else:
            variants["hugepages_variant"] = {"malloc_hugepages": True}
    return variants


#: The keys of the memory-for-time settings in :func:`run_benchmark`'s result, in their order.
MEMORY_VARIANTS = ("plain_gru_variant", "plain_refiner_variant", "recompute_gru_variant", "recompute_variant",
                   "tcache_variant", "allocator_variant", "recompute_gru_allocator_variant", "low_memory_variant",
                   "low_memory_no_hugepages_variant", "hugepages_variant", "no_hugepages_variant")


def _process_hugepages(device: torch.device) -> bool | None:
    """Whether this process's malloc asks for transparent huge pages (True), was told not to
    (False), or neither (None, also where the tunable decides nothing, and on CUDA)."""
    from .allocator import hugepage_setting, hugepages_on_request

    if device.type != "cpu" or not hugepages_on_request():
        return None
    return hugepage_setting()


def _whole_process(switches: dict[str, Any]) -> bool:
    """Whether a variant's settings hold for a whole process (malloc's), so that only its own fresh
    processes can time it."""
    return any(key in switches for key in ("malloc_mmap_threshold_mb", "malloc_tcache", "malloc_hugepages"))


def format_report(result: dict[str, Any]) -> str:
    """A readable summary of :func:`run_benchmark`'s result."""
    lines = [f"device: {result['device']}  threads: {result['threads']}  torch {result['torch']}  "
             f"matmul rate: {result['matmul_flops_per_s'] / 1e9:.1f} GFLOP/s"]
    lines.append(f"parameters: {result['parameters']:,} (plain heads {result['plain_heads_parameters']:,}); "
                 f"model: {result['model'] or 'the defaults (the paper’s, KIT MoCap sizes)'}")
    hugepages = result.get("malloc_hugepages")
    if hugepages is not None:
        lines.append(f"malloc's huge pages in this process: {'on' if hugepages else 'off'} "
                     f"(GLIBC_TUNABLES={result.get('glibc_tunables') or ''})")
    if result.get("malloc_mmap_threshold_mb") is not None or result.get("malloc_tcache") is not None:
        threshold = result.get("malloc_mmap_threshold_mb")
        where = "glibc's own" if threshold is None else "in this process and theirs"
        lines.append(f"the defaults' allocator: malloc_mmap_threshold_mb={threshold} ({where}), "
                     f"malloc_tcache={result.get('malloc_tcache')} (their processes: GLIBC_TUNABLES="
                     f"{result.get('malloc_hugepages_tunable') or result.get('glibc_tunables') or ''})")
    lines.append(f"inference: batch 1 {result['infer_b1_ms']:.2f} ms; batch 128 "
                 f"{result['infer_b128_samples_per_s']:.0f} samples/s "
                 f"({result['infer_flops_per_sample'] / 1e6:.1f} MFLOP/sample)")
    lines.append(f"batch 1 reads {result['infer_b1_weight_mb']:.1f} MB of weights in its matrix products; at this "
                 f"machine's streaming read rate ({result['stream_read_gb_per_s']:.1f} GB/s over "
                 f"{result['stream_buffer_mb']:.1f} MB) that takes {result['infer_b1_weight_read_ms']:.2f} ms")
    if result.get("infer_b1_compiled_ms") is not None:
        lines.append(f"compiled inference ({result['infer_b1_compiled_mode']}): batch 1 "
                     f"{result['infer_b1_compiled_ms']:.2f} ms vs {result['infer_b1_compiled_eager_ms']:.2f} ms "
                     "eager in "
                     f"turn ({result['infer_b1_compiled_eager_ms'] / result['infer_b1_compiled_ms']:.2f}x); "
                     f"first call (compiling) {result['infer_b1_compile_s']:.0f} s; without shared constants "
                     f"{result['infer_b1_compiled_copies_ms']:.2f} ms (compiling "
                     f"{result['infer_b1_compile_copies_s']:.0f} s); one graph per rollout step "
                     f"{result['infer_b1_compiled_per_step_ms']:.2f} ms (compiling "
                     f"{result['infer_b1_compile_per_step_s']:.0f} s); largest difference "
                     f"{result['infer_b1_compiled_max_abs_diff']:.1e}"
                     + ("" if result["infer_b1_compiled_max_abs_diff"] <= ROUNDING_TOLERANCE else
                        " (MORE than float32 rounding: a decision went the other way, or the graph is wrong)"))
    else:
        lines.append("compiled inference: not measured (--quick or --no-compile)")
    for bs in (32, 128):
        if f"train_b{bs}_step_ms" in result:
            lines.append(
                f"train b{bs}: forward {result[f'train_b{bs}_forward_ms']:.0f} ms, backward "
                f"{result[f'train_b{bs}_backward_ms']:.0f} ms, optimiser {result[f'train_b{bs}_optimizer_ms']:.1f} ms"
                f" -> {result[f'train_b{bs}_samples_per_s']:.1f} samples/s, "
                f"{result[f'train_b{bs}_flops_per_sample'] / 1e6:.1f} MFLOP/sample, "
                f"{100 * result[f'train_b{bs}_flop_fraction']:.1f}% of the matmul rate")
    lines.append(f"plain heads train b128: {result['plain_heads_train_b128_samples_per_s']:.1f} samples/s, "
                 f"{result['plain_heads_train_b128_flops_per_sample'] / 1e6:.1f} MFLOP/sample, "
                 f"{100 * result['plain_heads_train_b128_flop_fraction']:.1f}% of the matmul rate")
    runs = result.get("train_b128_peak_mb_runs", [])
    lines.append(f"peak memory, train b128: {result['train_b128_peak_mb']:.0f} MB over "
                 f"{result.get('train_b128_peak_steps', 1)} steps, {result['train_b128_first_step_peak_mb']:.0f} MB "
                 f"after the first (median of {len(runs)} processes: "
                 f"{', '.join(f'{max(r):.0f}' for r in runs)})")
    if result.get("train_b128_long_run_peak_mb") is not None:
        lines.append(_long_run_line(result))
    if result.get("train_b128_live_peak_mb") is not None:
        lines.append(f"live peak (held by tensors and torch, before the allocator's kept pages), train b128: "
                     f"{result['train_b128_live_peak_mb']:.0f} MB")
    for key in MEMORY_VARIANTS:
        variant = result.get(key)
        if not variant:
            continue
        settings = ("lean_gru", "lean_refiner", "recompute_gru", "recompute_refiner", "malloc_mmap_threshold_mb",
                    "malloc_tcache", "malloc_hugepages_tunable")
        # a threshold of None is a setting too: glibc's own
        switches = ", ".join(f"{k}={variant[k]}" for k in settings
                             if k in variant and (variant[k] is not None or k == "malloc_mmap_threshold_mb"))
        live = variant.get("train_b128_live_peak_mb")
        speed = ""
        if variant.get("train_b128_samples_per_s") is not None:
            where = "in its own processes " if _whole_process(variant) else ""
            speed = (f"{variant['train_b128_samples_per_s']:.1f} samples/s {where}"
                     f"({100 * variant['train_b128_flop_fraction']:.1f}% of the matmul rate), ")
        lines.append(f"with {switches}: train b128 {speed}peak memory {variant['train_b128_peak_mb']:.0f} MB "
                     f"({variant['train_b128_first_step_peak_mb']:.0f} MB after the first step"
                     + (f", live peak {live:.0f} MB)" if live is not None else ")"))
        if variant.get("train_b128_long_run_peak_mb") is not None:
            lines.append("  " + _long_run_line(variant))
    for name, v in result["fast_paths"].items():
        lines.append(f"fast path {name}: {v['fast_s'] * 1e3:.1f} ms vs {v['plain_s'] * 1e3:.1f} ms plain "
                     f"({v['speedup']:.2f}x)")
    if "windows_per_s" in result:
        lines.append(f"data: synthetic {result['synthetic_recordings_per_s']:.1f} recordings/s; MMM parse "
                     f"{result['mmm_parse_mb_per_s']:.1f} MB/s (ElementTree {result['elementtree_parse_mb_per_s']:.1f}"
                     f" MB/s); windowing {result['windows_per_s']:.0f} windows/s")
    start, end = ([round(x, 2) for x in result[k]] for k in ("load_average_start", "load_average_end"))
    lines.append(f"load average (1, 5, 15 min): start {start}, end {end}; wall time: {result['wall_s']:.0f} s")
    return "\n".join(lines)


def _long_run_line(part: dict[str, Any]) -> str:
    """The report's line on a setting's longer process."""
    return (f"over {part['train_b128_long_run_steps']} steps in one process: peak memory "
            f"{part['train_b128_long_run_peak_mb']:.0f} MB, last rising after step "
            f"{part['train_b128_long_run_last_rise_step']}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``omm-pem bench``."""
    parser.add_argument("--quick", action="store_true", help="fewer repeats and sizes; finishes in under two minutes")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:N]")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement (median reported)")
    parser.add_argument("--no-data", action="store_true", help="skip the data-path measurements")
    parser.add_argument("--no-compile", action="store_true",
                        help="skip the compiled batch-1 inference (CompiledForecaster; compiling takes minutes)")
    parser.add_argument("--json", metavar="FILE", default=None, help="also write the results as JSON to FILE")


def run_from_args(args: argparse.Namespace, config: ExperimentConfig | None = None) -> int:
    """Run ``omm-pem bench`` with parsed arguments; ``--preset``/``--config``/``--set`` choose the model
    (``config``: what they resolve to, where the caller has it already)."""
    model, allocator = None, {}
    if hasattr(args, "preset"):  # called through ``omm-pem bench``, with the experiment options
        from dataclasses import asdict

        from .checkpoint import architecture
        from .cli import resolve_config
        from .model import ForecasterConfig

        config = resolve_config(args) if config is None else config
        # the model fields, with the sizes the data window fixes (BPS points, frames, slots, classes)
        chosen = asdict(config.model) | architecture(config.to_dict())["model"]
        defaults = asdict(ForecasterConfig())
        model = {k: v for k, v in chosen.items() if v != defaults[k]}
        allocator = {"malloc_mmap_threshold_mb": config.train.malloc_mmap_threshold_mb,
                     "malloc_tcache": config.train.malloc_tcache}
    result = run_benchmark(args.quick, args.device, args.threads, args.repeats, data=not args.no_data, model=model,
                           compiled=False if args.no_compile else None, **allocator)
    print(format_report(result))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(result, fh, indent=2, sort_keys=True)
        os.replace(tmp, path)
        print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m omm_pem.bench [--quick] [--json FILE]``."""
    parser = argparse.ArgumentParser(prog="omm-pem bench", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
