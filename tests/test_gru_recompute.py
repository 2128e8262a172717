"""``gru_sequence``: PyTorch's GRU with its backward pass written out, keeping the r, z and n gates
of every step (``keep="gates"``) or recomputing all of them (``keep="outputs"``).

Proven against autograd through ``nn.GRU``: the outputs (bit for bit where recomputing, whose
forward pass is PyTorch's), the gradients of the input, the initial state and all four weight
tensors to rounding (and by finite differences in float64); and what it keeps for the backward
pass is exactly its input, initial state and outputs, and r, z and n of every step where asked.
"""

import functools

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from omm_pem.gru_recompute import KEEP_CHOICES, gru_sequence


def _case(R, T, I, H, seed, dtype=torch.float32):
    torch.manual_seed(seed)
    gru = nn.GRU(I, H, batch_first=True).to(dtype)
    x = torch.randn(R, T, I, dtype=dtype, requires_grad=True)
    h0 = torch.randn(1, R, H, dtype=dtype, requires_grad=True)
    weight = torch.randn(R, T, H, dtype=dtype)  # a loss that weighs every output differently
    return gru, x, h0, weight


def _grads(fn, gru, x, h0, weight):
    for t in (x, h0, *gru.parameters()):
        t.grad = None
    out, last = fn(gru, x, h0)
    ((out * weight).sum() + last.square().sum()).backward()
    return out.detach(), last.detach(), [t.grad.clone() for t in (x, h0, *gru.parameters())]


@pytest.mark.parametrize("keep", KEEP_CHOICES)
@settings(max_examples=25, deadline=None)
@given(st.integers(1, 5), st.integers(1, 6), st.integers(1, 6), st.integers(1, 6), st.integers(0, 2**16),
       st.one_of(st.none(), st.integers(1, 7)))
def test_equals_autograd_through_nn_gru(keep, R, T, I, H, seed, steps_per_call):
    """Same outputs (bit for bit where recomputing in one block), same gradients to rounding, for
    any sizes and any blocks of steps."""
    gru, x, h0, weight = _case(R, T, I, H, seed)
    out_a, last_a, grads_a = _grads(lambda g, a, b: g(a, b), gru, x, h0, weight)
    run = functools.partial(gru_sequence, keep=keep, steps_per_call=steps_per_call)
    out_b, last_b, grads_b = _grads(run, gru, x, h0, weight)
    if keep == "outputs" and (steps_per_call is None or steps_per_call >= T):
        assert torch.equal(out_a, out_b) and torch.equal(last_a, last_b)
    torch.testing.assert_close(out_b, out_a, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(last_b, last_a, rtol=1e-6, atol=1e-6)
    for a, b in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)


class _Wrapped(nn.Module):
    def __init__(self, gru, keep):
        super().__init__()
        self.gru, self.keep = gru, keep

    def forward(self, x, h0):
        out, last = gru_sequence(self.gru, x, h0, keep=self.keep)
        return out.sin().sum() + last.sum()


@pytest.mark.parametrize("keep", KEEP_CHOICES)
def test_gradients_by_finite_differences(keep):
    """float64 gradcheck of every input: x, h0 and the four GRU tensors."""
    gru, x, h0, _ = _case(3, 4, 5, 4, 0, torch.float64)
    wrapped = _Wrapped(gru, keep)
    names = [name for name, _ in wrapped.named_parameters()]
    weights = tuple(p.detach().clone().requires_grad_(True) for p in wrapped.parameters())

    def f(x, h0, *weights):
        return torch.func.functional_call(wrapped, dict(zip(names, weights, strict=True)), (x, h0))

    assert torch.autograd.gradcheck(f, (x, h0, *weights))


def test_keeps_only_inputs_outputs_and_the_gates_asked_for():
    """What the point of it is: per row, x, h0 and the outputs, and with ``keep="gates"`` r, z and n
    of every step (three gates of H each); never more."""
    R, T, I, H = 4, 9, 6, 5
    gru, x, h0, _ = _case(R, T, I, H, 0)
    params = {p.data_ptr() for p in gru.parameters()}

    def held(fn):
        kept = []

        def pack(t):
            if t.data_ptr() not in params:
                kept.append(t.numel())
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            fn(gru, x, h0)
        return sum(kept)

    assert held(gru_sequence) == R * T * I + R * H + R * T * H
    assert held(functools.partial(gru_sequence, keep="gates")) == R * T * I + R * H + 4 * R * T * H
    assert held(lambda g, a, b: g(a, b)) > 6 * R * T * H  # nn.GRU keeps more for every step
    # in blocks of 4 steps (4, 4, 1): the same, but for the states each block starts from
    for keep, gates in (("outputs", 0), ("gates", 3)):
        blocks = functools.partial(gru_sequence, keep=keep, steps_per_call=4)
        assert held(blocks) == R * T * I + 3 * R * H + (1 + gates) * R * T * H


def test_blocks_of_steps_keep_each_gate_product_within_the_budget(monkeypatch):
    """By default the fewest blocks that keep their (steps, R, 3H) products within STEP_BLOCK_BYTES,
    their lengths differing by one at most: with a budget of 3.5 steps' products, 7 steps run as 3,
    2 and 2 (and with ``steps_per_call=3`` as 3, 3 and 1)."""
    from omm_pem import gru_recompute

    R, T, I, H = 3, 7, 4, 2
    gru, x, h0, _ = _case(R, T, I, H, 0)
    monkeypatch.setattr(gru_recompute, "STEP_BLOCK_BYTES", int(3.5 * R * 3 * H * 4))
    calls = []
    apply = gru_recompute._GatesKeptGRU.apply
    monkeypatch.setattr(gru_recompute._GatesKeptGRU, "apply",
                        lambda x, *rest: calls.append(x.shape[1]) or apply(x, *rest))
    out, last = gru_sequence(gru, x, h0, keep="gates")
    assert calls == [3, 2, 2]
    gru_sequence(gru, x, h0, keep="gates", steps_per_call=3)
    assert calls[3:] == [3, 3, 1]
    ref_out, ref_last = gru(x, h0)
    torch.testing.assert_close(out, ref_out, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(last, ref_last, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    ("make", "x_shape", "h_shape", "match"),
    [
        (lambda: nn.GRU(3, 4, num_layers=2, batch_first=True), (2, 3, 3), (1, 2, 4), "one-layer"),
        (lambda: nn.GRU(3, 4), (2, 3, 3), (1, 2, 4), "batch-first"),
        (lambda: nn.GRU(3, 4, batch_first=True), (2, 3, 5), (1, 2, 4), r"x: expected \(R, T, 3\)"),
        (lambda: nn.GRU(3, 4, batch_first=True), (2, 0, 3), (1, 2, 4), "at least one step"),
        (lambda: nn.GRU(3, 4, batch_first=True), (2, 3, 3), (1, 3, 4), r"h0: expected \(1, 2, 4\)"),
    ],
)
def test_bad_input_is_named(make, x_shape, h_shape, match):
    with pytest.raises(ValueError, match=match):
        gru_sequence(make(), torch.randn(x_shape), torch.randn(h_shape))


@pytest.mark.parametrize("steps", [0, -1, 2.0, True])
def test_bad_steps_per_call_is_named(steps):
    with pytest.raises(ValueError, match="steps_per_call: expected a positive integer or None"):
        gru_sequence(nn.GRU(3, 4, batch_first=True), torch.randn(2, 3, 3), torch.randn(1, 2, 4),
                     steps_per_call=steps)


def test_bad_keep_is_named():
    with pytest.raises(ValueError, match=r"keep: expected one of \('gates', 'outputs'\), got 'all'"):
        gru_sequence(nn.GRU(3, 4, batch_first=True), torch.randn(2, 3, 3), torch.randn(1, 2, 4), keep="all")
