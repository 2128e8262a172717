"""The paper's objective: named terms, zero at the truth, Φ supervised during contact only."""

from __future__ import annotations

import dataclasses

import torch

from omm_pem import BimanualForecaster, ForecasterConfig, ForecastLoss, Skeleton
from omm_pem.data.random_batch import random_batch

ARMS = Skeleton.kit_mmm().arm_index


def setup(seed=0):
    cfg = ForecasterConfig(num_objects=3, bps_size=4, observed=2, future=3, node_dim=8, hidden=8,
                           head_hidden=8, refiner_hidden=8, refiner_width=8)
    batch = random_batch(2, num_objects=3, bps_size=4, observed=2, future=3, seed=seed)
    torch.manual_seed(seed)
    out = BimanualForecaster(cfg).train()(batch)
    return batch, out


def perfect(stage, batch, window):
    """A stage output whose every prediction equals the truth."""
    B, T, S, N = *stage.beta.shape[:3], batch.num_objects
    human, objects, fingers = window("human"), window("objects"), window("fingers")
    side_contact = torch.gather(window("contact"), 2, stage.sides[:, None].expand(B, T, S))
    logits = torch.where(torch.nn.functional.one_hot(side_contact, N + 1).bool(), 50.0, -50.0)
    A = ARMS.shape[1]
    arm = torch.stack([human[b][:, ARMS[stage.sides[b]]] for b in range(B)])  # (B, T, S, A, 3)
    finger = torch.stack([fingers[b][:, stage.sides[b]] for b in range(B)])  # (B, T, S, F)
    refined = torch.cat([arm.reshape(B, T, S, A * 3), finger], -1)[:, :, :, None].expand(B, T, S, N, -1)
    return dataclasses.replace(
        stage, human_base=human, object_proposal=objects, fingers_base=fingers,
        alpha_logit=torch.where(window("motion"), 50.0, -50.0), contact_logits=logits, refined=refined,
    )


def test_terms_are_named_and_weighted():
    batch, out = setup()
    terms = ForecastLoss(ARMS)(out, batch)
    for stage in ("reconstruction", "forecast"):
        for name in ("human", "object", "motion", "refined", "contact"):
            assert terms[f"{stage}/{name}"].ndim == 0
    lam = {"human": 1e-2, "object": 1e-2, "refined": 1e-2, "motion": 1e-1, "contact": 1e-1}
    total = sum(lam[k.split("/")[1]] * v for k, v in terms.items() if k != "total")
    torch.testing.assert_close(terms["total"], total)


def test_terms_vanish_at_the_truth():
    batch, out = setup()
    out.reconstruction = perfect(out.reconstruction, batch, batch.past)
    out.forecast = perfect(out.forecast, batch, batch.future)
    terms = ForecastLoss(ARMS)(out, batch)
    for name, value in terms.items():
        assert value.item() < 1e-6, name


def test_refiner_is_supervised_only_during_contact_at_the_true_object():
    batch, out = setup(seed=4)
    loss = ForecastLoss(ARMS)
    stage = out.forecast
    base = loss(out, batch)["forecast/refined"]
    B, T, S, N, _ = stage.refined.shape
    side_contact = torch.gather(batch.future("contact"), 2, stage.sides[:, None].expand(B, T, S))
    poke = stage.refined.detach().clone()
    touched = torch.zeros(B, T, S, N, dtype=torch.bool)
    for b in range(B):
        for t in range(T):
            for s in range(S):
                for n in range(N):
                    if side_contact[b, t, s] != n:  # not the true contact object, or no contact at all
                        touched[b, t, s, n] = True
    poke[touched] = 1e6
    out.forecast = dataclasses.replace(stage, refined=poke)
    torch.testing.assert_close(loss(out, batch)["forecast/refined"], base.detach())


def test_ablation_has_pose_terms_only():
    cfg = ForecasterConfig(num_objects=3, bps_size=4, observed=2, future=3, node_dim=8, hidden=8,
                           head_hidden=8, use_modules=False)
    batch = random_batch(2, num_objects=3, bps_size=4, observed=2, future=3)
    terms = ForecastLoss(ARMS)(BimanualForecaster(cfg)(batch), batch)
    assert sorted(k.split("/")[1] for k in terms if k != "total") == ["human", "human", "object", "object"]
