r"""``BimanualForecaster``: the paper's two-stage reconstruct-then-forecast network (Fig. 2).

Razali & Demiris, AAAI 2024. Stage 1 (reconstruction, eqs. 1–8) encodes the unimanual window with
F_enc, gates the objects with an OMM (positions) and restores the masked arm with a PEM (one side).
Stage 2 (forecasting, eqs. 9–17, its own weights) encodes the bimanual past — the reconstruction,
or the ground truth for the 0:2* column — with F_dec and rolls out T2 steps: an OMM on object
displacements, Ψ on pose displacements, and a PEM refining both arms, left then right; the outputs
are fed back (eq. 9).

Training uses teacher forcing: the forecasting stage sees the true previous frame, so all T2 steps
are decoded in one batched call (the GRU runs once over T1 + T2 − 1 frames). Evaluation rolls out
autoregressively from the model's own predictions.

Switches: ``use_modules=False`` (plain MLP heads, the "w/o OMM + PEM" ablation),
``ground_truth_labels=True`` in :meth:`forward` ("w/ GT": α and β from the labels),
``past="ground_truth"`` (0:2*), and ``bimanual_input=True`` (no reconstruction stage).
"""

from __future__ import annotations

import torch
from torch import nn

from ..data.batch import Batch
from ..graph_gru import GraphGRU
from .config import ForecasterConfig
from .heads import HeadOutput, StageHeads
from .output import ForecastOutput, StageOutput

__all__ = ["BimanualForecaster"]

PAST_CHOICES = ("reconstruction", "ground_truth")


class NodeEncoder(nn.Module):
    """φ: one Linear per entity type, v_j = φ([x_j, l_j]) or φ([y, fingers]) (eq. 1)."""

    def __init__(self, config: ForecasterConfig) -> None:
        super().__init__()
        c = config
        self.objects = nn.Linear(c.markers * c.dims + c.num_classes, c.node_dim)
        self.human = nn.Linear(c.num_joints * c.dims + 2 * c.fingers, c.node_dim)

    def forward(self, human, fingers, objects, labels) -> torch.Tensor:
        """(B, T, J, D), (B, T, 2, F) | None, (B, T, N, K, D), (B, N, C) -> (B, T, N+1, E)."""
        B, T, N = objects.shape[:3]
        lab = labels.unsqueeze(1).expand(B, T, N, labels.shape[-1])
        v_obj = self.objects(torch.cat([objects.flatten(-2), lab], -1))  # (B, T, N, E)
        h = human.flatten(-2) if fingers is None else torch.cat([human.flatten(-2), fingers.flatten(-2)], -1)
        return torch.cat([v_obj, self.human(h).unsqueeze(2)], dim=2)


def _rows(t: torch.Tensor | None) -> torch.Tensor | None:
    """(B, T, ...) -> (B·T, ...)."""
    return None if t is None else t.flatten(0, 1)


def _repeat(t: torch.Tensor | None, T: int) -> torch.Tensor | None:
    """(B, ...) -> (B·T, ...), the same value at every step."""
    return None if t is None else t.unsqueeze(1).expand(t.shape[0], T, *t.shape[1:]).flatten(0, 1)


def _window_of_rows(B: int, T: int, device: torch.device) -> torch.Tensor:
    """(B·T,) long: the window b of each row b·T + t, so that rows share their window's BPS."""
    return torch.arange(B, device=device).repeat_interleave(T)


def _stage_output(rows: list[HeadOutput] | HeadOutput, B: int, T: int, sides: torch.Tensor) -> StageOutput:
    """Assemble per-row head outputs into (B, T, ...) tensors."""
    names = ("human", "objects", "human_base", "object_proposal", "fingers", "fingers_base", "alpha",
             "alpha_logit", "contact_logits", "beta", "refined")
    values = {}
    for name in names:
        if isinstance(rows, list):
            parts = [getattr(r, name) for r in rows]
            values[name] = None if parts[0] is None else torch.stack(parts, dim=1)
        else:
            value = getattr(rows, name)
            values[name] = None if value is None else value.view(B, T, *value.shape[1:])
    return StageOutput(sides=sides, **values)


class BimanualForecaster(nn.Module):
    """The reference model: reconstruction (F_enc, OMM, PEM) then forecasting (F_dec, OMM, Ψ, PEM).

    Args:
        config (ForecasterConfig): sizes and switches; ``ForecasterConfig()`` is KIT MoCap.

    Shape:
        input: a :class:`~omm_pem.data.Batch`; output: :class:`~omm_pem.model.ForecastOutput` with
        reconstruction (B, T1, ...) and forecast (B, T2, ...).

    Example:
        >>> cfg = ForecasterConfig(num_joints=53, fingers=0, num_objects=3, bps_size=0,
        ...                        observed=2, future=3, node_dim=8, hidden=8, head_hidden=8,
        ...                        refiner_hidden=8, refiner_width=8)
        >>> model = BimanualForecaster(cfg)
        >>> sum(p.numel() for p in model.parameters()) > 0
        True
    """

    def __init__(self, config: ForecasterConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or ForecasterConfig()
        if not c.bimanual_input:
            self.rec_encoder = NodeEncoder(c)
            self.rec_gru = GraphGRU(c.node_dim, c.hidden, message=c.message, recompute=c.recompute_gru,
                                    lean=c.lean_gru)  # F_enc
            self.rec_heads = StageHeads(c, displacement=False)
        self.fc_encoder = NodeEncoder(c)
        self.fc_gru = GraphGRU(c.node_dim, c.hidden, message=c.message, recompute=c.recompute_gru,
                               lean=c.lean_gru)  # F_dec
        self.fc_heads = StageHeads(c, displacement=True)

    # -- public -----------------------------------------------------------------------------
    def forward(
        self,
        batch: Batch,
        *,
        past: str = "reconstruction",
        ground_truth_labels: bool = False,
    ) -> ForecastOutput:
        """Reconstruct the bimanual past, then forecast T2 steps.

        Args:
            batch (Batch): B windows.
            past (str): ``"reconstruction"`` forecasts from the model's own reconstruction (0:2);
                ``"ground_truth"`` from the true bimanual past (0:2*).
            ground_truth_labels (bool): drive the OMM and PEM with ``batch.motion`` and
                ``batch.contact`` (the "w/ GT" row).
        """
        self._check(batch, past)
        rec = None if self.config.bimanual_input else self.reconstruct(batch, ground_truth_labels)
        if rec is None or past == "ground_truth":
            human, fingers, objects = batch.past("human"), batch.past("fingers"), batch.past("objects")
        else:
            human, fingers, objects = rec.human, rec.fingers, rec.objects
        return ForecastOutput(rec, self.forecast(batch, human, fingers, objects, ground_truth_labels))

    def reconstruct(self, batch: Batch, ground_truth_labels: bool = False) -> StageOutput:
        """Stage 1 over the T1 observed frames: ȳ, x̄ -> bimanual y, x (eqs. 1–8)."""
        B, T = batch.batch_size, batch.observed_steps
        labels, entity_labels, mask = self._labels(batch)
        obs_x = batch.observed_objects
        v = self.rec_encoder(batch.observed_human, batch.observed_fingers, obs_x, labels)
        g, _ = self.rec_gru.encode(v, self._node_mask(mask))  # (B, T1, N+1, H)
        del v
        features = _rows(g)  # a view where the GRU packs the real nodes, else a copy that g need not outlive
        del g
        previous = torch.cat([obs_x[:, :1], obs_x[:, :-1]], dim=1)  # x̄^{t-1}, the first frame for t = -T1
        sides = batch.side[:, None]  # (B, 1): the masked side
        contact = torch.gather(batch.past("contact"), 2, sides[:, None].expand(B, T, 1))  # (B, T1, 1)
        out = self.rec_heads(
            features, _repeat(labels, T), _repeat(entity_labels, T), _repeat(mask, T),
            _repeat(sides, T), _rows(previous), context_pose=_rows(batch.observed_human),
            refiner_objects=_rows(batch.past("objects")) if self.training else None,
            bps=batch.bps, bps_index=_window_of_rows(B, T, obs_x.device),
            alpha_override=_rows(batch.past("motion")) if ground_truth_labels else None,
            contact_override=_rows(contact) if ground_truth_labels else None,
            observed_pose=_rows(batch.observed_human), observed_fingers=_rows(batch.observed_fingers),
        )  # fmt: skip
        return _stage_output(out, B, T, sides)

    def forecast(
        self,
        batch: Batch,
        human: torch.Tensor,
        fingers: torch.Tensor | None,
        objects: torch.Tensor,
        ground_truth_labels: bool = False,
        teacher_forcing: bool | None = None,
        batched: bool = True,
    ) -> StageOutput:
        """Stage 2: encode the bimanual past (B, T1, ...) and roll out T2 steps (eqs. 9–17).

        Args:
            teacher_forcing (bool | None): feed the true previous frame (and let Φ see the true
                objects) instead of the predictions; defaults to ``training and
                config.teacher_forcing``.
            batched (bool): with teacher forcing, decode all steps in one call (True) or step by
                step (False, the reference the batched path is tested against).
        """
        B, T1, T2 = batch.batch_size, batch.observed_steps, batch.future_steps
        labels, entity_labels, mask = self._labels(batch)
        node_mask = self._node_mask(mask)
        sides = torch.tensor([[0, 1]], device=human.device).expand(B, 2)  # left, then right
        fut_h, fut_f, fut_x = batch.future("human"), batch.future("fingers"), batch.future("objects")
        motion = batch.future("motion") if ground_truth_labels else None
        contact = batch.future("contact") if ground_truth_labels else None
        if teacher_forcing is None:
            teacher_forcing = self.training and self.config.teacher_forcing
        if teacher_forcing and batched:
            cat = lambda a, b: None if a is None else torch.cat([a, b[:, :-1]], dim=1)  # noqa: E731
            v = self.fc_encoder(cat(human, fut_h), cat(fingers, fut_f), cat(objects, fut_x), labels)
            # g of the decoded steps only, (B, T2, N+1, H); dropping the node features before the
            # heads run lowers a training step's peak (16 MB at batch 128)
            g, _ = self.fc_gru.encode(v, node_mask, outputs_from=T1 - 1)
            del v
            features = _rows(g)
            del g
            prev = lambda a, b: None if a is None else torch.cat([a[:, -1:], b[:, :-1]], dim=1)  # noqa: E731
            out = self.fc_heads(
                features, _repeat(labels, T2), _repeat(entity_labels, T2),
                _repeat(mask, T2), _repeat(sides, T2), _rows(prev(objects, fut_x)),
                previous_pose=_rows(prev(human, fut_h)), previous_fingers=_rows(prev(fingers, fut_f)),
                refiner_objects=_rows(fut_x), bps=batch.bps, bps_index=_window_of_rows(B, T2, human.device),
                alpha_override=_rows(motion), contact_override=_rows(contact),
            )  # fmt: skip
            return _stage_output(out, B, T2, sides)
        h = self.encode_past(human, fingers, objects, labels, node_mask)
        rows = self.fc_gru.packed_rows(node_mask)  # the real nodes once, not per step
        products = self.fc_heads.bps_products(batch.bps)  # Φ's products with the BPS, once (evaluation)
        previous = (human[:, -1], None if fingers is None else fingers[:, -1], objects[:, -1])
        steps: list[HeadOutput] = []
        for k in range(T2):
            last = k + 1 == T2
            out, h_next = self.rollout_step(
                h, previous, labels, entity_labels, mask, node_mask, rows, sides, batch.bps,
                alpha_override=None if motion is None else motion[:, k],
                contact_override=None if contact is None else contact[:, k],
                refiner_objects=fut_x[:, k] if teacher_forcing or self.training else None,
                advance=not (teacher_forcing or last), bps_products=products,
            )  # fmt: skip
            steps.append(out)
            if teacher_forcing:
                previous = (fut_h[:, k], None if fut_f is None else fut_f[:, k], fut_x[:, k])
                if not last:
                    h = self.advance(h, previous, labels, node_mask, rows)
            else:
                previous, h = (out.human, out.fingers, out.objects), h_next
        return _stage_output(steps, B, T2, sides)

    def encode_past(
        self,
        human: torch.Tensor,
        fingers: torch.Tensor | None,
        objects: torch.Tensor,
        labels: torch.Tensor,
        node_mask: torch.Tensor,
    ) -> torch.Tensor:
        """F_dec over the bimanual past (B, T1, ...): its last state (B, N+1, H), where the rollout starts."""
        v = self.fc_encoder(human, fingers, objects, labels)
        return self.fc_gru.encode(v, node_mask, outputs_from=v.shape[1] - 1)[1]  # the last state alone

    def rollout_step(
        self,
        h: torch.Tensor,
        previous: tuple[torch.Tensor, torch.Tensor | None, torch.Tensor],
        labels: torch.Tensor,
        entity_labels: torch.Tensor,
        mask: torch.Tensor,
        node_mask: torch.Tensor,
        rows: torch.Tensor | None,
        sides: torch.Tensor,
        bps: torch.Tensor | None,
        alpha_override: torch.Tensor | None = None,
        contact_override: torch.Tensor | None = None,
        refiner_objects: torch.Tensor | None = None,
        advance: bool = True,
        bps_products: torch.Tensor | None = None,
    ) -> tuple[HeadOutput, torch.Tensor]:
        """One step of the forecast rollout (eqs. 9–17): decode a frame from F_dec's state and the
        previous frame, then, with ``advance``, feed the decoded frame back (eq. 9).

        Args:
            h (Tensor): F_dec's state, (B, N+1, H).
            previous (tuple): ŷ^{t-1} (B, J, D), its fingers (B, 2, F) or None, x̂^{t-1} (B, N, K, D).
            labels (Tensor): (B, N, C) object labels, as :meth:`forecast` builds them.
            entity_labels (Tensor): (B, N+1, C+1) entity labels, the human last.
            mask (Tensor): (B, N) bool, the real objects.
            node_mask (Tensor): (B, N+1) bool, the real nodes (the human always).
            rows (Tensor | None): ``GraphGRU.packed_rows(node_mask)``, or None to run every slot.
            sides (Tensor): (B, 2) long, the sides the PEM refines in order.
            bps (Tensor | None): (B, N, P).
            alpha_override (Tensor | None): as for the stage heads (the "w/ GT" motion labels).
            contact_override (Tensor | None): as for the stage heads (the "w/ GT" contacts).
            refiner_objects (Tensor | None): as for the stage heads (the objects Φ conditions on).
            advance (bool): also compute the next state; False returns ``h`` itself.
            bps_products (Tensor | None): ``fc_heads.bps_products(bps)``, the same at every step
                (evaluation): Φ then takes its BPS columns' products from it instead of the BPS.

        Returns:
            tuple[HeadOutput, Tensor]: the decoded frame and the next state (B, N+1, H).
        """
        prev_h, prev_f, prev_x = previous
        out = self.fc_heads(
            h, labels, entity_labels, mask, sides, prev_x, previous_pose=prev_h, previous_fingers=prev_f,
            refiner_objects=refiner_objects, bps=bps, alpha_override=alpha_override,
            contact_override=contact_override, bps_products=bps_products,
        )  # fmt: skip
        if advance:
            h = self.advance(h, (out.human, out.fingers, out.objects), labels, node_mask, rows)
        return out, h

    def advance(
        self,
        h: torch.Tensor,
        frame: tuple[torch.Tensor, torch.Tensor | None, torch.Tensor],
        labels: torch.Tensor,
        node_mask: torch.Tensor,
        rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """F_dec's next state (B, N+1, H) from one frame: pose (B, J, D), fingers (B, 2, F) or
        None, objects (B, N, K, D)."""
        pose, fingers, objects = frame
        v = self.fc_encoder(pose[:, None], None if fingers is None else fingers[:, None], objects[:, None], labels)
        return self.fc_gru.step(v[:, 0], node_mask, h, rows)

    def num_parameters(self) -> int:
        """Trainable parameter count."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    # -- helpers ----------------------------------------------------------------------------
    def _labels(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Object labels (B, N, C), entity labels (B, N+1, C+1) with the human's own class, mask."""
        labels, mask = batch.object_labels, batch.object_mask
        B, N, C = labels.shape
        human = labels.new_zeros(B, 1, C + 1)
        human[..., C] = 1.0
        entity = torch.cat([torch.cat([labels, labels.new_zeros(B, N, 1)], -1), human], dim=1)
        return labels, entity, mask

    @staticmethod
    def _node_mask(object_mask: torch.Tensor) -> torch.Tensor:
        return torch.cat([object_mask, object_mask.new_ones(object_mask.shape[0], 1)], dim=1)

    def _check(self, batch: Batch, past: str = "reconstruction") -> None:
        """The arguments of :meth:`forward`: ``past`` one of :data:`PAST_CHOICES`, and a batch of the
        sizes the model was built for."""
        if past not in PAST_CHOICES:
            raise ValueError(f"past: expected one of {PAST_CHOICES}, got {past!r}")
        c = self.config
        J, D = batch.human.shape[-2:]
        N, K = batch.objects.shape[2:4]
        expected = {"num_joints": (J, c.num_joints), "dims": (D, c.dims), "num_objects": (N, c.num_objects),
                    "markers": (K, c.markers), "num_classes": (batch.object_labels.shape[-1], c.num_classes),
                    "observed": (batch.observed_steps, c.observed), "future": (batch.future_steps, c.future)}
        for name, (got, want) in expected.items():
            if got != want:
                raise ValueError(f"batch: {name} is {got} but the model was built for {want}")
        F = 0 if batch.fingers is None else batch.fingers.shape[-1]
        if F != c.fingers:
            raise ValueError(f"batch: fingers has {F} angles per hand but the model expects {c.fingers}")
        P = 0 if batch.bps is None else batch.bps.shape[-1]
        if c.use_modules and P != c.bps_size:
            raise ValueError(f"batch: bps has {P} points but the model expects bps_size = {c.bps_size}")
