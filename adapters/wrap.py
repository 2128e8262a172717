r"""The one-call adapter: a backbone whose object head feeds an OMM and whose human head is Ψ in a PEM.

:func:`wrap` returns an :class:`AdaptedForecaster`, an ``nn.Module`` with the reference model's
call, ``model(batch, *, past, ground_truth_labels) -> ForecastOutput``, so ``ForecastLoss``, the
evaluator and the trainer run it unchanged. Per stage (``backbones.md`` §2):

- **Reconstruction** (the T1 observed frames, positions): the OMM gates the native object head's
  absolute proposal against the observed x̄^{t−1} (eqs. 2–4); the masked arm comes from the native
  human head, every other joint from the observation ȳ, and the PEM refines the masked side
  (eqs. 5–8).
- **Forecasting** (T2 steps, displacements): the OMM adds the native displacement to the previous
  objects and gates it (eqs. 10–12); Ψ's displacement is added to the previous pose and the PEM
  refines both arms, left then right (eqs. 13–17).
  - Autoregressive backbones get the gated objects and the refined pose back at every step (eq. 9;
    in training each window is fed the true frame instead with probability ``teacher_forcing``, and
    fed-back predictions are detached, as in Martinez et al.'s sampling-based loss).
  - One-shot backbones (MTGCN) give all T2 displacements Δ^t at once. The OMM runs as a causal scan
    x̂^t = α^t (x̂^{t−1} + Δ^t) + (1 − α^t) x̂^{t−1}, so a gated object has exactly zero
    displacement at every step; the PEM refines each frame of ŷ_Ψ^t = ŷ^0 + Σ_{τ≤t} Δ^τ. Nothing
    is fed back: that is the backbone's design, not a shortcut.

Without modules (``"none"``) the native heads alone give the outputs: the published backbone.
Stochastic backbones (``samples > 1``) are evaluated as the mean of that many runs, computed after
gating and refinement; where all runs agree the mean is that value bit for bit, so an object that
every run holds still stays exactly still.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import torch
from torch import nn

from omm_pem.data.batch import Batch
from omm_pem.model.config import ForecasterConfig
from omm_pem.model.forecaster import PAST_CHOICES
from omm_pem.model.heads import HeadOutput, keep_observed, stage_omm, stage_pem
from omm_pem.model.output import ForecastOutput, StageOutput

from .base import attach_loss, check_backbone, mean_of_runs, tile_batch

__all__ = ["AdaptedForecaster", "StageModules", "wrap", "entity_labels", "MODULE_CHOICES"]

#: The ``modules`` argument of :func:`wrap` and ``build_backbone``.
MODULE_CHOICES = ("none", "omm", "pem", "omm+pem")


def rows(t: torch.Tensor | None) -> torch.Tensor | None:
    """(B, T, ...) -> (B·T, ...)."""
    return None if t is None else t.flatten(0, 1)


def tile(t: torch.Tensor | None, T: int) -> torch.Tensor | None:
    """(B, ...) -> (B·T, ...), the same value at every step."""
    return None if t is None else t.unsqueeze(1).expand(t.shape[0], T, *t.shape[1:]).flatten(0, 1)


def entity_labels(labels: torch.Tensor) -> torch.Tensor:
    """Object labels (B, N, C) -> entity labels (B, N+1, C+1), the human last with its own class."""
    B, N, C = labels.shape
    human = labels.new_zeros(B, 1, C + 1)
    human[..., C] = 1.0
    return torch.cat([torch.cat([labels, labels.new_zeros(B, N, 1)], -1), human], dim=1)


class StageModules(nn.Module):
    """The OMM and/or the PEM of one stage around a backbone's native heads.

    Args:
        config (ForecasterConfig): sizes and the modules' widths.
        feature_dim (int): F of the backbone's features (unused without modules).
        displacement (bool): forecasting: the native heads give displacements (eqs. 10–17).
        omm (bool): gate the objects (eqs. 2–4 / 10–12); else the native proposal is the output.
        pem (bool): refine the arms (eqs. 5–8 / 13–17); else Ψ's pose is the output.
    """

    def __init__(self, config: ForecasterConfig, feature_dim: int, displacement: bool, omm: bool, pem: bool):
        super().__init__()
        c = config
        self.displacement = displacement
        self.register_buffer("arm_index", torch.tensor(c.arm_index), persistent=False)
        self.omm = self.pem = None
        if omm:
            self.omm = stage_omm(c, feature_dim, displacement)
            self.omm.pose_head = None  # φ_p is the backbone's own object head (eq. 3 / 11)
        if pem:
            self.pem = stage_pem(c, feature_dim, displacement, decoder=False)

    def gate(self, features, labels, previous, mask, proposal, alpha_override=None):
        """x̂ from the native proposal (absolute, or a displacement from ``previous``): R rows."""
        if self.omm is None:
            absolute = previous + proposal if self.displacement else proposal
            absolute = torch.where(mask[..., None, None], absolute, 0.0)
            return absolute, absolute, None, None
        g = features[:, : mask.shape[1]]  # (R, N, F)
        out = self.omm(g, labels, previous, mask, proposal=proposal, alpha_override=alpha_override)
        return out.pose, out.proposal, out.alpha, out.alpha_logit

    def refine(self, features, entity_labels, objects, mask, sides, human, fingers, observed=None,
               context_pose=None, refiner_objects=None, bps=None, contact_override=None):  # fmt: skip
        """The pose for R rows: Ψ's pose ``human`` (R, J, D), refined by the PEM when there is one.

        ``observed`` = (ȳ, fingers) keeps every joint outside the masked arm ``sides[:, 0]``
        (reconstruction, eq. 8's ``y ∘ m_s``); ``refiner_objects`` are the poses Φ conditions on
        (the truth in training), by default ``objects``.

        Returns:
            tuple: pose, fingers, contact logits, β, Φ for every (side, object); None where absent.
        """
        if observed is not None:
            human, fingers = keep_observed(self.arm_index, *observed, human, fingers, sides[:, 0])
        if self.pem is None:
            return human, fingers, None, None, None
        out = self.pem(
            features, entity_labels, objects if refiner_objects is None else refiner_objects, mask, sides,
            base_pose=human, base_fingers=fingers, context_pose=context_pose, bps=bps,
            contact_override=contact_override,
        )  # fmt: skip
        return out.pose, out.fingers, out.contact_logits, out.beta, out.refined

    def decode(self, features, labels, entity_labels, mask, sides, previous, proposal, human, fingers,
               observed=None, context_pose=None, refiner_objects=None, bps=None, alpha_override=None,
               contact_override=None) -> HeadOutput:  # fmt: skip
        """One step for R rows: :meth:`gate` the objects, then :meth:`refine` Ψ's pose."""
        objects, proposal, alpha, alpha_logit = self.gate(features, labels, previous, mask, proposal, alpha_override)
        pose, hand, logits, beta, refined = self.refine(
            features, entity_labels, objects, mask, sides, human, fingers, observed, context_pose,
            refiner_objects, bps, contact_override,
        )  # fmt: skip
        return HeadOutput(pose, objects, human, proposal, hand, fingers, alpha, alpha_logit, logits, beta, refined)

    def decode_one_shot(self, features, labels, entity_labels, mask, sides, start, deltas, human, fingers,
                        refiner_objects=None, bps=None, alpha_override=None,
                        contact_override=None) -> HeadOutput:  # fmt: skip
        """All T steps of a one-shot backbone: the OMM as a causal scan, the PEM per frame.

        Shape:
            features (B, T, N+1, F) | None; start x̂^0 (B, N, K, D); deltas Δ (B, T, N, K, D);
            human ŷ_Ψ (B, T, J, D); fingers (B, T, 2, F_h) | None. Output rows are B·T.
        """
        T = deltas.shape[1]
        x, scan = start, []
        for t in range(T):  # x̂^t = α^t (x̂^{t-1} + Δ^t) + (1 - α^t) x̂^{t-1}
            g = None if features is None else features[:, t]
            override = None if alpha_override is None else alpha_override[:, t]
            x, proposal, alpha, logit = self.gate(g, labels, x, mask, deltas[:, t], override)
            scan.append((x, proposal, alpha, logit))
        stacked = (None if v[0] is None else rows(torch.stack(v, 1)) for v in zip(*scan, strict=True))
        objects, proposal, alpha, logit = stacked
        pose, hand, logits, beta, refined = self.refine(
            rows(features), tile(entity_labels, T), objects, tile(mask, T), tile(sides, T), rows(human),
            rows(fingers), refiner_objects=rows(refiner_objects), bps=tile(bps, T),
            contact_override=rows(contact_override),
        )  # fmt: skip
        return HeadOutput(pose, objects, rows(human), proposal, hand, rows(fingers), alpha, logit, logits, beta,
                          refined)  # fmt: skip


class AdaptedForecaster(nn.Module):
    """A backbone with the OMM and/or the PEM plugged into its final heads.

    Args:
        backbone (nn.Module): implements :class:`~omm_pem.adapters.Backbone`.
        config (ForecasterConfig): data sizes and the modules' widths (``head_hidden``,
            ``refiner_*``, ``bps_size``, ``tau``, and the switches of :func:`~omm_pem.model.heads.stage_pem`);
            ``use_modules`` is ignored.
        modules (str): ``"none"``, ``"omm"``, ``"pem"`` or ``"omm+pem"``.
        teacher_forcing (float | None): probability of feeding the true frame per training window
            (autoregressive backbones); None: ``backbone.teacher_forcing`` (default 1.0) when
            ``config.teacher_forcing`` is on, else 0.
        samples (int | None): runs averaged in evaluation; None: ``backbone.samples`` (default 1).

    Shape:
        input: a :class:`~omm_pem.data.Batch`; output: :class:`~omm_pem.model.ForecastOutput`.
    """

    def __init__(
        self,
        backbone: nn.Module,
        config: ForecasterConfig,
        modules: str = "omm+pem",
        *,
        teacher_forcing: float | None = None,
        samples: int | None = None,
    ) -> None:
        super().__init__()
        if modules not in MODULE_CHOICES:
            raise ValueError(f"modules: expected one of {MODULE_CHOICES}, got {modules!r}")
        use_omm, use_pem = "omm" in modules, "pem" in modules
        check_backbone(backbone, config, need_features=use_omm or use_pem)
        self.backbone, self.config, self.module_choice = backbone, config, modules
        self.reconstructs = callable(getattr(backbone, "reconstruct", None))
        width = backbone.feature_dim if use_omm or use_pem else 0
        self.rec_modules = StageModules(config, width, False, use_omm, use_pem) if self.reconstructs else None
        self.fc_modules = StageModules(config, width, True, use_omm, use_pem)
        if teacher_forcing is None:
            teacher_forcing = float(getattr(backbone, "teacher_forcing", 1.0)) if config.teacher_forcing else 0.0
        if not 0.0 <= teacher_forcing <= 1.0:
            raise ValueError(f"teacher_forcing: expected a probability in [0, 1], got {teacher_forcing}")
        samples = int(getattr(backbone, "samples", 1)) if samples is None else samples
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ValueError(f"samples: expected a positive int, got {samples!r}")
        self.teacher_forcing, self.samples = float(teacher_forcing), samples

    def forward(
        self,
        batch: Batch,
        *,
        past: str = "reconstruction",
        ground_truth_labels: bool = False,
    ) -> ForecastOutput:
        """Reconstruct the bimanual past (if the backbone can), then forecast T2 steps.

        Args:
            batch (Batch): B windows.
            past (str): ``"reconstruction"`` forecasts from the model's own reconstruction (0:2;
                from the unimanual observation when the backbone has no ``reconstruct``);
                ``"ground_truth"`` from the true bimanual past (0:2*).
            ground_truth_labels (bool): drive the OMM and the PEM with ``batch.motion`` and
                ``batch.contact`` (the "w/ GT" row).
        """
        if past not in PAST_CHOICES:
            raise ValueError(f"past: expected one of {PAST_CHOICES}, got {past!r}")
        self._check(batch)
        if self.training or self.samples == 1:
            return self._run(batch, past, ground_truth_labels)
        out = self._run(tile_batch(batch, self.samples), past, ground_truth_labels)
        rec = None if out.reconstruction is None else mean_of_runs(out.reconstruction, self.samples)
        return ForecastOutput(rec, mean_of_runs(out.forecast, self.samples))

    def num_parameters(self) -> int:
        """Trainable parameter count."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    # -- stages -----------------------------------------------------------------------------
    def _run(self, batch: Batch, past: str, labels: bool) -> ForecastOutput:
        rec, memory = self.reconstruct(batch, labels) if self.reconstructs else (None, None)
        if past == "ground_truth":
            human, fingers, objects, memory = batch.past("human"), batch.past("fingers"), batch.past("objects"), None
        elif rec is None:
            human, fingers, objects = batch.observed_human, batch.observed_fingers, batch.observed_objects
        else:
            human, fingers, objects = rec.human, rec.fingers, rec.objects
        return ForecastOutput(rec, self.forecast(batch, human, fingers, objects, memory, labels))

    def reconstruct(self, batch: Batch, ground_truth_labels: bool = False) -> tuple[StageOutput, Any]:
        """The T1 observed frames: native heads, OMM on positions, PEM on the masked side."""
        B, T = batch.batch_size, batch.observed_steps
        out = self.backbone.reconstruct(batch)
        obs_x = batch.observed_objects
        previous = torch.cat([obs_x[:, :1], obs_x[:, :-1]], dim=1)  # x̄^{t-1}
        sides = batch.side[:, None]  # (B, 1)
        contact = torch.gather(batch.past("contact"), 2, sides[:, None].expand(B, T, 1))  # (B, T1, 1)
        gt = ground_truth_labels
        head = self.rec_modules.decode(
            rows(out.features), tile(batch.object_labels, T), tile(entity_labels(batch.object_labels), T),
            tile(batch.object_mask, T), tile(sides, T), rows(previous), rows(out.objects), rows(out.human),
            rows(out.fingers), observed=(rows(batch.observed_human), rows(batch.observed_fingers)),
            context_pose=rows(batch.observed_human),
            refiner_objects=rows(batch.past("objects")) if self.training else None, bps=tile(batch.bps, T),
            alpha_override=rows(batch.past("motion")) if gt else None,
            contact_override=rows(contact) if gt else None,
        )  # fmt: skip
        return _stage(head, B, T, sides, out.auxiliary_loss if self.training else None), out.memory

    def forecast(
        self,
        batch: Batch,
        human: torch.Tensor,
        fingers: torch.Tensor | None,
        objects: torch.Tensor,
        memory: Any = None,
        ground_truth_labels: bool = False,
    ) -> StageOutput:
        """T2 steps from a bimanual past (B, T1, ...): rolled out or scanned (one-shot)."""
        B, T2 = batch.batch_size, batch.future_steps
        sides = torch.tensor([[0, 1]], device=human.device).expand(B, 2)  # left, then right
        out, state = self.backbone.start(batch, human, fingers, objects, memory=memory)
        prev = (human[:, -1], None if fingers is None else fingers[:, -1], objects[:, -1])
        gt = ground_truth_labels
        motion, contact = (batch.future("motion"), batch.future("contact")) if gt else (None, None)
        if not self.backbone.autoregressive:
            base = prev[0][:, None] + out.human.cumsum(1)  # ŷ_Ψ^t = ŷ^0 + Σ Δ^τ, (B, T2, J, D)
            base_f = None if out.fingers is None else prev[1][:, None] + out.fingers.cumsum(1)
            head = self.fc_modules.decode_one_shot(
                out.features, batch.object_labels, entity_labels(batch.object_labels), batch.object_mask,
                sides, prev[2], out.objects, base, base_f,
                refiner_objects=batch.future("objects") if self.training else None, bps=batch.bps,
                alpha_override=motion, contact_override=contact,
            )  # fmt: skip
            return _stage(head, B, T2, sides, out.auxiliary_loss if self.training else None)
        teacher = None
        if self.training and self.teacher_forcing > 0:
            teacher = torch.rand(B, device=human.device) < self.teacher_forcing  # per window
        steps: list[HeadOutput] = []
        aux = []
        for k in range(T2):
            step = self.fc_modules.decode(
                out.features, batch.object_labels, entity_labels(batch.object_labels), batch.object_mask,
                sides, prev[2], out.objects, prev[0] + out.human,
                None if out.fingers is None else prev[1] + out.fingers,
                refiner_objects=batch.future("objects")[:, k] if self.training else None, bps=batch.bps,
                alpha_override=None if motion is None else motion[:, k],
                contact_override=None if contact is None else contact[:, k],
            )  # fmt: skip
            steps.append(step)
            aux.append(out.auxiliary_loss)
            if k + 1 == T2:
                break
            prev = (step.human, step.fingers, step.objects)
            if self.training:  # fed-back predictions are detached; teacher-forced windows get the truth
                future = (batch.future(name) for name in ("human", "fingers", "objects"))
                truth = [None if v is None else v[:, k] for v in future]
                prev = tuple(_feed(p, t, teacher) for p, t in zip(prev, truth, strict=True))
            out, state = self.backbone.step(state, *prev)
        losses = [a for a in aux if a is not None]
        total = torch.stack(losses).sum() if losses and self.training else None
        return _stage(steps, B, T2, sides, total)

    def _check(self, batch: Batch) -> None:
        c = self.config
        J, D = batch.human.shape[-2:]
        N, K = batch.objects.shape[2:4]
        expected = {"num_joints": (J, c.num_joints), "dims": (D, c.dims), "num_objects": (N, c.num_objects),
                    "markers": (K, c.markers), "num_classes": (batch.object_labels.shape[-1], c.num_classes),
                    "observed": (batch.observed_steps, c.observed), "future": (batch.future_steps, c.future),
                    "fingers": (0 if batch.fingers is None else batch.fingers.shape[-1], c.fingers)}  # fmt: skip
        if self.fc_modules.pem is not None:
            expected["bps_size"] = (0 if batch.bps is None else batch.bps.shape[-1], c.bps_size)
        for name, (got, want) in expected.items():
            if got != want:
                raise ValueError(f"batch: {name} is {got} but the model was built for {want}")


def wrap(
    backbone: nn.Module,
    modules: str,
    config: ForecasterConfig,
    *,
    teacher_forcing: float | None = None,
    samples: int | None = None,
) -> AdaptedForecaster:
    """Plug the OMM and/or the PEM into a backbone in one call (see :class:`AdaptedForecaster`).

    The backbone is checked at once, on a probe batch of ``config``'s sizes: a missing member, a
    missing output or mismatched entity counts raise :class:`~omm_pem.adapters.BackboneError`.

    Example:
        >>> from omm_pem.adapters import CAHMP
        >>> cfg = ForecasterConfig(num_objects=3, bps_size=0, observed=2, future=3, hidden=16,
        ...                        head_hidden=8, refiner_hidden=8, refiner_width=8)
        >>> model = wrap(CAHMP(cfg, features=True), "omm+pem", cfg)
        >>> model.module_choice, model.backbone.autoregressive
        ('omm+pem', True)
    """
    return AdaptedForecaster(backbone, config, modules, teacher_forcing=teacher_forcing, samples=samples)


# -- helpers -------------------------------------------------------------------------------------
def _feed(prediction: torch.Tensor | None, truth: torch.Tensor | None, teacher: torch.Tensor | None):
    """The frame fed back in training: the truth for teacher-forced windows, else the detached prediction."""
    if prediction is None:
        return None
    if teacher is None:
        return prediction.detach()
    return torch.where(teacher.view(-1, *([1] * (truth.dim() - 1))), truth, prediction.detach())


def _stage(parts: HeadOutput | list[HeadOutput], B: int, T: int, sides: torch.Tensor,
           auxiliary: torch.Tensor | None) -> StageOutput:  # fmt: skip
    """Per-row (B·T, ...) or per-step [(B, ...)] head outputs as one (B, T, ...) StageOutput."""
    values = {}
    for f in fields(HeadOutput):
        if isinstance(parts, list):
            items = [getattr(p, f.name) for p in parts]
            values[f.name] = None if items[0] is None else torch.stack(items, dim=1)
        else:
            value = getattr(parts, f.name)
            values[f.name] = None if value is None else value.reshape(B, T, *value.shape[1:])
    if auxiliary is not None and auxiliary.requires_grad:
        values["human_base"] = attach_loss(values["human_base"], auxiliary)
    return StageOutput(sides=sides, **values)
