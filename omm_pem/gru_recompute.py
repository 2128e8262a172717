r"""A one-layer GRU over whole sequences that keeps only its inputs and outputs for the backward pass.

PyTorch's GRU on a CPU records every step's gates for the backward pass: about seven (R, H) tensors
per step and sequence row, several times the size of the outputs. :func:`gru_sequence` runs the same
GRU without recording, keeps the input sequence x, the initial state h⁰ and the outputs h¹…h^T, and
recomputes each step's gates from them in the backward pass. With ``gi = W_ih x_t + b_ih`` and
``gh = W_hh h^{t-1} + b_hh``, each split into their r, z, n thirds (PyTorch's layout):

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

The products with the weights are taken once over all steps (W_ih x and the weight gradients), so
the per-step work in the backward pass is one recomputed ``W_hh h^{t-1}`` and one ``∂gh W_hh``.
The forward pass is PyTorch's own GRU, so the outputs are bit for bit those of ``nn.GRU``; the
gradients agree with autograd through ``nn.GRU`` to rounding (``tests/test_gru_recompute.py``).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["gru_sequence"]


def gru_sequence(gru: nn.GRU, x: torch.Tensor, h0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``gru(x, h0)`` for a one-layer, unidirectional, batch-first ``nn.GRU`` with biases, keeping
    only ``x``, ``h0`` and the outputs for the backward pass.

    Args:
        gru (nn.GRU): the weights; ``num_layers=1``, ``batch_first=True``, ``bias=True``.
        x (Tensor): (R, T, I) input sequences.
        h0 (Tensor): (1, R, H) initial states.

    Returns:
        tuple[Tensor, Tensor]: outputs (R, T, H) and the last state (1, R, H), as ``gru(x, h0)``.
    """
    if gru.num_layers != 1 or gru.bidirectional or not gru.batch_first or not gru.bias:
        raise ValueError(
            f"gru: expected a one-layer, unidirectional, batch-first GRU with biases, got {gru}"
        )
    if x.dim() != 3 or x.shape[-1] != gru.input_size:
        raise ValueError(f"x: expected (R, T, {gru.input_size}), got {tuple(x.shape)}")
    if x.shape[1] == 0:
        raise ValueError("x: expected at least one step, got T = 0")
    if h0.shape != (1, x.shape[0], gru.hidden_size):
        raise ValueError(f"h0: expected (1, {x.shape[0]}, {gru.hidden_size}), got {tuple(h0.shape)}")
    out = _RecomputedGRU.apply(x, h0, gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    return out, out[:, -1].unsqueeze(0)


class _RecomputedGRU(torch.autograd.Function):
    """x (R, T, I), h0 (1, R, H) and the four GRU tensors -> outputs (R, T, H)."""

    @staticmethod
    def forward(ctx, x, h0, w_ih, w_hh, b_ih, b_hh):
        out, _ = torch.gru(x, h0, (w_ih, w_hh, b_ih, b_hh), True, 1, 0.0, False, False, True)
        ctx.save_for_backward(x, h0, out, w_ih, w_hh, b_ih, b_hh)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, h0, out, w_ih, w_hh, b_ih, b_hh = ctx.saved_tensors
        R, T, H = out.shape
        flat_x = x.reshape(R * T, -1)
        prev = torch.cat([h0[0].unsqueeze(1), out[:, :-1]], dim=1)  # h^{t-1}, (R, T, H)
        flat_prev = prev.reshape(R * T, H)
        # Both products of every step at once (all h^{t-1} are known); the gates step by step below.
        gi = torch.addmm(b_ih, flat_x, w_ih.t()).view(R, T, 3 * H)
        gh = torch.addmm(b_hh, flat_prev, w_hh.t()).view(R, T, 3 * H)
        d_gh = torch.empty_like(gh)  # ∂gh of every step; ∂gi equals it but for the n third, d_in
        d_in = out.new_empty(R, T, H)
        delta = grad_out[:, -1]  # δ of h^T
        for t in range(T - 1, -1, -1):
            rz = torch.sigmoid(gi[:, t, : 2 * H] + gh[:, t, : 2 * H])
            r, z, h_n = rz[:, :H], rz[:, H:], gh[:, t, 2 * H :]
            n = torch.tanh(torch.addcmul(gi[:, t, 2 * H :], r, h_n))
            slope = torch.addcmul(rz, rz, rz, value=-1.0)  # σ' = σ (1 − σ), for r and z at once
            torch.mul(delta - delta * z, 1.0 - n * n, out=d_in[:, t])  # δ_n
            torch.mul(d_in[:, t], r, out=d_gh[:, t, 2 * H :])
            torch.mul(d_in[:, t] * h_n, slope[:, :H], out=d_gh[:, t, :H])  # δ_r
            torch.mul(delta * (prev[:, t] - n), slope[:, H:], out=d_gh[:, t, H : 2 * H])  # δ_z
            delta = torch.addmm(delta * z, d_gh[:, t], w_hh)  # δ of h^{t-1}: through z and the product
            if t > 0:
                delta += grad_out[:, t - 1]  # and from the output h^{t-1}
        del gi, gh
        flat_gh = d_gh.view(R * T, 3 * H)
        d_rz, d_in = flat_gh[:, : 2 * H], d_in.view(R * T, H)
        grad_x = grad_w_ih = grad_w_hh = grad_b_ih = grad_b_hh = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.addmm(d_in @ w_ih[2 * H :], d_rz, w_ih[: 2 * H]).view_as(x)
        if ctx.needs_input_grad[2]:
            grad_w_ih = torch.cat([d_rz.t() @ flat_x, d_in.t() @ flat_x])
        if ctx.needs_input_grad[3]:
            grad_w_hh = flat_gh.t() @ flat_prev
        if ctx.needs_input_grad[4]:
            grad_b_ih = torch.cat([d_rz.sum(0), d_in.sum(0)])
        if ctx.needs_input_grad[5]:
            grad_b_hh = flat_gh.sum(0)
        grad_h0 = delta.unsqueeze(0) if ctx.needs_input_grad[1] else None
        return grad_x, grad_h0, grad_w_ih, grad_w_hh, grad_b_ih, grad_b_hh
