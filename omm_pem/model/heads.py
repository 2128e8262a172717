"""The decoding heads of one stage: OMM + PEM, or the plain MLP heads of the ablation.

Both variants read the graph GRU features of one step for a batch of rows (a row is a sample at a
time step) and return the same fields, so a stage does not care which one it holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..omm import ObjectMotionModule, mlp
from ..pem import PoseEnsembleModule
from .config import ForecasterConfig

__all__ = ["StageHeads", "HeadOutput", "keep_observed", "stage_omm", "stage_pem"]


def stage_omm(c: ForecasterConfig, feature_dim: int, displacement: bool) -> ObjectMotionModule:
    """The OMM of one stage with the config's sizes and switches (the reference model's heads and
    the backbone adapters build theirs here)."""
    return ObjectMotionModule(feature_dim, c.num_classes, c.markers, c.dims, c.head_hidden,
                              displacement=displacement, pack_objects=c.pack_objects)  # fmt: skip


def stage_pem(c: ForecasterConfig, feature_dim: int, displacement: bool, decoder: bool = True) -> PoseEnsembleModule:
    """The PEM of one stage with the config's sizes and switches; ``decoder=False`` leaves Ψ to
    the caller (a backbone's own human head)."""
    return PoseEnsembleModule(
        feature_dim, c.num_classes + 1, c.num_joints, c.dims, c.markers, torch.tensor(c.arm_index),
        fingers=c.fingers, bps_size=c.bps_size, refiner_hidden=c.refiner_hidden,
        refiner_width=c.refiner_width, refiner_centre=c.refiner_centre, classifier_hidden=c.head_hidden,
        decoder=decoder, decoder_hidden=c.head_hidden, displacement=displacement, tau=c.tau,
        pack_objects=c.pack_objects, bps_table=c.bps_table, pose_table=c.pose_table,
        refiner_recompute=c.recompute_refiner, refiner_lean=c.lean_refiner,
    )  # fmt: skip


@dataclass
class HeadOutput:
    """Per-row predictions; R rows. Fields as in :class:`~omm_pem.model.StageOutput` without T."""

    human: torch.Tensor  # (R, J, D)
    objects: torch.Tensor  # (R, N, K, D)
    human_base: torch.Tensor  # (R, J, D)
    object_proposal: torch.Tensor  # (R, N, K, D)
    fingers: torch.Tensor | None = None  # (R, 2, F)
    fingers_base: torch.Tensor | None = None
    alpha: torch.Tensor | None = None  # (R, N)
    alpha_logit: torch.Tensor | None = None
    contact_logits: torch.Tensor | None = None  # (R, S, N+1)
    beta: torch.Tensor | None = None
    refined: torch.Tensor | None = None  # (R, S, N, A·D + F)


class StageHeads(nn.Module):
    """OMM and PEM around the stage's decoders, or plain heads when ``use_modules`` is False.

    Args:
        config (ForecasterConfig): sizes and widths.
        displacement (bool): forecasting (eqs. 10–17, displacements) rather than reconstruction
            (eqs. 2–8, positions).
    """

    def __init__(self, config: ForecasterConfig, displacement: bool) -> None:
        super().__init__()
        c = config
        self.config, self.displacement = c, displacement
        self.use_modules = c.use_modules
        self.register_buffer("arm_index", torch.tensor(c.arm_index), persistent=False)
        if c.use_modules:
            self.omm = stage_omm(c, c.hidden, displacement)
            self.pem = stage_pem(c, c.hidden, displacement)
        else:
            self.object_head = mlp(c.hidden + c.num_classes, c.head_hidden, c.markers * c.dims)
            self.human_head = mlp(c.hidden, c.head_hidden, c.num_joints * c.dims + 2 * c.fingers)

    def forward(
        self,
        g: torch.Tensor,
        object_labels: torch.Tensor,
        entity_labels: torch.Tensor,
        object_mask: torch.Tensor,
        sides: torch.Tensor,
        previous_objects: torch.Tensor,
        previous_pose: torch.Tensor | None = None,
        previous_fingers: torch.Tensor | None = None,
        context_pose: torch.Tensor | None = None,
        refiner_objects: torch.Tensor | None = None,
        bps: torch.Tensor | None = None,
        bps_index: torch.Tensor | None = None,
        alpha_override: torch.Tensor | None = None,
        contact_override: torch.Tensor | None = None,
        observed_pose: torch.Tensor | None = None,
        observed_fingers: torch.Tensor | None = None,
        bps_products: torch.Tensor | None = None,
    ) -> HeadOutput:
        """Decode one step for R rows.

        Args:
            g (Tensor): graph GRU features, (R, N+1, H).
            object_labels (Tensor): (R, N, C). entity_labels: (R, N+1, C+1), the human last.
            object_mask (Tensor): (R, N) bool.
            sides (Tensor): (R, S) long, sides the PEM refines in order.
            previous_objects (Tensor): x^{t-1}, (R, N, K, D).
            previous_pose, previous_fingers (Tensor | None): ŷ^{t-1} for displacements.
            context_pose (Tensor | None): the pose Φ sees (arms removed inside Φ); None: ŷ_Ψ.
            refiner_objects (Tensor | None): object poses Φ conditions on; None: the gated ones.
            bps (Tensor | None): (R, N, P), or (B, N, P) with ``bps_index`` (R,), the window of
                each row (see :class:`~omm_pem.pem.PoseEnsembleModule`).
            alpha_override, contact_override: ground-truth labels for the "w/ GT" runs.
            observed_pose, observed_fingers (Tensor | None): reconstruction only: ȳ, whose joints
                outside the masked arm ``sides[:, 0]`` are kept (eq. 8's ``y ∘ m_s``); Ψ supplies
                that arm only.
            bps_products (Tensor | None): :meth:`bps_products` of ``bps``, taken once for a rollout.
        """
        c = self.config
        N = object_mask.shape[1]
        # split, not sliced: the backward pass joins both gradients in one cat instead of padding
        # each with zeros to g's shape and adding them
        g_obj, g_h = g.split([N, 1], dim=1)
        g_h = g_h.squeeze(1)
        if not self.use_modules:
            delta = self.object_head(torch.cat([g_obj, object_labels], -1)).unflatten(-1, (c.markers, c.dims))
            proposal = previous_objects + delta if self.displacement else delta
            proposal = torch.where(object_mask[..., None, None], proposal, 0.0)
            out = self.human_head(g_h)
            JD = c.num_joints * c.dims
            pose = out[:, :JD].unflatten(-1, (c.num_joints, c.dims))
            fingers = out[:, JD:].unflatten(-1, (2, c.fingers)) if c.fingers else None
            if self.displacement:
                pose = pose + previous_pose
                fingers = None if fingers is None else fingers + previous_fingers
            human, hand = pose, fingers
            if observed_pose is not None:
                human, hand = keep_observed(self.arm_index, observed_pose, observed_fingers, pose, fingers, sides[:, 0])
            return HeadOutput(human, proposal, pose, proposal, hand, fingers)
        omm = self.omm(g_obj, object_labels, previous_objects, object_mask, alpha_override=alpha_override)
        psi, psi_fingers = self.pem.decode(g_h, previous_pose, previous_fingers)  # ŷ_Ψ, eq. 6 / 14
        base, base_fingers = psi, psi_fingers
        if observed_pose is not None:
            base, base_fingers = keep_observed(
                self.arm_index, observed_pose, observed_fingers, psi, psi_fingers, sides[:, 0]
            )
        pem = self.pem(
            g, entity_labels, omm.pose if refiner_objects is None else refiner_objects, object_mask,
            sides, base_pose=base, base_fingers=base_fingers, context_pose=context_pose, bps=bps,
            contact_override=contact_override, bps_index=bps_index, bps_products=bps_products,
        )  # fmt: skip
        return HeadOutput(
            human=pem.pose, objects=omm.pose, human_base=psi,
            object_proposal=omm.proposal, fingers=pem.fingers, fingers_base=psi_fingers,
            alpha=omm.alpha, alpha_logit=omm.alpha_logit, contact_logits=pem.contact_logits,
            beta=pem.beta, refined=pem.refined,
        )  # fmt: skip

    def bps_products(self, bps: torch.Tensor | None) -> torch.Tensor | None:
        """The PEM's products with each object's BPS that a rollout reuses at every step
        (:meth:`PoseEnsembleModule.bps_products`); None for the plain heads, in training or
        without a BPS."""
        return self.pem.bps_products(bps) if self.use_modules else None


def keep_observed(
    arm_index: torch.Tensor,
    observed: torch.Tensor,
    observed_fingers: torch.Tensor | None,
    psi: torch.Tensor,
    psi_fingers: torch.Tensor | None,
    side: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The base of eq. 8: ȳ outside the arm of ``side``, Ψ on that arm (and that hand's fingers).

    Args:
        arm_index (Tensor): (2, A) arm joints per side.
        observed (Tensor): ȳ, (R, J, D). observed_fingers: (R, 2, F) or None.
        psi (Tensor): Ψ's pose, (R, J, D). psi_fingers: (R, 2, F) or None.
        side (Tensor): (R,) long, the masked side.

    Shape:
        returns the pose (R, J, D) and the fingers (R, 2, F) or None.
    """
    R, D = observed.shape[0], observed.shape[-1]
    idx = arm_index[side][..., None].expand(R, -1, D)  # (R, A, D)
    pose = observed.scatter(1, idx, torch.gather(psi, 1, idx))
    fingers = None
    if psi_fingers is not None:
        fidx = side.view(R, 1, 1).expand(R, 1, psi_fingers.shape[-1])
        fingers = observed_fingers.scatter(1, fidx, torch.gather(psi_fingers, 1, fidx))
    return pose, fingers
