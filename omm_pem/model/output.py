"""Outputs of the reference model (and of every adapted backbone): one ``StageOutput`` per stage."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["StageOutput", "ForecastOutput"]


@dataclass
class StageOutput:
    """Predictions of one stage over its T frames (T1 for reconstruction, T2 for forecasting).

    Attributes:
        human (Tensor): ŷ, final (refined) pose, (B, T, J, D).
        objects (Tensor): x̂, final (gated) object markers, (B, T, N, K, D); zeros on padded slots.
        human_base (Tensor): ŷ_Ψ, the pose decoder's output before refinement, (B, T, J, D).
        object_proposal (Tensor): x̂_φ, the object proposal before gating, (B, T, N, K, D).
        sides (Tensor): sides refined, in order, (B, S) long; S = 1 (reconstruction) or 2.
        fingers (Tensor | None): final finger angles, (B, T, 2, F).
        fingers_base (Tensor | None): Ψ's finger angles, (B, T, 2, F).
        alpha (Tensor | None): α, object motion probability, (B, T, N); None without the OMM.
        alpha_logit (Tensor | None): logit of α, (B, T, N).
        contact_logits (Tensor | None): c, per refined side over N objects + "no contact",
            (B, T, S, N + 1); padded objects hold -inf. None without the PEM.
        beta (Tensor | None): β, one-hot contact selection, (B, T, S, N + 1).
        refined (Tensor | None): Φ's arm for every (side, object), (B, T, S, N, A·D + F); None when
            only the selected object was refined (evaluation fast path).
    """

    human: torch.Tensor
    objects: torch.Tensor
    human_base: torch.Tensor
    object_proposal: torch.Tensor
    sides: torch.Tensor
    fingers: torch.Tensor | None = None
    fingers_base: torch.Tensor | None = None
    alpha: torch.Tensor | None = None
    alpha_logit: torch.Tensor | None = None
    contact_logits: torch.Tensor | None = None
    beta: torch.Tensor | None = None
    refined: torch.Tensor | None = None

    def contact_prediction(self) -> torch.Tensor | None:
        """Predicted contact class per refined side, (B, T, S) long in [0, N]; N = no contact."""
        if self.beta is None:
            return None
        return self.beta.argmax(dim=-1)


@dataclass
class ForecastOutput:
    """Both stages of the two-stage forecaster.

    Attributes:
        reconstruction (StageOutput | None): the bimanual past over the T1 observed frames; None
            when the model takes bimanual input (no reconstruction stage).
        forecast (StageOutput): the T2 future frames, both sides refined (S = 2, left then right).
    """

    reconstruction: StageOutput | None
    forecast: StageOutput
