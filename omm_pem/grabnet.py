r"""The refiner Φ: a deterministic GrabNet CoarseNet that places an arm on an object.

Taheri et al., "GRAB: A Dataset of Whole-Body Human Grasping of Objects", ECCV 2020 (CoarseNet), as
modified by Razali & Demiris (AAAI 2024, eqs. 7 and 15): no encoder, no latent, no sampling, and the
output is the arm of side s rather than the hand:

.. math::
    \hat{y}_{\Phi,s,i} = \Phi([y \circ m,\ x_i,\ \mathrm{BPS}_i,\ s])            \quad (7, 15)

The network is CoarseNet's decoder without z: ``X0 = [BN(BPS_i), condition]``, two residual blocks,
the second seeing ``X0`` again, and a linear head. An object's BPS is the same in every row that
refines it (every frame, both sides), so the refiner can take the BPS as a table of U rows with an
index: each first-layer product ``W_bps BN(BPS)`` is then computed once per table row and gathered,
and the BatchNorm statistics weight each table row by how often it is used, which gives the
statistics of the repeated rows exactly. In evaluation, with its BatchNorms folded into the
products, a forecast rollout, which refines with the same BPS at every step, takes those table
products once: its caller passes them in (:meth:`GrabNetRefiner.bps_products`, as the reference
model does, compiled or not), or the refiner keeps them for as long as the table and its weights
stay the same. Its input is object-centric: the kept joints of ``y ∘ m`` and the object's
markers are expressed relative to the object's centroid c_i, and c_i is added back to the
predicted arm, so translating the pose and the object by a vector translates the refined arm by
the same vector (``tests/test_grabnet.py``). Every (side, object) row of a frame refines the same
pose, so the refiner can also take the poses as a table with an index (:class:`CentredPose`):
``W (m ⊙ (y − c_i)) = (W (m ⊙ y)) − (Σ_{j∈m} W_j) c_i``, the pose columns' products once per pose
and only the centroid's once per row.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import NamedTuple

import torch
from torch import nn
from torch.autograd.function import once_differentiable
from torch.nn import functional as F
from torch.utils.checkpoint import checkpoint

from ._checks import check_dims, check_long

__all__ = ["GrabNetRefiner", "ResBlock", "MaskedBatchNorm1d", "CentredPose"]

class CentredPose(NamedTuple):
    r"""The object-centric pose columns of R rows, (R, J·D), from a table of U poses: row r stands
    for ``keep ⊙ (table[index[r]] − c_r)``, joint by joint. A layer's product with it is

    .. math::
        W \big(m \odot (y_{u(r)} - c_r)\big) = (W\, (m \odot y))_{u(r)} - \Big(\sum_{j \in m} W_j\Big)\, c_r

    (W_j: the D columns of joint j), taken once per table row and once per row for the (R, D)
    centroids, instead of once per row for the J·D columns.

    Attributes:
        table (Tensor): (U, J·D), the poses with the joints outside ``keep`` zeroed.
        index (Tensor): (R,) long in [0, U).
        centroid (Tensor): (R, D), c_r.
        keep (Tensor): (J,) bool, the joints Φ sees (the paper's m).
    """

    table: torch.Tensor
    index: torch.Tensor
    centroid: torch.Tensor
    keep: torch.Tensor


#: One block of a layer's input columns: an (R, F) tensor, ``(table, index)`` for the rows
#: ``table[index]`` of a (U, F) table, whose product with the weight is then taken once per table
#: row, or a :class:`CentredPose`.
Part = torch.Tensor | tuple[torch.Tensor, torch.Tensor] | CentredPose


class _FoldedBlock(NamedTuple):
    """A ResBlock in evaluation with its BatchNorms folded in (:meth:`GrabNetRefiner._fold_block`):
    ``[fc1 | skip](x) = x @ w + b`` (fc1 and skip stacked, (Fin, H + W)) and ``fc2(u) = u @ v + c``.
    ``w_bps`` (the first P input rows, the BPS's; None without a BPS) and ``w_cond`` (the other
    rows) are tensors of their own, never views into ``w``: TorchInductor's CPU matrix-product
    template (torch 2.13, max-autotune with frozen weights) reads a view of a frozen weight from
    the weight's start, whatever its offset (``tests/test_compiled.py``)."""

    w: torch.Tensor
    w_bps: torch.Tensor | None
    w_cond: torch.Tensor
    b: torch.Tensor
    v: torch.Tensor
    c: torch.Tensor


class MaskedBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d whose training statistics weight each row by ``row_weight`` (R,) ≥ 0.

    A 0/1 weight is a mask: padded objects and rows excluded from the loss must not enter the
    statistics (``grabnet_bps.md`` §4.4), and weighting instead of indexing avoids a device
    synchronisation. An integer weight counts a row that many times, so a table of distinct rows
    with their use counts has the statistics of the repeated rows.
    A batch of one row normalises to the bias and leaves the running statistics alone.

    Without ``row_weight`` (every row counts, as when the caller packed the real objects) and with
    more than one row, training uses PyTorch's fused batch norm, which saves one tensor for the
    backward pass instead of the weighted path's several; both give the same statistics
    (``tests/test_grabnet.py``).
    """

    #: While True, training normalises with the batch statistics as usual but leaves the running
    #: statistics alone: set by :func:`_statistics_frozen` for a recomputation in the backward pass.
    _frozen: bool = False

    def forward(self, x: torch.Tensor, row_weight: torch.Tensor | None = None) -> torch.Tensor:
        if not self.training:
            return super().forward(x)
        if row_weight is None and x.shape[0] > 1:
            if not self._frozen:
                return super().forward(x)
            mean, var, momentum = self._fused_statistics()
            return F.batch_norm(x, mean, var, self.weight, self.bias, True, momentum, self.eps)
        if row_weight is None:  # a single row; unlike nn.BatchNorm1d this is allowed
            row_weight = x.new_ones(x.shape[0])
        w = row_weight.to(x.dtype)[:, None]  # (R, 1)
        n = w.sum()
        safe_n = n.clamp_min(1.0)
        mean = (x * w).sum(0) / safe_n
        var = ((x - mean) ** 2 * w).sum(0) / safe_n
        if not self._frozen and self.track_running_stats:
            with torch.no_grad():
                momentum = self._count_batch() * (n > 1).to(x.dtype)
                unbiased = var * n / (n - 1).clamp_min(1.0)
                self.running_mean.lerp_(mean.detach(), momentum)
                self.running_var.lerp_(unbiased.detach(), momentum)
        out = (x - mean) * torch.rsqrt(var + self.eps)
        return out * self.weight + self.bias if self.affine else out

    def _fused_statistics(self) -> tuple[torch.Tensor | None, torch.Tensor | None, float]:
        """The running mean, the running variance and the momentum that a training call of the
        fused kernel takes, as ``nn.BatchNorm1d.forward`` passes them (counting the batch where it
        tracks statistics; ``momentum=None``: the cumulative average). While frozen: copies of the
        running statistics, which take the kernel's update and are dropped, so that the output and
        what is kept for backward are those of an unfrozen call."""
        if not self.track_running_stats:
            return None, None, 0.0
        if self._frozen:
            return self.running_mean.clone(), self.running_var.clone(), 0.0
        return self.running_mean, self.running_var, self._count_batch()

    def _count_batch(self) -> float:
        """Count a training batch; return the momentum of its update, as ``nn.BatchNorm1d`` takes
        it (``momentum=None``: the cumulative average, one over the batches counted)."""
        self.num_batches_tracked.add_(1)
        return 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum


@contextlib.contextmanager
def _statistics_frozen(norms: Sequence[MaskedBatchNorm1d], frozen: bool = True) -> Iterator[None]:
    """Within the block, ``norms`` leave their running statistics alone (when ``frozen``)."""
    for bn in norms:
        bn._frozen = frozen
    try:
        yield
    finally:
        for bn in norms:
            bn._frozen = False


class ResBlock(nn.Module):
    """CoarseNet's residual block: Linear–BN–act–Linear–BN plus a skip, then the activation.

    Args:
        in_features (int): Fin.
        out_features (int): Fout.
        hidden (int): width of the inner layer.
        negative_slope (float): LeakyReLU slope. Default 0.2.
        lean (bool): in training with gradients, the inner layer BN₂(fc2(act(BN₁(z)))) keeps
            only fc1's output z for the backward pass and takes its activation and ``fc2``'s
            output again there (:class:`_LeanInnerLayer`; one (R, hidden) × (hidden, Fout)
            product more): an (R, hidden) and an (R, Fout) tensor less between the two passes.
            The outputs, gradients and statistics are those without it (``tests/test_grabnet.py``).
            With row weights (the weighted statistics) the block runs as without it. Default True.

    Shape:
        x: (R, Fin) -> (R, Fout)
    """

    def __init__(self, in_features: int, out_features: int, hidden: int, negative_slope: float = 0.2,
                 lean: bool = True):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden)
        self.bn1 = MaskedBatchNorm1d(hidden)
        self.fc2 = nn.Linear(hidden, out_features)
        self.bn2 = MaskedBatchNorm1d(out_features)
        self.skip = None if in_features == out_features else nn.Linear(in_features, out_features)
        self.negative_slope = negative_slope
        self.lean = bool(lean)

    def forward(self, x: torch.Tensor | Sequence[Part], row_weight: torch.Tensor | None = None,
                joined: dict | None = None) -> torch.Tensor:
        """``x``: the (R, Fin) input, or its column blocks in order (see :data:`Part`), never joined
        while gradients are recorded (the joined input would be one more tensor kept for backward).
        ``joined``: a dict shared by the layers that read the same blocks (both of Φ's blocks), in
        which the plain columns joined with a :class:`CentredPose`'s centroid columns are made and
        kept for backward once (see :func:`_linear`)."""
        act = self.negative_slope
        # LeakyReLU with a positive slope runs in place: its backward reads the sign of its output,
        # so the pre-activation need not be kept
        joined = {} if joined is None else joined  # fc1 and skip read the same blocks
        h = _inner_layer(self, _linear(self.fc1, x, joined), row_weight)
        if self.skip is None:
            skip = _join(x)
            return F.leaky_relu(skip + h, act, inplace=True)
        # only added to h: its backward needs the sign alone (one byte per value), and the sum can
        # take its place, so the block's peak holds one (R, Fout) tensor fewer
        skip = _leaky_relu_keeping_sign(_linear(self.skip, x, joined), act)
        return F.leaky_relu(skip.add_(h), act, inplace=True)


def _inner_layer(block: ResBlock, z: torch.Tensor, row_weight: torch.Tensor | None) -> torch.Tensor:
    """``bn2(fc2(leaky_relu(bn1(z))))``, the block's inner layer from fc1's output z (R, hidden).

    With ``block.lean``, in training with gradients and the fused statistics (every row counts,
    more than one row): :class:`_LeanInnerLayer`, which keeps z alone for the backward pass.
    Otherwise the modules as they are."""
    act = block.negative_slope
    fused = block.lean and block.training and row_weight is None and z.shape[0] > 1
    if not (fused and torch.is_grad_enabled()):
        h = F.leaky_relu(block.bn1(z, row_weight), act, inplace=True)
        return block.bn2(block.fc2(h), row_weight)
    bn1, fc2, bn2 = block.bn1, block.fc2, block.bn2
    return _LeanInnerLayer.apply(z, bn1.weight, bn1.bias, fc2.weight, fc2.bias, bn2.weight, bn2.bias,
                                 (*bn1._fused_statistics(), bn1.eps), (*bn2._fused_statistics(), bn2.eps), act)


class _LeanInnerLayer(torch.autograd.Function):
    r"""A ResBlock's inner layer in training, keeping its input z, the weights and the batch
    statistics for the backward pass, and nothing of size R else:

    .. math::
        u = \mathrm{BN}_1(z),\quad h = \mathrm{LeakyReLU}(u),\quad y = \mathrm{BN}_2(h W_2^\top + b_2)

    Autograd would keep h (for W₂'s gradient and the activation's) and ``h W₂ᵀ + b₂`` (for BN₂'s
    backward): an (R, hidden) and an (R, Fout) tensor. The backward pass takes both again from z,
    with the same kernels (BN₁'s output from PyTorch's batch norm over z, the same ``addmm``), and
    then runs PyTorch's backward kernels in autograd's order: the gradients are autograd's bit for
    bit on a CPU (``tests/test_grabnet.py``), for one more (R, hidden) × (hidden, Fout) product and
    one more pass of BN₁. Gradients of the gradients are not supported.

    ``stats1``, ``stats2``: (running mean, running variance, momentum, eps) of each BatchNorm, as
    :meth:`MaskedBatchNorm1d._fused_statistics` gives them; the forward pass updates them once.
    """

    @staticmethod
    def forward(ctx, z, gamma1, beta1, weight, bias, gamma2, beta2, stats1, stats2, slope):
        u, mean1, invstd1 = torch.native_batch_norm(z, gamma1, beta1, *stats1[:2], True, *stats1[2:])
        h = F.leaky_relu(u, slope, inplace=True)
        y, mean2, invstd2 = torch.native_batch_norm(_affine(h, weight, bias), gamma2, beta2, *stats2[:2], True,
                                                    *stats2[2:])
        ctx.save_for_backward(z, gamma1, beta1, mean1, invstd1, weight, bias, gamma2, mean2, invstd2)
        ctx.eps = stats1[3], stats2[3]
        ctx.slope, ctx.has_beta = slope, (beta1 is not None, beta2 is not None)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        z, gamma1, beta1, mean1, invstd1, weight, bias, gamma2, mean2, invstd2 = ctx.saved_tensors
        needs, (eps1, eps2) = ctx.needs_input_grad, ctx.eps
        h = F.leaky_relu(torch.native_batch_norm(z, gamma1, beta1, None, None, True, 0.0, eps1)[0], ctx.slope,
                         inplace=True)  # as in the forward pass
        mask2 = [True, gamma2 is not None and needs[5], ctx.has_beta[1] and needs[6]]
        d_z2, d_gamma2, d_beta2 = torch.ops.aten.native_batch_norm_backward(
            grad, _affine(h, weight, bias), gamma2, None, None, mean2, invstd2, True, eps2, mask2)
        d_weight = d_z2.t() @ h if needs[3] else None  # as autograd's F.linear backward
        d_bias = d_z2.sum(0) if needs[4] else None
        d_h = d_z2 @ weight
        del d_z2
        d_u = torch.ops.aten.leaky_relu_backward(d_h, h, ctx.slope, True)
        del d_h, h
        mask1 = [needs[0], gamma1 is not None and needs[1], ctx.has_beta[0] and needs[2]]
        d_z, d_gamma1, d_beta1 = torch.ops.aten.native_batch_norm_backward(
            d_u, z, gamma1, None, None, mean1, invstd1, True, eps1, mask1)
        return (d_z if mask1[0] else None, d_gamma1 if mask1[1] else None, d_beta1 if mask1[2] else None,
                d_weight, d_bias, d_gamma2 if mask2[1] else None, d_beta2 if mask2[2] else None, None, None, None)


def _affine(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.linear(x, weight, bias)`` for an (R, in) x, as its CPU kernel takes it."""
    return x @ weight.t() if bias is None else torch.addmm(bias, x, weight.t())


class _LeakyReLUSign(torch.autograd.Function):
    """LeakyReLU that keeps only ``x > 0`` for the backward pass, not a float tensor."""

    @staticmethod
    def forward(ctx, x, slope):
        positive = x > 0
        ctx.save_for_backward(positive)
        ctx.slope = slope
        ctx.mark_dirty(x)  # written in place, as F.leaky_relu(inplace=True) would
        return F.leaky_relu(x, slope, inplace=True)

    @staticmethod
    def backward(ctx, grad):
        (positive,) = ctx.saved_tensors
        # as PyTorch's leaky_relu_backward; the select writes into the scaled copy, so the backward
        # pass holds one (R, F) tensor beside ``grad`` rather than two
        scaled = grad * ctx.slope
        return torch.where(positive, grad, scaled, out=scaled), None


def _leaky_relu_keeping_sign(x: torch.Tensor, slope: float) -> torch.Tensor:
    """``F.leaky_relu(x, slope)``, in place, whose backward pass keeps one bool per value instead of
    the float output (PyTorch keeps the output, since it reads its sign). The gradient is bit for
    bit PyTorch's (``tests/test_grabnet.py``). For a result that is only consumed by additions,
    which keep nothing, this frees the result itself."""
    if x.requires_grad and torch.is_grad_enabled():
        return _LeakyReLUSign.apply(x, slope)
    return F.leaky_relu(x, slope, inplace=True)


def _bn_affine(bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """σ, τ with BN(u) = σ ⊙ u + τ under the running statistics."""
    sigma = torch.rsqrt(bn.running_var + bn.eps)
    if bn.affine:
        sigma = sigma * bn.weight
    tau = -bn.running_mean * sigma
    return sigma, (tau + bn.bias) if bn.affine else tau


def _folded_block(y, v, c, hidden: int, slope: float) -> torch.Tensor:
    """ResBlock with folded BatchNorms after its first product ``y = [fc1 | skip](x)``, (R, H + W)."""
    inner = F.leaky_relu(y[:, :hidden], slope)
    skip = F.leaky_relu(y[:, hidden:], slope)
    return F.leaky_relu(torch.addmm(c, inner, v).add_(skip), slope, inplace=True)


def _join(parts: torch.Tensor | Sequence[Part]) -> torch.Tensor:
    """The (R, Fin) input that the column blocks stand for."""
    if isinstance(parts, torch.Tensor):
        return parts
    blocks = [_rows(p) for p in parts]
    return blocks[0] if len(blocks) == 1 else torch.cat(blocks, dim=-1)


def _rows(part: Part) -> torch.Tensor:
    """The (R, F) columns that one block stands for."""
    if isinstance(part, torch.Tensor):
        return part
    if isinstance(part, CentredPose):
        pose = part.table.index_select(0, part.index).unflatten(1, (part.keep.shape[0], -1))  # (R, J, D)
        return torch.where(part.keep[:, None], pose - part.centroid[:, None], 0.0).flatten(1)
    return part[0].index_select(0, part[1])


def _joined_runs(parts: Sequence[Part]) -> list[Part]:
    """``parts`` with each run of neighbouring plain tensors joined into one, the columns' order kept."""
    runs: list[Part | list[torch.Tensor]] = []
    for part in parts:
        if not isinstance(part, torch.Tensor):
            runs.append(part)
        elif runs and isinstance(runs[-1], list):
            runs[-1].append(part)
        else:
            runs.append([part])
    return [torch.cat(r, dim=-1) if isinstance(r, list) else r for r in runs]


def _width(part: Part) -> int:
    return part.shape[-1] if isinstance(part, torch.Tensor) else part[0].shape[-1]


def _linear(layer: nn.Linear, parts: torch.Tensor | Sequence[Part], joined: dict | None = None) -> torch.Tensor:
    """``layer`` applied to the input that ``parts`` stand for, as ``b + sum_k W_k part_k``.

    A ``(table, index)`` block costs one product per table row, gathered to the R rows. Plain blocks
    are multiplied in place of their concatenation while gradients are recorded; without gradients
    they are joined, as one product is faster. A :class:`CentredPose`'s D centroid columns join the
    first plain block's product; ``joined`` (a dict) keeps that join for other layers that read the
    same blocks, so that it is made, and kept for backward, once.
    """
    if isinstance(parts, torch.Tensor):
        return layer(parts)
    joined = {} if joined is None else joined
    width = sum(_width(p) for p in parts)
    if width != layer.in_features:
        raise ValueError(f"x: expected {layer.in_features} input columns in all, got {width}")
    plain = [p for p in parts if isinstance(p, torch.Tensor)]
    if not torch.is_grad_enabled() and len(plain) == len(parts):
        return layer(torch.cat(plain, dim=-1))
    out, weights, start = None, [], 0
    for part in parts:
        width = _width(part)
        weights.append(layer.weight[:, start : start + width].t())
        start += width
    # the gathered table products first: the first of them is the sum's buffer (no extra (R, out))
    centroids: list[tuple[torch.Tensor, torch.Tensor]] = []  # (c_r (R, D), −Σ_{j∈m} W_j (D, out))
    for part, w in zip(parts, weights, strict=True):
        if not isinstance(part, torch.Tensor):
            g = torch.mm(part[0], w).index_select(0, part[1])  # (U, out) -> (R, out)
            if isinstance(part, CentredPose):  # minus (sum of the kept joints' columns) c_r
                J = part.keep.shape[0]
                w_sum = torch.where(part.keep[:, None, None], w.unflatten(0, (J, -1)), 0.0).sum(0)  # (D, out)
                centroids.append((part.centroid, w_sum.neg()))
            out = g if out is None else out.add_(g)
    products = [(p, w) for p, w in zip(parts, weights, strict=True) if isinstance(p, torch.Tensor)]
    if centroids:
        # the D centroid columns join the first plain block's product: a product of its own with
        # D = 3 columns, and above all its weight gradient (D, R) x (R, out), runs far below the
        # machine's matrix rate, while D more columns of a wider product cost little
        if products:
            (first, w), rest = products[0], products[1:]
            key = (id(first), *(id(c) for c, _ in centroids))  # alive as long as the parts are
            if key not in joined:
                joined[key] = torch.cat([first, *(c for c, _ in centroids)], dim=-1)
            columns = joined[key]
            products = [(columns, torch.cat([w, *(v for _, v in centroids)])), *rest]
        else:
            products = centroids
    for part, w in products:
        out = torch.addmm(layer.bias, part, w) if out is None else out.addmm_(part, w)
    tables = any(not isinstance(p, torch.Tensor) for p in parts)
    return out.add_(layer.bias) if tables else out  # without tables the first addmm added it


class GrabNetRefiner(nn.Module):
    r"""Deterministic CoarseNet Φ over an object's Basis Point Set (eqs. 7, 15).

    Args:
        num_joints (int): J.
        dims (int): D, coordinates of the pose and the object markers.
        markers (int): K, markers per object.
        arm_index (Tensor): (2, A) joint indices of the left and right arm (``Skeleton.arm_index``).
        bps_size (int): P, Basis Point Set length; 0 switches the BPS input off. Default 512.
        fingers (int): F, finger angles of the hand of side s refined with the arm. Default 0.
        label_dim (int): width of an optional object label input. Default 0.
        hidden (int): ResBlock inner width H. Default 128.
        width (int): ResBlock output width W. Default 256.
        centre (str): object-centric frame: ``"xyz"`` (default), ``"horizontal"`` (vertical
            component of the centroid zeroed, as the authors' release does; needs D = 3) or
            ``"none"``.
        recompute (bool): while training with gradients, keep only the inputs for the backward
            pass and run the blocks again there (``torch.utils.checkpoint``) instead of keeping
            their activations: less memory for one more forward pass of Φ. The BatchNorms update
            their running statistics once, in the first pass; the outputs, the gradients and the
            statistics are those without it (``tests/test_grabnet.py``). Default False.
        lean (bool): in training with gradients, each block's inner layer keeps only its first
            product's output and takes the rest again in the backward pass (``ResBlock(lean=True)``):
            an (R, H) and an (R, W) tensor less per block between the passes, for one
            (R, H) × (H, W) product more. Default True.

    Shape:
        - context: (R, J, D), the pose y; the joints of both arms are ignored (masked with m); or
          (U, J, D) with ``context_index``
        - context_index: (R,) long in [0, U) or None: row r uses ``context[context_index[r]]``, so
          rows that refine one pose (every side and object of a frame) share its products
        - markers: (R, K, D), the object x_i
        - bps: (R, P), or a (U, P) table with ``bps_index``; None when ``bps_size == 0``
        - bps_index: (R,) long in [0, U) or None: row r uses ``bps[bps_index[r]]``
        - bps_products: (U, 2 (H + W)) or None, evaluation only: :meth:`bps_products` of ``bps``
        - side: (R,) long, 0 left / 1 right
        - label: (R, label_dim) or None
        - row_weight: (R,) in {0, 1} or None, rows that enter the BatchNorm statistics
        - output: (R, A·D + F), the arm joints of side s (absolute), then its finger angles

    Example:
        >>> from omm_pem import Skeleton
        >>> skel = Skeleton.kit_mmm()
        >>> phi = GrabNetRefiner(53, 3, 4, skel.arm_index, bps_size=16, fingers=19).eval()
        >>> phi(torch.randn(5, 53, 3), torch.randn(5, 4, 3), torch.rand(5, 16),
        ...     torch.tensor([0, 1, 0, 1, 1])).shape
        torch.Size([5, 46])
    """

    def __init__(
        self,
        num_joints: int,
        dims: int,
        markers: int,
        arm_index: torch.Tensor,
        bps_size: int = 512,
        fingers: int = 0,
        label_dim: int = 0,
        hidden: int = 128,
        width: int = 256,
        centre: str = "xyz",
        recompute: bool = False,
        lean: bool = True,
    ) -> None:
        super().__init__()
        arm_index = torch.as_tensor(arm_index, dtype=torch.long)
        if arm_index.dim() != 2 or arm_index.shape[0] != 2:
            raise ValueError(f"arm_index: expected shape (2, A), got {tuple(arm_index.shape)}")
        if centre not in ("xyz", "horizontal", "none"):
            raise ValueError(f"centre: expected 'xyz', 'horizontal' or 'none', got {centre!r}")
        if centre == "horizontal" and dims != 3:
            raise ValueError(f"centre: 'horizontal' needs dims = 3, got dims = {dims}")
        self.num_joints, self.dims, self.markers = num_joints, dims, markers
        self.bps_size, self.fingers, self.label_dim = bps_size, fingers, label_dim
        self.centre = centre
        keep = torch.ones(num_joints, dtype=torch.bool)
        keep[arm_index.flatten()] = False
        self.register_buffer("arm_index", arm_index, persistent=False)
        self.register_buffer("keep", keep, persistent=False)  # the paper's m
        self.out_features = arm_index.shape[1] * dims + fingers
        cond = num_joints * dims + markers * dims + 2 + label_dim
        in0 = bps_size + cond
        self.bps_norm = MaskedBatchNorm1d(bps_size) if bps_size > 0 else None
        self.block1 = ResBlock(in0, width, hidden, lean=lean)
        self.block2 = ResBlock(width + in0, width, hidden, lean=lean)
        self.head = nn.Linear(width, self.out_features)
        self.fold_in_eval = True
        self.recompute = bool(recompute)
        self._folded: tuple | None = None  # see _folded_weights
        self._bps_cache: tuple | None = None  # see _kept_bps_products

    def forward(
        self,
        context: torch.Tensor,
        markers: torch.Tensor,
        bps: torch.Tensor | None,
        side: torch.Tensor,
        label: torch.Tensor | None = None,
        row_weight: torch.Tensor | None = None,
        bps_index: torch.Tensor | None = None,
        bps_products: torch.Tensor | None = None,
        context_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Refine the arm of ``side`` for each row; see the class docstring for shapes.

        ``bps_products`` (evaluation only): :meth:`bps_products` of the table ``bps``, a row per
        table row, used in place of the BPS columns' products. ``context_index``: row r refines
        the pose ``context[context_index[r]]``; outside evaluation with folded BatchNorms the
        products with the pose are then taken once per pose (:class:`CentredPose`).
        """
        self._check(context, markers, bps, side, label, bps_index, bps_products, context_index)
        folded = self._can_fold()
        if context_index is not None and folded:  # few rows; the folded products read whole rows
            context, context_index = context.index_select(0, context_index), None
        centroid = self._centroid(markers)  # (R, D)
        kept = self.keep[:, None]  # (J, 1)
        if context_index is None:
            pose: Part = torch.where(kept, context - centroid[:, None], 0.0).flatten(1)  # (R, J·D)
        else:
            pose = CentredPose(torch.where(kept, context, 0.0).flatten(1), context_index, centroid, self.keep)
        local_markers = markers - centroid[:, None]  # (R, K, D)
        parts = [pose, local_markers.flatten(1), F.one_hot(side, 2).to(markers.dtype)]
        if self.label_dim:
            parts.append(label)
        if folded:
            weights = self._folded_weights()
            # Without products from the caller, the BPS products once per table, kept over a
            # rollout; an inference tensor cannot be kept (no version counter), and its whole table
            # at every step would cost more than its rows; a compiled graph keeps nothing between
            # calls either (the caller passes bps_products instead).
            keep = not (torch.compiler.is_compiling() or bps is None or bps.is_inference())
            if bps_products is None and self.bps_norm is not None and bps_index is not None and keep:
                bps_products = self._kept_bps_products(bps, weights)
            if bps_products is not None:
                out = self._folded_forward(torch.cat(parts, dim=-1), weights, bps_products, bps_index)
            else:
                if self.bps_norm is not None:
                    parts.insert(0, bps if bps_index is None else bps.index_select(0, bps_index))
                out = self._folded_forward(torch.cat(parts, dim=-1), weights)
        elif bps_products is not None:
            raise ValueError("bps_products: only in evaluation without gradients, where Φ folds its BatchNorms "
                             "(bps_products() returns None otherwise); pass bps alone")
        elif self.recompute and self.training and torch.is_grad_enabled():
            out = self._recomputed_forward(parts, bps, row_weight, bps_index)
        else:
            out = self._forward(parts, bps, row_weight, bps_index)
        arm = out[:, : self.out_features - self.fingers].unflatten(-1, (-1, self.dims))
        arm = arm + centroid[:, None]  # back to the input frame
        return torch.cat([arm.flatten(1), out[:, self.out_features - self.fingers :]], dim=-1)

    def _forward(self, parts, bps, row_weight, bps_index) -> torch.Tensor:
        """X0 -> two residual blocks -> head, (R, A·D + F), BatchNorms as they are."""
        x0: list[Part] = list(parts)  # X0 = [BN(BPS), pose, condition], as column blocks
        if self.bps_norm is not None and bps_index is None:
            x0.insert(0, self.bps_norm(bps, row_weight))
        elif self.bps_norm is not None:  # a table row per object, weighted by its use in the statistics
            uses = bps.new_zeros(bps.shape[0]).index_add_(
                0, bps_index, bps.new_ones(bps_index.shape) if row_weight is None else row_weight.to(bps.dtype)
            )  # (U,)
            x0.insert(0, (self.bps_norm(bps, uses), bps_index))
        x0 = _joined_runs(x0)  # (R, P + cond) alone where every block is plain
        joined: dict = {}  # both blocks' first layers read X0's blocks: their joins are made once
        h = self.block1(x0[0] if len(x0) == 1 else x0, row_weight, joined)
        h = self.block2([*x0, h], row_weight, joined)  # the input [X0, h] of CoarseNet's second block
        return self.head(h)  # (R, A·D + F)

    def _recomputed_forward(self, parts, bps, row_weight, bps_index) -> torch.Tensor:
        """:meth:`_forward` under a non-reentrant checkpoint: its activations are not kept but
        recomputed when the backward pass needs them, with the running statistics frozen then, so
        that they are updated by the first pass alone."""
        norms = [m for m in self.modules() if isinstance(m, MaskedBatchNorm1d)]
        passes = 0

        def run(parts, bps, row_weight, bps_index):
            nonlocal passes
            again, passes = passes > 0, passes + 1
            with _statistics_frozen(norms, again):
                return self._forward(parts, bps, row_weight, bps_index)

        return checkpoint(run, parts, bps, row_weight, bps_index, use_reentrant=False)

    # -- evaluation: the BatchNorms folded into the products ------------------------------------
    def _can_fold(self) -> bool:
        """In evaluation without gradients every BatchNorm is an affine map with fixed statistics
        and can be folded into the linear layer next to it."""
        return (self.fold_in_eval and not self.training and not torch.is_grad_enabled()
                and self.block1.skip is not None and self.block2.skip is not None)

    def _folded_forward(self, x0: torch.Tensor, weights: tuple[_FoldedBlock, _FoldedBlock],
                        bps_products: torch.Tensor | None = None,
                        bps_index: torch.Tensor | None = None) -> torch.Tensor:
        """The same function as :meth:`_forward` in evaluation, in five products.

        With BN(u) = σ ⊙ u + τ (σ = γ / sqrt(var + ε), τ = β − σ μ, running statistics):
        BN(W u + b) = (σ W) u + (σ b + τ), and W_P BN(BPS) = (W_P diag σ) BPS + W_P τ for the BPS
        columns of every product that reads X0. Each block's fc1 and skip read the same input, so
        they are stacked into one product. ``x0`` holds the raw BPS in place of BN(BPS), or, with
        ``bps_products`` (:meth:`bps_products`, a row per table row, gathered with ``bps_index``,
        or a row per row without it), only the condition columns: the BPS columns' products are
        then taken from the table.
        """
        a = self.block1.negative_slope
        one, two = weights  # _folded_weights()
        H1, H2 = self.block1.fc1.out_features, self.block2.fc1.out_features
        if bps_products is None:
            h = _folded_block(torch.addmm(one.b, x0, one.w), one.v, one.c, H1, a)
            h = _folded_block(torch.addmm(two.b, torch.cat([x0, h], dim=-1), two.w), two.v, two.c, H2, a)
            return self.head(h)
        rows = bps_products if bps_index is None else bps_products.index_select(0, bps_index)
        first, second = rows.split([one.w.shape[1], two.w.shape[1]], dim=1)  # (R, H + W) each
        h = _folded_block(torch.addmm(first, x0, one.w_cond), one.v, one.c, H1, a)
        h = _folded_block(torch.addmm(second, torch.cat([x0, h], dim=-1), two.w_cond), two.v, two.c, H2, a)
        return self.head(h)

    def bps_products(self, table: torch.Tensor) -> torch.Tensor | None:
        r"""Both blocks' folded first-layer products with the BPS columns, biases included, for
        each row of a (U, P) table: (U, 2 (H + W)), block 1's columns first.

        In evaluation the rows of X0 that come from an object's BPS give the same products at every
        step of a rollout, ``b + W_P BN(BPS_i)``; a caller that refines with the same table over
        many calls takes them once here and passes them to :meth:`forward` as ``bps_products``
        (the reference model's rollout does; a compiled graph, which keeps nothing between calls,
        then reads its weights' BPS columns once per forecast instead of once per step).

        Returns:
            Tensor | None: the products, or None where they cannot stand in for the BPS: in
            training, with gradients, with ``fold_in_eval`` off, or without a BPS input.
        """
        if self.bps_norm is None or not self._can_fold():
            return None
        check_dims("table", table, 2, "(U, P)", last=self.bps_size)
        return self._table_products(table, self._folded_weights())

    def _table_products(self, table: torch.Tensor, weights: tuple[_FoldedBlock, _FoldedBlock]) -> torch.Tensor:
        return torch.cat([torch.addmm(block.b, table, block.w_bps) for block in weights], dim=1)

    def _kept_bps_products(self, table: torch.Tensor, weights: tuple) -> torch.Tensor:
        """:meth:`bps_products`, kept while the same table (the same memory, shape and strides,
        unchanged in place) and the folded weights stay, so that a rollout whose caller does not
        pass them, which refines with the same BPS at every step, takes them once. The cache holds
        the table itself, so its memory cannot be reused by another tensor while it is cached. Not
        for an inference tensor (it has no version counter to tell a change)."""
        key = (table.data_ptr(), tuple(table.shape), table.stride(), table.dtype, table.device)
        cached = self._bps_cache
        if cached is not None and cached[0] == key and cached[1] is weights and cached[2] == table._version:
            return cached[4]
        products = self._table_products(table, weights)
        self._bps_cache = (key, weights, table._version, table, products)
        return products

    def _folded_weights(self) -> tuple[_FoldedBlock, _FoldedBlock]:
        """The folded, transposed weights; rebuilt whenever a tensor they are made from changes in
        place (an optimiser step, ``load_state_dict``, training-mode statistics) or is replaced
        (``.to``, an assigned parameter). Inside a compiled graph they are computed, not kept (with
        TorchInductor's freezing, at compile time)."""
        if torch.compiler.is_compiling():
            return self._fold()
        sources = self._fold_sources()
        versions = None if any(t.is_inference() for t in sources) else tuple(t._version for t in sources)
        cached = self._folded  # (sources, versions, weights); the sources held, so their ids stay theirs
        if (versions is None or cached is None or cached[1] != versions
                or any(a is not b for a, b in zip(cached[0], sources, strict=True))):
            with torch.no_grad():
                cached = (sources, versions, self._fold())
            # tensors made under torch.inference_mode carry no version counter: no cache for them
            self._folded = None if versions is None else cached
        return cached[2]

    def _fold(self) -> tuple[_FoldedBlock, _FoldedBlock]:
        """Both blocks' folded weights (:meth:`_fold_block`)."""
        return self._fold_block(self.block1), self._fold_block(self.block2)

    def _fold_sources(self) -> tuple[torch.Tensor, ...]:
        """Every tensor the folded weights are made from."""
        out: list[torch.Tensor] = []
        for bn in (self.bps_norm, self.block1.bn1, self.block1.bn2, self.block2.bn1, self.block2.bn2):
            if bn is not None:
                out += [bn.running_mean, bn.running_var] + ([bn.weight, bn.bias] if bn.affine else [])
        for layer in (self.block1.fc1, self.block1.fc2, self.block1.skip,
                      self.block2.fc1, self.block2.fc2, self.block2.skip):
            out += [layer.weight, layer.bias]
        return tuple(out)

    def _fold_block(self, block: ResBlock) -> _FoldedBlock:
        """One block's folded weights, each transposed, contiguous and a tensor of its own."""
        sigma1, tau1 = _bn_affine(block.bn1)
        sigma2, tau2 = _bn_affine(block.bn2)
        w = torch.cat([sigma1[:, None] * block.fc1.weight, block.skip.weight])  # (H + W, Fin)
        b = torch.cat([sigma1 * block.fc1.bias + tau1, block.skip.bias])
        w_bps = None
        if self.bps_norm is not None:  # the first P input columns read BN(BPS)
            sigma_p, tau_p = _bn_affine(self.bps_norm)
            P = self.bps_size
            b = b + w[:, :P] @ tau_p
            w_bps = (w[:, :P] * sigma_p).t().contiguous()  # (P, H + W)
            w_cond = w[:, P:].t().contiguous()  # a copy: the columns are strided
            w = torch.cat([w_bps, w_cond])  # (Fin, H + W)
        else:
            w = w_cond = w.t().contiguous()
        v = (sigma2[:, None] * block.fc2.weight).t().contiguous()
        return _FoldedBlock(w, w_bps, w_cond, b, v, (sigma2 * block.fc2.bias + tau2).contiguous())

    def _centroid(self, markers: torch.Tensor) -> torch.Tensor:
        centroid = markers.mean(dim=1)  # (R, D)
        if self.centre == "none":
            return torch.zeros_like(centroid)
        if self.centre == "horizontal":
            return centroid * centroid.new_tensor([1.0, 1.0, 0.0])
        return centroid

    def _check(self, context, markers, bps, side, label, bps_index=None, bps_products=None,
               context_index=None) -> None:  # fmt: skip
        check_dims("context", context, 3, "(R, J, D)", last=self.dims)
        if context.shape[1] != self.num_joints:
            raise ValueError(f"context: expected (R, {self.num_joints}, {self.dims}), got {tuple(context.shape)}")
        check_dims("markers", markers, 3, "(R, K, D)", last=self.dims)
        R = context.shape[0]
        if context_index is not None:
            check_long("context_index", context_index, 1, "(R,)")
            R = context_index.shape[0]
        if markers.shape[:2] != (R, self.markers):
            raise ValueError(f"markers: expected ({R}, {self.markers}, {self.dims}), got {tuple(markers.shape)}")
        if self.bps_size:
            if bps is None:
                raise ValueError(f"bps: expected a (R, {self.bps_size}) tensor, got None")
            check_dims("bps", bps, 2, "(R, P)", last=self.bps_size)
            if bps_index is not None:
                check_long("bps_index", bps_index, 1, "(R,)")
                if bps_index.shape[0] != R:
                    raise ValueError(f"bps_index: expected {R} rows like context, got {bps_index.shape[0]}")
            elif bps.shape[0] != R:
                raise ValueError(f"bps: expected {R} rows like context, got {bps.shape[0]}")
        if bps_products is not None:
            if not self.bps_size:
                raise ValueError("bps_products: given, but this refiner has no BPS input (bps_size = 0)")
            width = sum(b.fc1.out_features + b.fc2.out_features for b in (self.block1, self.block2))
            check_dims("bps_products", bps_products, 2, "(U, X)")
            if tuple(bps_products.shape) != (bps.shape[0], width):
                raise ValueError(f"bps_products: expected ({bps.shape[0]}, {width}), a row per row of bps, "
                                 f"got {tuple(bps_products.shape)}")
        check_long("side", side, 1, "(R,)")
        if side.shape[0] != R:
            raise ValueError(f"side: expected {R} rows like context, got {side.shape[0]}")
        if self.label_dim and (label is None or label.shape != (R, self.label_dim)):
            got = None if label is None else tuple(label.shape)
            raise ValueError(f"label: expected shape ({R}, {self.label_dim}), got {got}")

    def extra_repr(self) -> str:
        return f"bps_size={self.bps_size}, out_features={self.out_features}, centre={self.centre!r}"
