r"""``CompiledForecaster``: a trained :class:`BimanualForecaster` compiled for low-latency inference.

A forecast at batch 1 is a chain of small steps: each of the T2 rollout steps runs the stage heads
(OMM, Ψ, the contact classifier, Φ for the selected object) and one graph-GRU step on at most
N + 1 rows. In eager PyTorch such a step is hundreds of separate operators, and its matrix products
(a handful of rows against a 256 × 768 weight) are dominated by per-call overhead and by the BLAS
library packing the weights at every call.

This wrapper compiles the model with TorchInductor (``torch.compile``). By default
(``unroll=True``) the whole forward pass becomes one graph: the reconstruction, the encoding of
the bimanual past and the T2 rollout steps, unrolled, so that a forecast is one graph call and no
Python runs between its steps. With ``unroll=False`` it compiles three pieces instead: the
reconstruction, the encoding of the past, and one rollout step, which the eager loop calls T2
times; they compile in less time, but each of the T2 + 2 calls costs its guard checks and its call
(``omm-pem bench`` times both; see docs/benchmarks.md). With the default
``mode="max-autotune-no-cudagraphs"`` and ``freeze=True``, Inductor treats the weights as
constants: it folds Φ's BatchNorms into its products at compile time, fuses the element-wise work
of a step into a few kernels, and on a CPU may pick its own small-matrix kernels over prepacked
weights where it measures them faster. With ``cpp_wrapper=True`` each graph runs its kernels from
generated C++ rather than Python. Φ's products with the BPS, the same at every step, are taken
once per forecast (``GrabNetRefiner.bps_products``).

**One copy of each weight.** That matrix-product template packs the weight of every product it
serves into a constant of its own, and Inductor shares a constant only with one that is the same
tensor. In the unrolled graph the T2 steps multiply by the same GRU and head weights, so the
graph held T2 packed copies of each: 60 MB of constants at KIT MoCap sizes, against 11.7 MB of
parameters, more than the 32 MB last-level cache of the development machine, and every step read
its own copies from main memory. While it compiles, the wrapper lets a new constant equal to one
the graph already holds (layout, shape, strides, dtype, device and every value) take that one's
name instead (:func:`shared_equal_constants`, ``share_constants=True``); compiled code only reads
its constants, so equal ones are interchangeable.

**What stays the same.** The forward pass is :meth:`BimanualForecaster.forward` itself, run on
a private copy of the model and compiled (whole, or its ``reconstruct``, ``encode_past`` and
``rollout_step``); the outputs have the same fields and shapes and equal the eager ones to float32
rounding (fused kernels may sum in another order; tested). The OMM's guarantee is untouched: its
hard gate is a selection, so an object whose α rounds to 0 keeps its pose bit for bit over the
rollout (tested).

**What to know.**

- The weights are those of the model when the wrapper was made (it keeps a copy); after training
  further or loading other weights, make a new one.
- Each new input shape (batch size, object slots, window lengths) compiles once, on its first
  call; with autotuning that takes minutes at KIT MoCap sizes (on a 2-core CPU about 5 min, or
  1.5–2 min with ``unroll=False``). Inductor keeps its autotuning results on disk, but a later
  process compiles the graphs again: measured there, a second process took nearly as long (277
  against 297 s for the same unrolled graphs). On a CPU Inductor needs a C++ compiler (``g++``
  or ``clang++``).
- A wrapper holds up to ``torch._dynamo.config.recompile_limit`` graphs (8 by default) for its
  input shapes and settings (``past``, ``ground_truth_labels``); a call that would need one more
  runs eager, with TorchDynamo's warning. Every wrapper counts its own, however many the process
  makes.
- Evaluation only: no gradients, BatchNorm running statistics, argmax contact selection.

Example (compiling takes minutes at full size; ``tests/test_compiled.py`` runs a tiny model)::

    model, config, _ = load_checkpoint("runs/ours")
    fast = CompiledForecaster(model)
    out = fast(batch)  # the first call of each input shape compiles
"""

from __future__ import annotations

import contextlib
import copy
import inspect
from collections.abc import Iterator

import torch

from ..data.batch import Batch
from .forecaster import BimanualForecaster
from .output import ForecastOutput

__all__ = ["CompiledForecaster", "COMPILE_MODES", "shared_equal_constants"]

#: ``torch.compile`` modes this wrapper accepts (CUDA graphs are left out: the rollout feeds each
#: step's outputs to the next, and the model may run on a CPU).
COMPILE_MODES = ("default", "max-autotune-no-cudagraphs")


class CompiledForecaster:
    """A trained :class:`BimanualForecaster`, compiled for inference.

    Args:
        model (BimanualForecaster): the trained model; it is copied, not changed.
        mode (str): the ``torch.compile`` mode, one of :data:`COMPILE_MODES`. The default
            ``"max-autotune-no-cudagraphs"`` measures candidate kernels while compiling (slower to
            compile, faster to run); ``"default"`` compiles in a fraction of the time.
        freeze (bool): let Inductor treat the weights as constants (``torch._inductor.config.freezing``).
            Default True.
        cpp_wrapper (bool): let Inductor call each graph's kernels from generated C++ instead of
            Python (``torch._inductor.config.cpp_wrapper``): less overhead per kernel, which matters
            for a rollout of many small steps, at about twice the compile time. Default True.
        unroll (bool): compile the whole forward pass as one graph, the T2 rollout steps
            unrolled (default), or the reconstruction, the encoding of the past and one rollout
            step as graphs of their own (False: faster to compile, slower to run).
        share_constants (bool): compile within :func:`shared_equal_constants`, so that a weight
            used at every step is held (and read) once, not once per step. Default True; False
            compiles as Inductor does on its own (the plain path ``omm-pem bench`` times it against).

    Call it like the model in evaluation mode: ``fast(batch, past=..., ground_truth_labels=...)``
    returns a :class:`ForecastOutput`.

    Attributes:
        model (BimanualForecaster): the private copy whose ``forward`` (with ``unroll=False``:
            ``reconstruct``, ``encode_past`` and ``rollout_step``) is compiled; read it, do not
            train or change it.
    """

    def __init__(
        self,
        model: BimanualForecaster,
        mode: str = "max-autotune-no-cudagraphs",
        freeze: bool = True,
        cpp_wrapper: bool = True,
        unroll: bool = True,
        share_constants: bool = True,
    ) -> None:
        if not isinstance(model, BimanualForecaster):
            raise TypeError(f"model: expected a BimanualForecaster, got {type(model).__name__}")
        if mode not in COMPILE_MODES:
            raise ValueError(f"mode: expected one of {COMPILE_MODES}, got {mode!r}")
        self.mode, self.freeze, self.cpp_wrapper, self.unroll = mode, bool(freeze), bool(cpp_wrapper), bool(unroll)
        self.share_constants = bool(share_constants)
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        # Instance attributes shadow the methods of the copy: it runs its own forward pass, compiled
        # or with the compiled graphs in place of the methods it calls. Inside a graph the GRUs run
        # every slot (packed_rows), so that shapes stay static.
        if self.unroll:  # TorchDynamo traces forecast()'s loop: the T2 steps unrolled in one graph
            self.model.forward = _compile(self.model.forward, mode)
            return
        if not model.config.bimanual_input:
            self.model.reconstruct = _compile(self.model.reconstruct, mode)
        # Static shapes: F_dec runs every slot, so that the (eager) rollout loop does not pass the step's
        # graph the rows of the real nodes, whose number changes with the data and would compile a
        # graph for each.
        self.model.fc_gru.pack_nodes = False
        self.model.encode_past = _compile(self.model.encode_past, mode)
        step = _compile(self.model.rollout_step, mode)

        def rollout_step(h, previous, *args, advance: bool = True, **kwargs):
            # One graph for every step: the first step's inputs are slices of the past (other
            # strides), and the last one would not advance; it does here, and its state is unused.
            previous = tuple(None if t is None else t.contiguous() for t in previous)
            return step(h.contiguous(), previous, *args, advance=True, **kwargs)

        self.model.rollout_step = rollout_step

    @property
    def config(self):
        """The model's :class:`ForecasterConfig`."""
        return self.model.config

    def __call__(
        self, batch: Batch, *, past: str = "reconstruction", ground_truth_labels: bool = False
    ) -> ForecastOutput:
        """Reconstruct and forecast, as ``model.eval()(batch, ...)`` does."""
        if not isinstance(batch, Batch):
            raise TypeError(f"batch: expected a Batch, got {type(batch).__name__}")
        device = next(self.model.parameters()).device
        if batch.human.device != device:
            raise ValueError(f"batch: on {batch.human.device}, but the compiled model is on {device}")
        self.model._check(batch, past)  # before any compiling: bad arguments are refused at once
        with self._settings(), torch.no_grad():
            try:
                return self.model(batch, past=past, ground_truth_labels=ground_truth_labels)
            except torch._dynamo.exc.BackendCompilerFailed as error:
                raise RuntimeError(
                    f"CompiledForecaster: TorchInductor could not compile the model ({error}); on a CPU "
                    "it needs a C++ compiler (g++ or clang++) on the PATH"
                ) from error

    def _settings(self) -> contextlib.ExitStack:
        """Compiler settings, active whenever a call may compile (the first call of each shape)."""
        stack = contextlib.ExitStack()
        stack.enter_context(torch._dynamo.config.patch(allow_rnn=True))  # F_enc's and F_dec's nn.GRU
        stack.enter_context(torch._inductor.config.patch(freezing=self.freeze, cpp_wrapper=self.cpp_wrapper))
        if self.share_constants:
            stack.enter_context(shared_equal_constants())
        return stack


#: ``torch.compile``'s argument for graphs of a call's own, where this torch has it (2.13 does).
_OWN_GRAPHS = ({"isolate_recompiles": True} if "isolate_recompiles" in inspect.signature(torch.compile).parameters
               else {})


def _compile(method, mode: str):
    """``torch.compile`` for one method of the private copy, static shapes, with graphs of its own.

    TorchDynamo keeps compiled graphs per code object, so every copy's ``forward`` shares one list,
    and a code object's list holds ``torch._dynamo.config.recompile_limit`` graphs (8) at most:
    past that, a method runs eager, with a warning. Compiled with ``isolate_recompiles`` (where
    this torch has it), each call of :func:`torch.compile` keeps its own list, so that the limit
    counts the input shapes of one wrapper, not those of every wrapper the process has made
    (tested)."""
    return torch.compile(method, mode=mode, dynamic=False, **_OWN_GRAPHS)


@contextlib.contextmanager
def shared_equal_constants() -> Iterator[list[str]]:
    """Within the block, TorchInductor gives a new graph constant that equals one the graph already
    holds (strided layout, same shape, strides, dtype, device and values) that constant's name,
    instead of keeping a copy. Yields the list of the names so shared, one entry per copy avoided.

    Inductor's own check (``GraphLowering.allocate_non_dup_const_name``) shares a constant only
    with one that is the same tensor; equal tensors made apart, as the weight packed anew for each
    product that uses it, each become a constant. Where this torch lowers graphs otherwise (no such
    method), or where constants are folded at run time (``aot_inductor.use_runtime_constant_folding``),
    nothing changes.
    """
    from torch._inductor import graph as lowering

    graph_class = getattr(lowering, "GraphLowering", None)
    original = getattr(graph_class, "allocate_non_dup_const_name", None)
    shared: list[str] = []
    if original is None:
        yield shared
        return

    def allocate(self, name, data):
        if not getattr(getattr(torch._inductor.config, "aot_inductor", None), "use_runtime_constant_folding", False):
            match = _equal_constant(self.constants, data)
            if match is not None:
                shared.append(match)
                return match
        return original(self, name, data)

    graph_class.allocate_non_dup_const_name = allocate
    try:
        yield shared
    finally:
        graph_class.allocate_non_dup_const_name = original


def _equal_constant(constants: dict[str, torch.Tensor], data: torch.Tensor) -> str | None:
    """The name of a constant equal to ``data`` in every respect, or None (also for fake tensors
    and other layouts, which are not compared)."""
    from torch._subclasses.fake_tensor import FakeTensor
    from torch.utils._python_dispatch import _disable_current_modes

    if isinstance(data, FakeTensor) or data.layout != torch.strided:
        return None
    with _disable_current_modes():  # compare real values, whatever mode the lowering runs in
        for name, value in constants.items():
            if (not isinstance(value, FakeTensor) and value.layout == torch.strided and value.shape == data.shape
                    and value.stride() == data.stride() and value.dtype == data.dtype
                    and value.device == data.device and torch.equal(value, data)):
                return name
    return None
