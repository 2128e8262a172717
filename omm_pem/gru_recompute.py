r"""A one-layer GRU over whole sequences whose backward pass is written out, keeping less than ``nn.GRU``.

PyTorch's GRU on a CPU records every step's operations for the backward pass: about seven (R, H)
tensors per step and sequence row, several times the size of the outputs. :func:`gru_sequence`
runs the same GRU and keeps, beside the input sequence x, the initial state h⁰ and the outputs
h¹…h^T, either

- ``keep="gates"``: the r, z and n gates of every step, (R, 3H) per step; the backward pass takes
  the n third of the recurrent product, ``W_hn h^{t-1} + b_hn``, again over all steps at once (a
  third of one product); or
- ``keep="outputs"``: nothing else, recomputing each step's gates from x and the outputs in the
  backward pass (both products with the weights again, taken over all steps at once).

With ``gi = W_ih x_t + b_ih`` and ``gh = W_hh h^{t-1} + b_hh``, each split into their r, z, n
thirds (PyTorch's layout):

.. math::
    r = \sigma(gi_r + gh_r),\quad z = \sigma(gi_z + gh_z),\quad n = \tanh(gi_n + r \odot gh_n),\quad
    h^t = (1 - z) \odot n + z \odot h^{t-1}

and, for an incoming gradient δ of h^t,

.. math::
    \delta_n = \delta \odot (1 - z) \odot (1 - n^2),\quad
    \delta_z = \delta \odot (h^{t-1} - n) \odot z (1 - z),\quad
    \delta_r = \delta_n \odot gh_n \odot r (1 - r)

    \partial gi = [\delta_r, \delta_z, \delta_n],\quad \partial gh = [\delta_r, \delta_z, \delta_n \odot r],\quad
    \partial h^{t-1} = \delta \odot z + \partial gh\, W_{hh}

The weight gradients and ``∂x`` are products taken once over all steps; per step the backward pass
takes one ``∂gh W_hh`` (and, with ``keep="outputs"``, reads the gates of a recomputed
``W_hh h^{t-1}``).
With ``keep="outputs"`` the forward pass is PyTorch's own GRU, so the outputs are bit for bit those
of ``nn.GRU``; with ``keep="gates"`` it runs the steps of PyTorch's CPU GRU cell in the same order
(outputs equal to rounding). The gradients agree with autograd through ``nn.GRU`` to rounding
(``tests/test_gru_recompute.py``).

Long sequences run in consecutive blocks of steps, each block's last state the next one's h⁰, so
that no (steps, R, 3H) tensor of a block is larger than :data:`STEP_BLOCK_BYTES`: a block's
products are still taken over all its steps at once, and what is kept is the same.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["gru_sequence", "KEEP_CHOICES", "STEP_BLOCK_BYTES"]

#: What :func:`gru_sequence` keeps for the backward pass beside x, h⁰ and the outputs.
KEEP_CHOICES = ("gates", "outputs")

#: The most bytes of a block's (steps, R, 3H) gate products (16 MiB). glibc's malloc maps a block
#: above 32 MiB on its own wherever no free chunk of its heap holds it, and returns it when freed,
#: so a tensor that large often comes in fresh pages, each one faulted in and zeroed by the kernel.
#: On the development machine the default model's all-steps input product at batch 128,
#: (20532, 256) × (256, 768), ran at 109 GFLOP/s into a fresh 60 MB output, against 150 into a
#: reused one. Blocks of 16 MiB or less come from the heap again.
STEP_BLOCK_BYTES = 16 * 2**20


def gru_sequence(
    gru: nn.GRU, x: torch.Tensor, h0: torch.Tensor, keep: str = "outputs", steps_per_call: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``gru(x, h0)`` for a one-layer, unidirectional, batch-first ``nn.GRU`` with biases, with the
    backward pass written out.

    Args:
        gru (nn.GRU): the weights; ``num_layers=1``, ``batch_first=True``, ``bias=True``.
        x (Tensor): (R, T, I) input sequences; a step-major layout (``x.transpose(0, 1)``
            contiguous) is read without a copy.
        h0 (Tensor): (1, R, H) initial states.
        keep (str): ``"outputs"`` (default) keeps only ``x``, ``h0`` and the outputs for the
            backward pass and recomputes the gates there; ``"gates"`` also keeps r, z and n
            (R, T, 3H) and recomputes only the n third of the recurrent product.
        steps_per_call (int | None): steps per block (the last one takes the rest); None: the
            fewest blocks that keep a block's (steps, R, 3H) products within
            :data:`STEP_BLOCK_BYTES` (at least one step each), their lengths differing by one at most.

    Returns:
        tuple[Tensor, Tensor]: outputs (R, T, H) and the last state (1, R, H), as ``gru(x, h0)``.
    """
    if gru.num_layers != 1 or gru.bidirectional or not gru.batch_first or not gru.bias:
        raise ValueError(
            f"gru: expected a one-layer, unidirectional, batch-first GRU with biases, got {gru}"
        )
    if keep not in KEEP_CHOICES:
        raise ValueError(f"keep: expected one of {KEEP_CHOICES}, got {keep!r}")
    if x.dim() != 3 or x.shape[-1] != gru.input_size:
        raise ValueError(f"x: expected (R, T, {gru.input_size}), got {tuple(x.shape)}")
    if x.shape[1] == 0:
        raise ValueError("x: expected at least one step, got T = 0")
    if h0.shape != (1, x.shape[0], gru.hidden_size):
        raise ValueError(f"h0: expected (1, {x.shape[0]}, {gru.hidden_size}), got {tuple(h0.shape)}")
    if steps_per_call is not None and (isinstance(steps_per_call, bool) or not isinstance(steps_per_call, int)
                                       or steps_per_call < 1):
        raise ValueError(f"steps_per_call: expected a positive integer or None, got {steps_per_call!r}")
    weights = (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    function = _GatesKeptGRU if keep == "gates" else _RecomputedGRU
    R, T = x.shape[:2]
    if steps_per_call is None:
        lengths = _step_blocks(T, R * 3 * gru.hidden_size * x.element_size())
    else:
        lengths = [steps_per_call] * (T // steps_per_call) + [T % steps_per_call] * (T % steps_per_call > 0)
    if len(lengths) == 1:
        out = function.apply(x, h0, *weights)
        return out, out[:, -1].unsqueeze(0)
    # split step-major (one backward cat of the blocks' gradients, not a zero-padded copy per block)
    blocks, h = [], h0
    for steps in x.transpose(0, 1).split(lengths):
        out = function.apply(steps.transpose(0, 1), h, *weights)  # (R, steps, H), a step-major view
        blocks.append(out.transpose(0, 1))
        h = out[:, -1].unsqueeze(0)
    return torch.cat(blocks).transpose(0, 1), h


def _step_blocks(steps: int, bytes_per_step: int) -> list[int]:
    """The lengths of the fewest blocks of ``steps`` consecutive steps whose tensors of
    ``bytes_per_step`` per step stay within :data:`STEP_BLOCK_BYTES` (one step at least per
    block), differing by one step at most.

    Example:
        >>> _step_blocks(29, 2 * 2**20)
        [8, 7, 7, 7]
    """
    count = -(-steps // max(1, STEP_BLOCK_BYTES // bytes_per_step))
    return [steps // count + 1] * (steps % count) + [steps // count] * (count - steps % count)


class _RecomputedGRU(torch.autograd.Function):
    """x (R, T, I), h0 (1, R, H) and the four GRU tensors -> outputs (R, T, H); keeps x, h0, out."""

    @staticmethod
    def forward(ctx, x, h0, w_ih, w_hh, b_ih, b_hh):
        out, _ = torch.gru(x, h0, (w_ih, w_hh, b_ih, b_hh), True, 1, 0.0, False, False, True)
        ctx.save_for_backward(x, h0, out, w_ih, w_hh, b_ih, b_hh)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, h0, out, w_ih, w_hh, b_ih, b_hh = ctx.saved_tensors
        R, T, H = out.shape
        steps = _step_major(x)
        prev = torch.cat([h0, out.transpose(0, 1)[:-1]])  # h^{t-1} of every step, (T, R, H)
        # Both products of every step at once (all h^{t-1} are known); the gates step by step.
        gates = _recomputed_gates(torch.addmm(b_ih, steps, w_ih.t()).view(T, R, 3 * H),
                                  torch.addmm(b_hh, prev.view(T * R, H), w_hh.t()).view(T, R, 3 * H))
        d_gh, d_in, d_h0 = _through_time(grad_out, prev, w_hh, gates)
        del gates  # and with it both products, before the weight gradients
        return _gradients(ctx, steps, prev, w_ih, d_gh, d_in, d_h0)


class _GatesKeptGRU(torch.autograd.Function):
    """x (R, T, I), h0 (1, R, H) and the four GRU tensors -> outputs (R, T, H); keeps x (step-major),
    h0, the outputs and, per step, r and z (T, R, 2H) and n (T, R, H). The backward pass takes the
    n third of the recurrent product again, for all steps at once."""

    @staticmethod
    def forward(ctx, x, h0, w_ih, w_hh, b_ih, b_hh):
        R, T, _ = x.shape
        H = w_hh.shape[1]
        # PyTorch's CPU GRU cell, step by step, over step-major tensors (every step's rows contiguous):
        # the input products of all steps at once, then per step the recurrent product and the gates
        steps = _step_major(x)
        gi = torch.addmm(b_ih, steps, w_ih.t()).view(T, R, 3 * H)
        out, n, rz = x.new_empty(T, R, H), x.new_empty(T, R, H), x.new_empty(T, R, 2 * H)
        h = h0[0]
        for t in range(T):
            gh = torch.addmm(b_hh, h, w_hh.t())  # (R, 3H)
            torch.add(gh[:, : 2 * H], gi[t, :, : 2 * H], out=rz[t]).sigmoid_()
            torch.tanh(torch.addcmul(gi[t, :, 2 * H :], gh[:, 2 * H :], rz[t, :, :H]), out=n[t])
            h = torch.addcmul(n[t], h - n[t], rz[t, :, H:], out=out[t])  # (h - n) z + n
        ctx.save_for_backward(steps, h0, out, w_ih, w_hh, b_hh, rz, n)
        return out.transpose(0, 1)

    @staticmethod
    def backward(ctx, grad_out):
        steps, h0, out, w_ih, w_hh, b_hh, rz, n = ctx.saved_tensors
        T, R, H = out.shape
        prev = torch.cat([h0, out[:-1]])
        # gh_n = W_hn h^{t-1} + b_hn again, for every step at once: a third of the recurrent product
        gh_n = torch.addmm(b_hh[2 * H :], prev.view(T * R, H), w_hh[2 * H :].t()).view(T, R, H)
        d_gh, d_in, d_h0 = _through_time(grad_out, prev, w_hh, lambda t: (rz[t], n[t], gh_n[t]))
        gh_n = None  # freed before the weight gradients (the gates' closure reads this name)
        return _gradients(ctx, steps, prev, w_ih, d_gh, d_in, d_h0)


def _recomputed_gates(gi: torch.Tensor, gh: torch.Tensor):
    """``gates(t)`` for :func:`_through_time` from both products of every step, (T, R, 3H) each."""
    H = gh.shape[-1] // 3

    def gates(t):
        rz = torch.sigmoid(gi[t, :, : 2 * H] + gh[t, :, : 2 * H])
        h_n = gh[t, :, 2 * H :]
        return rz, torch.tanh(torch.addcmul(gi[t, :, 2 * H :], rz[:, :H], h_n)), h_n

    return gates


def _step_major(x: torch.Tensor) -> torch.Tensor:
    """(R, T, I) -> (T·R, I): the rows of each step together."""
    return x.transpose(0, 1).reshape(-1, x.shape[-1])


def _through_time(grad_out, prev, w_hh, gates):
    """Back through the steps, from the last: ∂gh (T, R, 3H) and ∂gi_n (T, R, H) of every step
    and ∂h⁰ (R, H), given the outputs' gradient (R, T, H), the states h^{t-1} of every step
    ``prev`` (T, R, H) and ``gates(t)``: step t's r and z (R, 2H), n and gh_n (R, H each)."""
    T, R, H = prev.shape
    d_gh = prev.new_empty(T, R, 3 * H)  # ∂gh of every step; ∂gi equals it but for the n third, d_in
    d_in = prev.new_empty(T, R, H)
    delta = grad_out[:, -1]  # δ of h^T
    for t in range(T - 1, -1, -1):
        rz, n, h_n = gates(t)
        r, z = rz[:, :H], rz[:, H:]
        slope = torch.addcmul(rz, rz, rz, value=-1.0)  # σ' = σ (1 − σ), for r and z at once
        torch.mul(delta - delta * z, 1.0 - n * n, out=d_in[t])  # δ_n
        torch.mul(d_in[t], r, out=d_gh[t, :, 2 * H :])
        torch.mul(d_in[t] * h_n, slope[:, :H], out=d_gh[t, :, :H])  # δ_r
        torch.mul(delta * (prev[t] - n), slope[:, H:], out=d_gh[t, :, H : 2 * H])  # δ_z
        delta = torch.addmm(delta * z, d_gh[t], w_hh)  # δ of h^{t-1}: through z and the product
        if t > 0:
            delta += grad_out[:, t - 1]  # and from the output h^{t-1}
    return d_gh, d_in, delta


def _gradients(ctx, steps, prev, w_ih, d_gh, d_in, d_h0):
    """The gradients of (x, h0, w_ih, w_hh, b_ih, b_hh) from :func:`_through_time`'s, with the input
    ``steps`` step-major (T·R, I): products over all steps at once."""
    T, R, H = prev.shape
    flat_gh = d_gh.view(T * R, 3 * H)
    d_rz, d_in = flat_gh[:, : 2 * H], d_in.view(T * R, H)
    grad_x = grad_w_ih = grad_w_hh = grad_b_ih = grad_b_hh = None
    if ctx.needs_input_grad[0]:
        grad_x = torch.addmm(d_in @ w_ih[2 * H :], d_rz, w_ih[: 2 * H]).view(T, R, -1).transpose(0, 1)
    if ctx.needs_input_grad[2]:
        grad_w_ih = torch.cat([d_rz.t() @ steps, d_in.t() @ steps])
    if ctx.needs_input_grad[3]:
        grad_w_hh = flat_gh.t() @ prev.view(T * R, H)
    if ctx.needs_input_grad[4]:
        grad_b_ih = torch.cat([d_rz.sum(0), d_in.sum(0)])
    if ctx.needs_input_grad[5]:
        grad_b_hh = flat_gh.sum(0)
    grad_h0 = d_h0.unsqueeze(0) if ctx.needs_input_grad[1] else None
    return grad_x, grad_h0, grad_w_ih, grad_w_hh, grad_b_ih, grad_b_hh
