r"""The Pose Ensemble Module (PEM): refine an arm with the object its hand holds.

Razali & Demiris, AAAI 2024, eqs. 5–8 (reconstruction, one side) and 13–17 (forecasting, both
sides). A contact classifier picks, per side s, one of the N objects or "no contact"; a refiner Φ
proposes the arm for every object; the selection replaces the arm of side s:

.. math::
    \hat{\beta}_s = \mathrm{GS}(c_s),\quad c_{s,j} = \varphi_{c_2}([g_j, l_j, s])          \quad (5, 13)

    \hat{y}_\Psi = \Psi(g_h)\ (+\ \hat{y}^{t-1})                                           \quad (6, 14)

    \hat{y}_{\Phi,s,i} = \Phi([y \circ m,\ x_i,\ \mathrm{BPS}_i,\ s])                       \quad (7, 15)

    \hat{y} \leftarrow \hat{y} \circ m_s + \Big(\sum_i \hat{\beta}_{s,i}\, \hat{y}_{\Phi,s,i}
        + \hat{\beta}_{s,h}\, \hat{y}\Big) \circ (1 - m_s)                                 \quad (8, 16, 17)

GS is the straight-through Gumbel-Softmax in training and a deterministic argmax in evaluation.
Sides are applied in the order given (left then right for eqs. 16–17). The arm is written with an
index scatter, so every joint outside the refined arms equals the base pose bit for bit; padded
objects get −inf logits and are never selected. In evaluation, with a hard selection, Φ can run for
the selected object only (``selected_only``), which gives the same pose as running it for all.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from ._checks import check_bool_mask, check_dims, check_long, check_same
from ._rows import rows_product
from .grabnet import GrabNetRefiner
from .omm import mlp

__all__ = ["ContactClassifier", "PoseEnsembleModule", "PEMOutput"]


class ContactClassifier(nn.Module):
    r"""φ_c2: a logit per entity, conditioned on the side one-hot (eqs. 5, 13).

    Args:
        feature_dim (int): F.
        label_dim (int): L.
        hidden (int): hidden width. Default 256.
        layers (int): Linear layers. Default 2.
        pack_objects (bool): in training, compute the logits of the real entities only (the
            padded objects' are −inf either way; one ``nonzero`` per call). Default True.

    Shape:
        - features: (B, N+1, F), labels: (B, N+1, L), sides: (B, S) long, object_mask: (B, N)
        - output: (B, S, N+1) logits; padded objects hold −inf, index N ("no contact") is finite
    """

    def __init__(self, feature_dim: int, label_dim: int, hidden: int = 256, layers: int = 2,
                 pack_objects: bool = True):  # fmt: skip
        super().__init__()
        self.net = mlp(feature_dim + label_dim + 2, hidden, 1, layers)
        self.pack_objects = pack_objects

    def forward(
        self,
        features: torch.Tensor,
        labels: torch.Tensor,
        sides: torch.Tensor,
        object_mask: torch.Tensor,
    ) -> torch.Tensor:
        B, E, _ = features.shape
        real = torch.cat([object_mask, object_mask.new_ones(B, 1)], dim=1)  # (B, N+1)
        # the real entities only; nonzero has a data-dependent size, so not inside torch.compile
        pack = self.pack_objects and self.training and not torch.compiler.is_compiling()
        keep = real.reshape(-1).nonzero().squeeze(1) if pack else None  # (M,) flat indices into B·(N+1)
        # The first layer on [g_j, l_j, onehot(s)] is W_e [g_j, l_j] + W_s onehot(s) + b: the entity
        # part is computed once per entity, the side part is a bias per side (column s of W_s), so
        # the (B, S, N+1, F+L+2) input is never built.
        first = self.net[0]
        width = first.in_features - 2
        f = features.shape[-1]
        g, lab = features.reshape(B * E, f), labels.reshape(B * E, -1)
        if keep is not None:  # W_g g + W_l l for the real rows, (M, H); g and l are kept, not their rows
            entity = rows_product(g, keep, first.weight[:, :f], first.bias)
            entity = entity + rows_product(lab, keep, first.weight[:, f:width])
        elif torch.is_grad_enabled():  # W_g g + W_l l: the (rows, F+L) concatenation is never kept
            entity = torch.addmm(first.bias, g, first.weight[:, :f].t()).addmm_(lab, first.weight[:, f:width].t())
        else:  # one product is faster
            entity = F.linear(torch.cat([g, lab], -1), first.weight[:, :width], first.bias)  # (B·(N+1), H)
        w_side = first.weight[:, width:]  # (H, 2): column s is side s's bias
        if torch.is_grad_enabled():
            # A product with the one-hot rather than indexing W_s by the sides: the gradient of an
            # index with repeated entries is accumulated in an order that varies between calls on
            # several threads, and so would the weights, bit for bit, between runs of one seed.
            side_bias = F.one_hot(sides, 2).to(w_side.dtype) @ w_side.t()  # (B, S, H)
        else:
            # Without gradients, the columns themselves: the same values (1·w + 0·w' is exact), and
            # no product with a column slice of the weight, which TorchInductor's CPU matrix-product
            # template miscompiles when the weights are frozen (torch 2.13, max-autotune: it reads
            # the slice from the weight's first columns; tests/test_compiled.py).
            side_bias = w_side.t()[sides]  # (B, S, H)
        if keep is None:
            entity = entity.view(B, E, -1)
            logits = self.net[1:](entity.unsqueeze(1) + side_bias.unsqueeze(2)).squeeze(-1)  # (B, S, N+1)
            return logits.masked_fill(~real.unsqueeze(1), float("-inf"))
        # each kept entity with the side biases of its sample: (M, S, H), then a logit per side
        sample = keep.div(E, rounding_mode="floor")
        if len(self.net) == 3 and type(self.net[1]) is nn.ReLU and torch.is_grad_enabled():
            rows = _side_logits(entity, side_bias, sample, self.net[2].weight, self.net[2].bias)  # (M, S)
        else:
            hidden = side_bias.index_select(0, sample).add_(entity.unsqueeze(1))
            rows = self.net[1:](hidden).squeeze(-1)  # (M, S)
        logits = rows.new_full((B * E, sides.shape[1]), float("-inf")).index_put_((keep,), rows)
        return logits.view(B, E, -1).transpose(1, 2).contiguous()  # (B, S, N+1)


class _SideLogits(torch.autograd.Function):
    """φ_c2's last two layers, ``w · relu(e_m + s_{b(m)}) + b``, over the (M, S, H) sums of each
    entity's part e (M, H) and its sample's side parts s (B, S, H), keeping e and s for the backward
    pass instead of the (M, S, H) activations that ``nn.Sequential`` keeps: the backward pass adds
    the parts and takes the ReLU again (element-wise work, no product). The products and their
    FLOPs are those of ``nn.Linear``."""

    @staticmethod
    def forward(entity, side_bias, sample, weight, bias):
        act = _side_activations(entity, side_bias, sample)
        return torch.addmm(bias, act.flatten(0, 1), weight.t()).view(act.shape[:2])  # (M, S)

    @staticmethod
    def setup_context(ctx, inputs, output):
        entity, side_bias, sample, weight, _ = inputs
        ctx.save_for_backward(entity, side_bias, sample, weight)

    @staticmethod
    def backward(ctx, grad):
        entity, side_bias, sample, weight = ctx.saved_tensors
        act = _side_activations(entity, side_bias, sample)  # (M, S, H), recomputed
        g = grad.reshape(-1, 1)  # (M·S, 1)
        grad_w = g.t() @ act.flatten(0, 1) if ctx.needs_input_grad[3] else None
        grad_b = g.sum(0) if ctx.needs_input_grad[4] else None
        # through the ReLU as PyTorch's threshold_backward: zero where the activation is not positive.
        # g wᵀ as a broadcast product, not torch.mm: over one inner column the matrix product is an
        # outer product, which the element-wise kernel writes faster on a CPU; each entry is the
        # one product g_m w_h either way, so the values are the same bit for bit
        d = (g * weight).view(act.shape).masked_fill_(act <= 0, 0.0)
        grad_e = d.sum(1) if ctx.needs_input_grad[0] else None
        grad_s = torch.zeros_like(side_bias).index_add_(0, sample, d) if ctx.needs_input_grad[1] else None
        return grad_e, grad_s, None, grad_w, grad_b


def _side_activations(entity: torch.Tensor, side_bias: torch.Tensor, sample: torch.Tensor) -> torch.Tensor:
    """relu(e_m + s_{b(m)}), (M, S, H), for e (M, H), s (B, S, H) and the sample b(m) of each row (M,)."""
    return side_bias.index_select(0, sample).add_(entity.unsqueeze(1)).relu_()


def _side_logits(entity, side_bias, sample, weight, bias) -> torch.Tensor:
    """(M, S) logits ``w · relu(e_m + s_{b(m)}) + b`` (see :class:`_SideLogits`)."""
    return _SideLogits.apply(entity, side_bias, sample, weight, bias)


@dataclass
class PEMOutput:
    """Result of :class:`PoseEnsembleModule`.

    Attributes:
        pose (Tensor): ŷ, the refined pose, (B, J, D).
        fingers (Tensor | None): refined finger angles, (B, 2, F).
        base_pose (Tensor): ŷ_Ψ, (B, J, D).
        base_fingers (Tensor | None): Ψ's finger angles, (B, 2, F).
        beta (Tensor): β̂, one-hot per side over N objects + "no contact", (B, S, N+1).
        contact_logits (Tensor): c, (B, S, N+1); −inf on padded objects.
        refined (Tensor | None): Φ for every (side, object), (B, S, N, A·D + F); zeros on padded
            objects; None when only the selected object was refined.
    """

    pose: torch.Tensor
    fingers: torch.Tensor | None
    base_pose: torch.Tensor
    base_fingers: torch.Tensor | None
    beta: torch.Tensor
    contact_logits: torch.Tensor
    refined: torch.Tensor | None


class PoseEnsembleModule(nn.Module):
    r"""Pose Ensemble Module (eqs. 5–8, 13–17) around a pose decoder Ψ and a refiner Φ.

    Args:
        feature_dim (int): F, width of the per-entity features g_j.
        label_dim (int): L, width of the entity labels l_j.
        num_joints (int): J.
        dims (int): D.
        markers (int): K, markers per object.
        arm_index (Tensor): (2, A) arm joint indices per side (``Skeleton.arm_index``).
        fingers (int): finger angles per hand F_h carried with the pose (0: none). Default 0.
        bps_size (int): P for Φ; 0 switches BPS off. Default 512.
        refiner_hidden (int): Φ's ResBlock inner width. Default 128.
        refiner_width (int): Φ's ResBlock output width. Default 256.
        refiner_centre (str): Φ's object-centric frame, see :class:`GrabNetRefiner`.
        refiner_recompute (bool): Φ recomputes its activations in the backward pass instead of
            keeping them (``GrabNetRefiner(recompute=True)``). Default False.
        refiner_lean (bool): Φ's blocks keep only their first products' outputs for their inner
            layers and take the rest again in the backward pass (``GrabNetRefiner(lean=True)``).
            Default True.
        classifier_hidden (int): φ_c2's hidden width. Default 256.
        decoder (bool): build a Ψ MLP from the human feature g_h; without it the caller passes
            ``base_pose``. Default True.
        decoder_hidden (int): Ψ's hidden width. Default 256.
        displacement (bool): Ψ predicts a displacement added to ``previous_pose`` (eq. 14).
        tau (float): Gumbel-Softmax temperature. Default 1.0.
        pack_objects (bool): run Φ on the real objects only (padded slots cost nothing), and in
            training the contact classifier too. Default True; False keeps shapes static (no host
            synchronisation) at the price of padded rows.
        selected_in_eval (bool): in evaluation, run Φ for the selected object of each side only
            (the same pose as refining all objects, at a fraction of the cost). Default True.
        bps_table (bool): Φ reads the BPS as one table row per object, so that its first-layer
            products with the BPS are taken once per object (and once per window with
            ``bps_index``) instead of once per (row, side, object); False gathers a BPS row for
            each, the plain path it is tested against. Default True.
        pose_table (bool): Φ reads each row's pose once for all its (side, object) pairs, so that
            its first-layer products with the pose are taken once per row, and with the object
            centroids once per pair, instead of with the centred pose once per pair
            (:class:`~omm_pem.grabnet.CentredPose`); False gathers the pose for each pair, the
            plain path it is tested against. Default True.

    Shape:
        - features: (B, N+1, F), objects first, human last
        - labels: (B, N+1, L)
        - objects: (B, N, K, D), the poses x_i that Φ conditions on
        - object_mask: (B, N) bool
        - sides: (B, S) long, sides to refine, applied in order (S = 1 or 2)
        - base_pose / previous_pose / context_pose: (B, J, D); base_fingers / previous_fingers: (B, 2, F_h)
        - bps: (B, N, P), or (B', N, P) with ``bps_index``
        - bps_index: (B,) long in [0, B') or None: row b uses ``bps[bps_index[b]]``, so rows that
          share objects (the frames of one window) share one BPS and Φ's products with it
        - bps_products: (B', N, X) or None, evaluation only: :meth:`bps_products` of ``bps``
        - contact_override: (B, S) long in [0, N] (N = no contact), the "w/ GT" selection
        - output: :class:`PEMOutput`

    Example:
        >>> from omm_pem import Skeleton
        >>> skel = Skeleton.kit_mmm(fingers=False)
        >>> pem = PoseEnsembleModule(16, 4, 53, 3, 4, skel.arm_index, bps_size=8).eval()
        >>> B, N = 2, 3
        >>> out = pem(torch.randn(B, N + 1, 16), torch.zeros(B, N + 1, 4), torch.randn(B, N, 4, 3),
        ...           torch.ones(B, N, dtype=torch.bool), torch.tensor([[0, 1], [0, 1]]),
        ...           bps=torch.rand(B, N, 8))
        >>> out.pose.shape, out.beta.shape
        (torch.Size([2, 53, 3]), torch.Size([2, 2, 4]))
    """

    def __init__(
        self,
        feature_dim: int,
        label_dim: int,
        num_joints: int,
        dims: int,
        markers: int,
        arm_index: torch.Tensor,
        fingers: int = 0,
        bps_size: int = 512,
        refiner_hidden: int = 128,
        refiner_width: int = 256,
        refiner_centre: str = "xyz",
        classifier_hidden: int = 256,
        decoder: bool = True,
        decoder_hidden: int = 256,
        displacement: bool = False,
        tau: float = 1.0,
        pack_objects: bool = True,
        selected_in_eval: bool = True,
        bps_table: bool = True,
        refiner_recompute: bool = False,
        pose_table: bool = True,
        refiner_lean: bool = True,
    ) -> None:
        super().__init__()
        if tau <= 0:
            raise ValueError(f"tau: expected a positive temperature, got {tau}")
        self.feature_dim, self.label_dim = feature_dim, label_dim
        self.num_joints, self.dims, self.markers, self.fingers = num_joints, dims, markers, fingers
        self.bps_size, self.displacement, self.tau = bps_size, displacement, tau
        self.selected_in_eval, self.bps_table, self.pose_table = selected_in_eval, bps_table, pose_table
        self.classifier = ContactClassifier(feature_dim, label_dim, classifier_hidden)  # φ_c2
        self.pack_objects = pack_objects  # also the classifier's
        self.refiner = GrabNetRefiner(  # Φ
            num_joints, dims, markers, arm_index, bps_size, fingers,
            hidden=refiner_hidden, width=refiner_width, centre=refiner_centre, recompute=refiner_recompute,
            lean=refiner_lean,
        )  # fmt: skip
        self.register_buffer("arm_index", torch.as_tensor(arm_index, dtype=torch.long), persistent=False)
        out = num_joints * dims + 2 * fingers
        self.decoder = mlp(feature_dim, decoder_hidden, out) if decoder else None  # Ψ

    @property
    def pack_objects(self) -> bool:
        """Φ, and in training the contact classifier, run on the real objects only; setting it
        switches both."""
        return self.classifier.pack_objects

    @pack_objects.setter
    def pack_objects(self, on: bool) -> None:
        self.classifier.pack_objects = on

    def forward(
        self,
        features: torch.Tensor,
        labels: torch.Tensor,
        objects: torch.Tensor,
        object_mask: torch.Tensor,
        sides: torch.Tensor,
        base_pose: torch.Tensor | None = None,
        base_fingers: torch.Tensor | None = None,
        previous_pose: torch.Tensor | None = None,
        previous_fingers: torch.Tensor | None = None,
        context_pose: torch.Tensor | None = None,
        bps: torch.Tensor | None = None,
        contact_override: torch.Tensor | None = None,
        selected_only: bool | None = None,
        bps_index: torch.Tensor | None = None,
        bps_products: torch.Tensor | None = None,
    ) -> PEMOutput:
        """Decode, classify contact, refine and select; see the class docstring for shapes.

        ``selected_only`` defaults to ``not self.training and self.selected_in_eval``: Φ then runs
        for the selected object of each side only, and ``refined`` is None. ``bps_products``
        (evaluation only) is :meth:`bps_products` of ``bps``, for a caller that refines with the
        same BPS over many calls (a rollout).
        """
        self._check(features, labels, objects, object_mask, sides, base_pose, contact_override, bps, bps_index,
                    bps_products)  # fmt: skip
        if base_pose is None:
            base_pose, base_fingers = self.decode(features[:, -1], previous_pose, previous_fingers)
        context = base_pose if context_pose is None else context_pose
        logits = self.classifier(features, labels, sides, object_mask)  # (B, S, N+1)
        beta = self.select(logits, contact_override)
        if selected_only is None:
            selected_only = not self.training and self.selected_in_eval
        N = objects.shape[1]
        if selected_only:
            refined_all = None
            chosen = beta.argmax(-1)  # (B, S)
            arms = self._refine_selected(context, objects, bps, sides, chosen, bps_index, bps_products)
            arms = torch.where((chosen < N)[..., None], arms, 0.0)  # (B, S, A·D + F)
        else:
            refined_all = self.refine_all(context, objects, bps, sides, object_mask, bps_index, bps_products)
            arms = torch.einsum("bsn,bsna->bsa", beta[..., :N], refined_all)
        exact = selected_only or not self.training or contact_override is not None
        pose, fingers = base_pose, base_fingers
        for k in range(sides.shape[1]):  # eqs. 16, 17: left, then right
            pose, fingers = self._apply_side(pose, fingers, sides[:, k], arms[:, k], beta[:, k, N], exact)
        return PEMOutput(pose, fingers, base_pose, base_fingers, beta, logits, refined_all)

    def decode(
        self,
        human_feature: torch.Tensor,
        previous_pose: torch.Tensor | None = None,
        previous_fingers: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Ψ (eq. 6), or Ψ plus the previous pose in displacement mode (eq. 14)."""
        if self.decoder is None:
            raise ValueError("base_pose: this PEM has no decoder Ψ (decoder=False); pass base_pose")
        out = self.decoder(human_feature)  # (B, J·D + 2F)
        B, JD = out.shape[0], self.num_joints * self.dims
        pose = out[:, :JD].view(B, self.num_joints, self.dims)
        fingers = out[:, JD:].view(B, 2, self.fingers) if self.fingers else None
        if self.displacement:
            if previous_pose is None:
                raise ValueError("previous_pose: required when the decoder predicts displacements")
            pose = pose + previous_pose
            if fingers is not None:
                if previous_fingers is None:
                    raise ValueError("previous_fingers: required with fingers in displacement mode")
                fingers = fingers + previous_fingers
        return pose, fingers

    def bps_products(self, bps: torch.Tensor | None) -> torch.Tensor | None:
        """Φ's products with each object's BPS that stay the same over a rollout, (B', N, X), for
        :meth:`forward`'s ``bps_products``: taken once before the rollout, they spare every step the
        BPS columns of Φ's first products (:meth:`GrabNetRefiner.bps_products`).

        Args:
            bps (Tensor | None): (B', N, P), as passed to :meth:`forward`.

        Returns:
            Tensor | None: None where they cannot stand in for the BPS: training, gradients, no
            BPS, or Φ's folding off.
        """
        if bps is None:
            return None
        check_dims("bps", bps, 3, "(B, N, P)", last=self.bps_size)
        products = self.refiner.bps_products(bps.flatten(0, 1))
        return None if products is None else products.view(*bps.shape[:2], -1)

    def select(self, logits: torch.Tensor, contact_override: torch.Tensor | None = None) -> torch.Tensor:
        """β̂: straight-through Gumbel-Softmax in training, argmax in evaluation, or the override."""
        if contact_override is not None:
            return F.one_hot(contact_override, logits.shape[-1]).to(logits.dtype)
        if self.training:
            return F.gumbel_softmax(logits, tau=self.tau, hard=True, dim=-1)
        return F.one_hot(logits.argmax(-1), logits.shape[-1]).to(logits.dtype)

    def refine_all(
        self,
        context: torch.Tensor,
        objects: torch.Tensor,
        bps: torch.Tensor | None,
        sides: torch.Tensor,
        object_mask: torch.Tensor,
        bps_index: torch.Tensor | None = None,
        bps_products: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Φ for every (side, object) pair in one batched call, (B, S, N, A·D + F).

        With ``bps_table``, Φ reads the BPS as a table of (B'·N) rows, one per object, so its
        first-layer products with the BPS are taken once per object rather than once per
        (row, side) pair.
        """
        B, N = object_mask.shape
        S = sides.shape[1]
        rows = object_mask.unsqueeze(1).expand(B, S, N).reshape(-1)  # (B·S·N,)
        b_idx = torch.arange(B, device=sides.device).view(B, 1, 1).expand(B, S, N).reshape(-1)
        n_idx = torch.arange(N, device=sides.device).view(1, 1, N).expand(B, S, N).reshape(-1)
        s_val = sides.unsqueeze(2).expand(B, S, N).reshape(-1)
        pack = self.pack_objects and not torch.compiler.is_compiling()  # nonzero: a data-dependent size
        if pack:
            keep = rows.nonzero().squeeze(1)  # real objects only
            b_idx, n_idx, s_val = b_idx[keep], n_idx[keep], s_val[keep]
            weight = None
        else:
            weight = rows
        bps_rows = table_index = None
        if bps is not None:
            windows = b_idx if bps_index is None else bps_index[b_idx]
            bps_rows, table_index, bps_products = self._bps_for_rows(bps, bps_products, windows, n_idx)
        pose, pose_index = (context, b_idx) if self.pose_table else (context[b_idx], None)
        refined = self.refiner(
            pose, objects[b_idx, n_idx], bps_rows, s_val, row_weight=weight, bps_index=table_index,
            bps_products=bps_products, context_index=pose_index,
        )
        if pack:  # (the zeros only now: they need not be held while Φ runs)
            out = refined.new_zeros(B * S * N, refined.shape[-1])
            out = out.index_put_((keep,), refined)  # index_copy would keep ``refined`` for backward
        else:
            out = torch.where(rows[:, None], refined, 0.0)
        return out.view(B, S, N, -1)

    def _refine_selected(self, context, objects, bps, sides, chosen, bps_index, bps_products=None) -> torch.Tensor:
        B, S = chosen.shape
        N = objects.shape[1]
        b_idx = torch.arange(B, device=chosen.device).view(B, 1).expand(B, S).reshape(-1)
        n_idx = chosen.clamp(max=N - 1).reshape(-1)
        rows = None
        if bps is not None:
            windows = b_idx if bps_index is None else bps_index[b_idx]
            bps, rows, bps_products = self._bps_for_rows(bps, bps_products, windows, n_idx)
        pose, pose_index = (context, b_idx) if self.pose_table else (context[b_idx], None)
        refined = self.refiner(pose, objects[b_idx, n_idx], bps, sides.reshape(-1), bps_index=rows,
                               bps_products=bps_products, context_index=pose_index)  # fmt: skip
        return refined.view(B, S, -1)

    def _bps_for_rows(self, bps, bps_products, windows, n_idx):
        """Φ's BPS input for the rows (window, object): with ``bps_table`` the (B'·N, P) table and
        each row's index into it (Φ takes its products once per table row, and may keep them over
        a rollout), else the gathered (rows, P); ``bps_products`` (B', N, X) alike."""
        if self.bps_table:
            table = None if bps_products is None else bps_products.flatten(0, 1)
            return bps.flatten(0, 1), windows * bps.shape[1] + n_idx, table
        return bps[windows, n_idx], None, None if bps_products is None else bps_products[windows, n_idx]

    def _apply_side(self, pose, fingers, side, arm, no_contact, exact):
        """Write the arm of ``side`` (eq. 8): Φ's arm where in contact, the current arm otherwise."""
        B, D = pose.shape[0], self.dims
        idx = self.arm_index[side]  # (B, A)
        A = idx.shape[1]
        idx3 = idx[..., None].expand(B, A, D)
        current = torch.gather(pose, 1, idx3)  # (B, A, D)
        coords = arm[:, : A * D].view(B, A, D)
        w = no_contact.view(B, 1, 1)
        new = torch.where(w > 0.5, current, coords) if exact else coords + w * current
        pose = pose.scatter(1, idx3, new)
        if fingers is not None and self.fingers:
            fidx = side.view(B, 1, 1).expand(B, 1, self.fingers)
            cur_f = torch.gather(fingers, 1, fidx)  # (B, 1, F)
            new_f = arm[:, A * D :].view(B, 1, self.fingers)
            w = no_contact.view(B, 1, 1)
            new_f = torch.where(w > 0.5, cur_f, new_f) if exact else new_f + w * cur_f
            fingers = fingers.scatter(1, fidx, new_f)
        return pose, fingers

    def _check(self, features, labels, objects, object_mask, sides, base_pose, contact_override, bps=None,
               bps_index=None, bps_products=None):
        check_dims("features", features, 3, "(B, N+1, F)", last=self.feature_dim)
        check_dims("labels", labels, 3, "(B, N+1, L)", last=self.label_dim)
        check_dims("objects", objects, 4, "(B, N, K, D)", last=self.dims)
        check_bool_mask("object_mask", object_mask, 2, "(B, N)")
        check_long("sides", sides, 2, "(B, S)")
        B, N = object_mask.shape
        check_same("B, N+1", object_mask=(B, N + 1), features=features.shape[:2], labels=labels.shape[:2])
        check_same("B, N", object_mask=object_mask.shape, objects=objects.shape[:2])
        if objects.shape[2] != self.markers:
            raise ValueError(f"objects: expected K = {self.markers} markers, got {tuple(objects.shape)}")
        if sides.shape[0] != B:
            raise ValueError(f"sides: expected B = {B} rows, got {tuple(sides.shape)}")
        if base_pose is not None and base_pose.shape != (B, self.num_joints, self.dims):
            raise ValueError(
                f"base_pose: expected ({B}, {self.num_joints}, {self.dims}), got {tuple(base_pose.shape)}"
            )
        if bps is not None:
            check_dims("bps", bps, 3, "(B, N, P)")
            if bps_index is None and bps.shape[:2] != (B, N):
                raise ValueError(f"bps: expected ({B}, {N}, P) like object_mask, got {tuple(bps.shape)}")
            if bps.shape[1] != N:
                raise ValueError(f"bps: expected N = {N} objects like object_mask, got {tuple(bps.shape)}")
        if bps_index is not None:
            check_long("bps_index", bps_index, 1, "(B,)")
            if bps_index.shape[0] != B:
                raise ValueError(f"bps_index: expected B = {B} rows like object_mask, got {tuple(bps_index.shape)}")
            if bps is None:
                raise ValueError("bps_index: given, but bps is None")
        if bps_products is not None:
            if bps is None:
                raise ValueError("bps_products: given, but bps is None")
            check_dims("bps_products", bps_products, 3, "(B', N, X)")
            if bps_products.shape[:2] != bps.shape[:2]:
                raise ValueError(f"bps_products: expected {tuple(bps.shape[:2])} + (X,) like bps, "
                                 f"got {tuple(bps_products.shape)}")
        if contact_override is not None and contact_override.shape != sides.shape:
            raise ValueError(
                f"contact_override: expected shape {tuple(sides.shape)} like sides, got {tuple(contact_override.shape)}"
            )

