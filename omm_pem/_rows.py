r"""Products over the real rows of a padded tensor that keep the tensor, not the gathered rows.

Training packs the real objects (``pack_objects``): a head's first layer computes
:math:`x_{[keep]} W^\top + b` for the M real rows of a padded x. Autograd through
``index_select`` would keep the gathered (M, F) rows for the weight gradient. Where x is kept for
the backward pass anyway (the GRU features, which Ψ and the contact classifier also read), the
product can instead keep x and the indices and gather the rows again in its backward pass: the
packing then costs no memory of its own. The FLOPs are those of the product of the gathered rows.
"""

from __future__ import annotations

import torch

__all__ = ["rows_product"]


def rows_product(x: torch.Tensor, keep: torch.Tensor, weight: torch.Tensor,
                 bias: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """(M, out) = x[keep] Wᵀ (+ b).

    Args:
        x (Tensor): (R, in), or (B, N, in) read as its B·N rows (any strides: a slice of a larger
            tensor is not copied).
        keep (Tensor): (M,) long, distinct flat row indices.
        weight (Tensor): (out, in). bias (Tensor | None): (out,).
    """
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad
                                    or (bias is not None and bias.requires_grad)):  # fmt: skip
        return _RowsProduct.apply(x, keep, weight, bias)
    return _RowsProduct.forward(x, keep, weight, bias)


def _gather(x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """The rows ``keep`` of x's flat rows, (M, in)."""
    if x.dim() == 2:
        return x.index_select(0, keep)
    N = x.shape[1]
    return x[keep.div(N, rounding_mode="floor"), keep.remainder(N)]


def _scatter(x: torch.Tensor, keep: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Zeros shaped like x with ``rows`` (M, in) at the flat rows ``keep`` (no repeats)."""
    out = x.new_zeros(x.shape)
    if x.dim() == 2:
        return out.index_put_((keep,), rows)
    N = x.shape[1]
    return out.index_put_((keep.div(N, rounding_mode="floor"), keep.remainder(N)), rows)


class _RowsProduct(torch.autograd.Function):
    """``x[keep] @ weight.t() (+ bias)`` whose backward pass keeps ``x`` and ``keep``, not the
    gathered rows, and gathers them again there."""

    @staticmethod
    def forward(x, keep, weight, bias):
        rows = _gather(x, keep)
        return torch.mm(rows, weight.t()) if bias is None else torch.addmm(bias, rows, weight.t())

    @staticmethod
    def setup_context(ctx, inputs, output):
        x, keep, weight, _ = inputs
        ctx.save_for_backward(x, keep, weight)

    @staticmethod
    def backward(ctx, grad):
        x, keep, weight = ctx.saved_tensors
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = _scatter(x, keep, grad @ weight)
        if ctx.needs_input_grad[2]:
            grad_w = grad.t() @ _gather(x, keep)
        if ctx.needs_input_grad[3]:
            grad_b = grad.sum(0)
        return grad_x, None, grad_w, grad_b
