r"""The paper's training objective, returned term by term.

Razali & Demiris, AAAI 2024, section "Training":

.. math::
    \sum_{s,i,j,t} \lambda_1 \big(\|\hat{y}_\Psi^t - y^t\|_2^2 + \|\hat{x}_{\varphi,i}^t - x_i^t\|_2^2\big)
    + \lambda_2\, \mathrm{BCE}(\alpha_i^t)
    + \lambda_1\, \delta_s^t \|\hat{y}_{\Phi,s}^t - y^t\|_2^2 \circ (1 - m_s)
    + \lambda_2\, \mathrm{CE}(\beta_{s}^t)

with λ1 = 1e-2 and λ2 = 1e-1. Each term is a mean over its items (a squared error is summed over
coordinates and averaged over joints or markers, frames and windows), so the weights do not depend
on batch size or window length:

- ``human``: Ψ's pose ŷ_Ψ (all joints) and finger angles, against the truth;
- ``object``: the proposal x̂_φ of every real object;
- ``motion``: binary cross-entropy of α against "held or moving" (real objects only);
- ``refined``: Φ evaluated at the *ground-truth* contact object (teacher forcing, as the authors'
  release does), on the arm of side s and its fingers, only while that hand is in contact (δ = 1);
- ``contact``: cross-entropy of the contact logits against the true object or "no contact".

The straight-through Gumbel-Softmax is used in the forward pass; no term reads the β-mixed pose, so
the classifier learns from the cross-entropy, as in the objective above. Both stages contribute;
without the modules only ``human`` and ``object`` remain.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .data.batch import Batch
from .model.output import ForecastOutput, StageOutput

__all__ = ["ForecastLoss", "stage_loss"]

TERMS = ("human", "object", "motion", "refined", "contact")


def _masked_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    weight = weight.to(values.dtype)
    return (values * weight).sum() / weight.sum().clamp_min(1.0)


def stage_loss(
    stage: StageOutput,
    human: torch.Tensor,
    fingers: torch.Tensor | None,
    objects: torch.Tensor,
    contact: torch.Tensor,
    motion: torch.Tensor,
    object_mask: torch.Tensor,
    arm_index: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """The five unweighted terms for one stage.

    Args:
        stage (StageOutput): predictions over T frames.
        human (Tensor): y, (B, T, J, D). fingers: (B, T, 2, F) or None.
        objects (Tensor): x, (B, T, N, K, D).
        contact (Tensor): per-hand contact (B, T, 2) long in [0, N]; N = none.
        motion (Tensor): (B, T, N) bool.
        object_mask (Tensor): (B, N) bool.
        arm_index (Tensor): (2, A) arm joints per side.

    Returns:
        dict[str, Tensor]: scalar terms; ``motion``, ``refined`` and ``contact`` only with modules.
    """
    B, T, N = motion.shape
    terms = {"human": ((stage.human_base - human) ** 2).sum(-1).mean()}
    if fingers is not None and stage.fingers_base is not None:
        terms["human"] = terms["human"] + ((stage.fingers_base - fingers) ** 2).mean()
    real = object_mask[:, None, :].expand(B, T, N)  # (B, T, N)
    obj_err = ((stage.object_proposal - objects) ** 2).sum(-1).mean(-1)  # (B, T, N)
    terms["object"] = _masked_mean(obj_err, real)
    if stage.alpha_logit is not None:
        target = motion.to(stage.alpha_logit.dtype)
        bce = F.binary_cross_entropy_with_logits(stage.alpha_logit, target, reduction="none")
        terms["motion"] = _masked_mean(bce, real)
    if stage.contact_logits is not None:
        S = stage.sides.shape[1]
        side_contact = torch.gather(contact, 2, stage.sides[:, None, :].expand(B, T, S))  # (B, T, S)
        logits = stage.contact_logits  # (B, T, S, N+1)
        terms["contact"] = F.cross_entropy(logits.reshape(-1, N + 1), side_contact.reshape(-1))
        if stage.refined is not None:
            terms["refined"] = _refined_term(stage, human, fingers, side_contact, arm_index)
    return terms


def _refined_term(stage, human, fingers, side_contact, arm_index) -> torch.Tensor:
    """δ‖Φ_{s,i*} − y‖² on the arm of side s at the true contact object i*."""
    refined = stage.refined  # (B, T, S, N, A·D + F)
    B, T, S, N, _ = refined.shape
    D = human.shape[-1]
    in_contact = side_contact < N  # δ, (B, T, S)
    index = side_contact.clamp(max=N - 1)[..., None, None].expand(B, T, S, 1, refined.shape[-1])
    phi = torch.gather(refined, 3, index).squeeze(3)  # (B, T, S, A·D + F)
    joints = arm_index.to(human.device)[stage.sides]  # (B, S, A)
    A = joints.shape[-1]
    idx = joints[:, None, :, :, None].expand(B, T, S, A, D)
    target_arm = torch.gather(human[:, :, None].expand(B, T, S, *human.shape[2:]), 3, idx)  # (B, T, S, A, D)
    err = ((phi[..., : A * D].view(B, T, S, A, D) - target_arm) ** 2).sum(-1).mean(-1)  # (B, T, S)
    if fingers is not None and phi.shape[-1] > A * D:
        hand = torch.gather(fingers, 2, stage.sides[:, None, :, None].expand(B, T, S, fingers.shape[-1]))
        err = err + ((phi[..., A * D :] - hand) ** 2).mean(-1)
    return _masked_mean(err, in_contact)


class ForecastLoss(nn.Module):
    """The paper's objective over both stages, with its named terms.

    Args:
        arm_index (Tensor): (2, A) arm joints per side (``Skeleton.arm_index``).
        lambda1 (float): weight of the pose terms (human, object, refined). Default 1e-2.
        lambda2 (float): weight of the classification terms (motion, contact). Default 1e-1.

    ``forward(output, batch)`` returns a dict: ``total`` and, per stage prefix
    ``reconstruction/`` and ``forecast/``, each unweighted term.

    Example:
        >>> from omm_pem import Skeleton
        >>> loss_fn = ForecastLoss(Skeleton.kit_mmm().arm_index)
        >>> sorted(loss_fn.weights)
        ['contact', 'human', 'motion', 'object', 'refined']
    """

    def __init__(self, arm_index: torch.Tensor, lambda1: float = 1e-2, lambda2: float = 1e-1) -> None:
        super().__init__()
        self.register_buffer("arm_index", torch.as_tensor(arm_index, dtype=torch.long), persistent=False)
        self.weights = {"human": lambda1, "object": lambda1, "refined": lambda1,
                        "motion": lambda2, "contact": lambda2}

    def forward(self, output: ForecastOutput, batch: Batch) -> dict[str, torch.Tensor]:
        """All terms and their weighted sum ``total``."""
        stages = [("forecast", output.forecast, batch.future)]
        if output.reconstruction is not None:
            stages.insert(0, ("reconstruction", output.reconstruction, batch.past))
        result: dict[str, torch.Tensor] = {}
        total = batch.human.new_zeros(())
        for prefix, stage, window in stages:
            terms = stage_loss(
                stage, window("human"), window("fingers"), window("objects"), window("contact"),
                window("motion"), batch.object_mask, self.arm_index,
            )  # fmt: skip
            for name, value in terms.items():
                result[f"{prefix}/{name}"] = value
                total = total + self.weights[name] * value
        result["total"] = total
        return result
