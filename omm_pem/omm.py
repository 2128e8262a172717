r"""The Object Motion Module (OMM): objects that nobody moves get exactly zero motion.

Razali & Demiris, "Forecasting Bimanual Object Manipulation Sequences from Unimanual Observations",
AAAI 2024, eqs. 2–4 (reconstruction, positions) and 10–12 (forecasting, displacements).

A per-object gate chooses between a proposed pose and the previous pose:

.. math::
    \alpha_i^t = \sigma(\varphi_{c_1}([g_i^t, l_i]))                                   \quad (2, 10)

    \hat{x}_{\varphi,i}^t = \varphi_p([g_i^t, l_i])\ (+\ \hat{x}_i^{t-1})               \quad (3, 11)

    \hat{x}_i^t = \alpha_i^t \hat{x}_{\varphi,i}^t + (1 - \alpha_i^t) x_i^{t-1}          \quad (4, 12)

**The guarantee.** With a hard gate (the default outside training: α is rounded, α > ½ ↦ 1), an
object whose α rounds to 0 keeps its previous pose *bit for bit*, whatever the proposal holds, even
inf or NaN: the blend is a ``torch.where`` selection, never arithmetic. Over a rollout, a stationary
object therefore has exactly zero drift. ``tests/test_omm.py`` proves it with hypothesis over random
shapes, masks and adversarial proposals, and over a 20-step evaluation rollout.

Padded object slots (``object_mask`` False) output zeros and never influence real slots: every
operation here is per object. In training φ_c1 and φ_p run on the real objects only
(``pack_objects``), so padded slots cost no work; the outputs are those of the unpacked module
(``tests/test_omm.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ._checks import check_bool_mask, check_dims, check_same
from ._rows import rows_product

__all__ = ["ObjectMotionModule", "OMMOutput", "omm_gate", "mlp"]


def mlp(
    in_features: int,
    hidden: int,
    out_features: int,
    layers: int = 2,
    act_layer: type[nn.Module] = nn.ReLU,
) -> nn.Sequential:
    """A plain MLP: ``layers`` Linear layers with ``act_layer`` between them (1 = a Linear)."""
    if layers < 1:
        raise ValueError(f"layers: expected >= 1, got {layers}")
    sizes = [in_features] + [hidden] * (layers - 1) + [out_features]
    modules: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        modules.append(nn.Linear(a, b))
        if i < layers - 1:
            modules.append(act_layer())
    return nn.Sequential(*modules)


def _per_object(nets: list[nn.Sequential], features: torch.Tensor, labels: torch.Tensor,
                keep: torch.Tensor | None) -> list[torch.Tensor]:  # fmt: skip
    """Each of ``nets`` applied to each object's [g_i, l_i], (B, N, F), (B, N, L) -> (B, N, F'),
    computed only for the objects ``keep`` (flat indices into B·N; None: all of them), zeros
    elsewhere.

    Packed, the nets' first layers, stacked, are W_g g + W_l l + b over the real rows (one gather
    and one product for all nets), and neither the (B, N, F + L) concatenation nor the gathered
    rows are built for the backward pass (:func:`omm_pem._rows.rows_product` keeps g and l, which
    the caller holds anyway: the GRU features and the labels). ``index_put_`` puts the results
    back: its backward pass keeps only ``keep``, not the results.
    """
    if keep is None:
        x = torch.cat([features, labels], dim=-1)  # (B, N, F + L)
        return [net(x) for net in nets]
    B, N, F = features.shape
    # the nets' first layers stacked: one gather of the rows and one product for all of them
    firsts = [net[0] for net in nets]
    weight = torch.cat([first.weight for first in firsts]) if len(firsts) > 1 else firsts[0].weight
    bias = torch.cat([first.bias for first in firsts]) if len(firsts) > 1 else firsts[0].bias
    h = rows_product(features, keep, weight[:, :F], bias)  # (M, ΣH)
    if labels.shape[-1]:
        h = h + rows_product(labels, keep, weight[:, F:])
    outs = []
    for net, part in zip(nets, h.split([first.out_features for first in firsts], dim=1), strict=True):
        y = net[1:](part)  # (M, F')
        outs.append(y.new_zeros(B * N, y.shape[-1]).index_put_((keep,), y).view(B, N, -1))
    return outs


def omm_gate(
    proposal: torch.Tensor,
    previous: torch.Tensor,
    alpha: torch.Tensor,
    hard: bool,
) -> torch.Tensor:
    r"""The OMM blend of eqs. 4 and 12, soft or hard.

    Soft: :math:`\alpha\,\hat{x}_\varphi + (1 - \alpha)\,x^{t-1}`. Hard: the proposal where
    α > ½, else the previous pose *exactly* (``torch.where``; a NaN or inf proposal cannot leak).

    Args:
        proposal (Tensor): x̂_φ, absolute proposed pose, (..., K, D).
        previous (Tensor): x^{t-1}, (..., K, D).
        alpha (Tensor): α in [0, 1], (...).
        hard (bool): round α to {0, 1}.

    Returns:
        Tensor: x̂, (..., K, D).

    Shape:
        proposal, previous: (B, N, K, D); alpha: (B, N).

    Example:
        >>> prev = torch.zeros(1, 2, 4, 3); prop = torch.full((1, 2, 4, 3), float("nan"))
        >>> omm_gate(prop, prev, torch.tensor([[0.2, 0.9]]), hard=True)[0, 0].abs().sum()
        tensor(0.)
    """
    a = alpha[..., None, None]  # (B, N, 1, 1)
    if hard:
        return torch.where(a > 0.5, proposal, previous)
    return a * proposal + (1.0 - a) * previous


@dataclass
class OMMOutput:
    """Result of :class:`ObjectMotionModule`.

    Attributes:
        pose (Tensor): x̂, the gated pose, (B, N, K, D); zeros on padded slots.
        proposal (Tensor): x̂_φ, the absolute proposal (previous + displacement for velocities).
        alpha (Tensor): α, (B, N); zeros on padded slots. Hard outputs are exactly 0 or 1.
        alpha_logit (Tensor): the logit of α before the sigmoid, (B, N).
    """

    pose: torch.Tensor
    proposal: torch.Tensor
    alpha: torch.Tensor
    alpha_logit: torch.Tensor


class ObjectMotionModule(nn.Module):
    r"""Object Motion Module (eqs. 2–4, 10–12).

    Args:
        feature_dim (int): F, width of the per-object features g_i.
        label_dim (int): L, width of the object labels l_i (0 for none).
        markers (int): K, points per object.
        dims (int): D, coordinates per point.
        hidden (int): width of the hidden layer of φ_c1 and φ_p. Default 256.
        displacement (bool): forecasting mode: φ_p predicts a displacement added to the previous
            pose (eq. 11). Default False (positions, eq. 3).
        layers (int): Linear layers in φ_c1 and φ_p. Default 2.
        act_layer (type[nn.Module]): activation between layers. Default ``nn.ReLU``.
        pack_objects (bool): in training, run φ_c1 and φ_p on the real objects only (one
            ``nonzero`` per call: a host synchronisation on a GPU). Default True; in evaluation and
            inside ``torch.compile`` the shapes stay static.

    Shape:
        - features: (B, N, F)
        - labels: (B, N, L)
        - previous: (B, N, K, D), x^{t-1}
        - object_mask: (B, N) bool
        - proposal (optional): (B, N, K, D), the caller's own φ_p output (a displacement when
          ``displacement=True``), replacing the built-in head
        - output: :class:`OMMOutput`

    Example:
        >>> omm = ObjectMotionModule(feature_dim=8, label_dim=3, markers=4, dims=3).eval()
        >>> out = omm(torch.randn(2, 5, 8), torch.zeros(2, 5, 3), torch.randn(2, 5, 4, 3),
        ...           torch.ones(2, 5, dtype=torch.bool))
        >>> out.pose.shape, out.alpha.unique().tolist() in ([0.0], [1.0], [0.0, 1.0])
        (torch.Size([2, 5, 4, 3]), True)
    """

    def __init__(
        self,
        feature_dim: int,
        label_dim: int,
        markers: int,
        dims: int = 3,
        hidden: int = 256,
        displacement: bool = False,
        layers: int = 2,
        act_layer: type[nn.Module] = nn.ReLU,
        pack_objects: bool = True,
    ) -> None:
        super().__init__()
        self.feature_dim, self.label_dim = feature_dim, label_dim
        self.markers, self.dims = markers, dims
        self.displacement, self.pack_objects = displacement, pack_objects
        self.classifier = mlp(feature_dim + label_dim, hidden, 1, layers, act_layer)  # φ_c1
        self.pose_head = mlp(feature_dim + label_dim, hidden, markers * dims, layers, act_layer)  # φ_p

    def reset_parameters(self) -> None:
        """Re-initialise φ_c1 and φ_p."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                m.reset_parameters()

    def forward(
        self,
        features: torch.Tensor,
        labels: torch.Tensor,
        previous: torch.Tensor,
        object_mask: torch.Tensor,
        proposal: torch.Tensor | None = None,
        hard: bool | None = None,
        alpha_override: torch.Tensor | None = None,
    ) -> OMMOutput:
        """Gate each object between its proposal and its previous pose.

        Args:
            features (Tensor): g_i, (B, N, F).
            labels (Tensor): l_i, (B, N, L).
            previous (Tensor): x^{t-1}, (B, N, K, D).
            object_mask (Tensor): (B, N) bool.
            proposal (Tensor | None): the caller's φ_p output, (B, N, K, D); None uses the
                built-in head.
            hard (bool | None): round α; defaults to ``not self.training``.
            alpha_override (Tensor | None): (B, N) values in {0, 1} replacing α (the "w/ GT" runs).

        Returns:
            OMMOutput.
        """
        self._check(features, labels, previous, object_mask, proposal, alpha_override)
        if hard is None:
            hard = not self.training
        # the real objects only; nonzero has a data-dependent size, so not inside torch.compile
        pack = self.pack_objects and self.training and not torch.compiler.is_compiling()
        keep = object_mask.reshape(-1).nonzero().squeeze(1) if pack else None
        if proposal is None:  # φ_c1 and φ_p
            alpha_logit, proposal = _per_object([self.classifier, self.pose_head], features, labels, keep)
            proposal = proposal.unflatten(-1, (self.markers, self.dims))  # (B, N, K, D)
        else:  # φ_c1 alone
            (alpha_logit,) = _per_object([self.classifier], features, labels, keep)
        alpha_logit = alpha_logit.squeeze(-1)  # (B, N)
        if self.displacement:
            proposal = previous + proposal  # eq. 11
        alpha = torch.sigmoid(alpha_logit) if alpha_override is None else alpha_override.to(previous.dtype)
        if hard:
            alpha = (alpha > 0.5).to(previous.dtype)
        pose = omm_gate(proposal, previous, alpha, hard)
        real = object_mask[..., None, None]
        zero = torch.zeros((), dtype=pose.dtype, device=pose.device)
        return OMMOutput(
            pose=torch.where(real, pose, zero),
            proposal=torch.where(real, proposal, zero),
            alpha=torch.where(object_mask, alpha, zero),
            alpha_logit=torch.where(object_mask, alpha_logit, zero),
        )

    def _check(self, features, labels, previous, object_mask, proposal, alpha_override) -> None:
        check_dims("features", features, 3, "(B, N, F)", last=self.feature_dim)
        check_dims("labels", labels, 3, "(B, N, L)", last=self.label_dim)
        check_dims("previous", previous, 4, "(B, N, K, D)")
        if previous.shape[-2:] != (self.markers, self.dims):
            raise ValueError(
                f"previous: expected (B, N, {self.markers}, {self.dims}), got {tuple(previous.shape)}"
            )
        check_bool_mask("object_mask", object_mask, 2, "(B, N)")
        check_same(
            "B, N",
            object_mask=object_mask.shape,
            features=features.shape[:2],
            labels=labels.shape[:2],
            previous=previous.shape[:2],
        )
        if proposal is not None and proposal.shape != previous.shape:
            raise ValueError(
                f"proposal: expected shape {tuple(previous.shape)} like previous, got {tuple(proposal.shape)}"
            )
        if alpha_override is not None and alpha_override.shape != object_mask.shape:
            raise ValueError(
                f"alpha_override: expected shape {tuple(object_mask.shape)}, got {tuple(alpha_override.shape)}"
            )

    def extra_repr(self) -> str:
        mode = "displacement" if self.displacement else "position"
        return f"markers={self.markers}, dims={self.dims}, mode={mode}"
