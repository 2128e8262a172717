"""Metrics against hand-computed values: errors, categories, weighting, arms, accuracy, units."""

from __future__ import annotations

import json
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from omm_pem.data.batch import Batch
from omm_pem.metrics import (
    MetricAccumulator,
    contact_correct,
    human_error,
    object_categories,
    point_error,
    pooled_mean,
)
from omm_pem.model.output import StageOutput
from omm_pem.skeleton import Skeleton

ARMS = torch.tensor([[0, 1], [2, 3]])  # left arm joints 0, 1; right arm 2, 3; joint 4 is the torso
OFFSET_5MM = torch.tensor([0.3, 0.4, 0.0])  # a 3-4-5 triangle in centimetres: 5 mm


def make_batch(B=1, T1=2, T2=3, J=5, N=3, K=2, side=None, real=None, unit_mm=10.0) -> Batch:
    """All-zero truth; nobody holds anything; every slot real unless ``real`` says otherwise."""
    T = T1 + T2
    mask = torch.ones(B, N, dtype=torch.bool) if real is None else torch.as_tensor(real).view(B, N)
    return Batch(
        observed_human=torch.zeros(B, T1, J, 3), observed_objects=torch.zeros(B, T1, N, K, 3),
        human=torch.zeros(B, T, J, 3), objects=torch.zeros(B, T, N, K, 3),
        object_labels=torch.zeros(B, N, 4), object_mask=mask,
        side=torch.zeros(B, dtype=torch.long) if side is None else torch.tensor(side),
        contact=torch.full((B, T, 2), N, dtype=torch.long),
        motion=torch.zeros(B, T, N, dtype=torch.bool),
        observed_steps=T1, unit_mm=unit_mm,
    )  # fmt: skip


def stage(human, objects, sides, predicted=None, num_objects=None) -> StageOutput:
    """A StageOutput; ``predicted`` (B, T, S) contact classes become the one-hot β."""
    beta = None
    if predicted is not None:
        beta = torch.nn.functional.one_hot(predicted, num_objects + 1).float()
    return StageOutput(human=human, objects=objects, human_base=human, object_proposal=objects,
                       sides=sides, beta=beta)  # fmt: skip


def forecast_stage(batch: Batch, human=None, objects=None, predicted=None) -> StageOutput:
    B = batch.batch_size
    return stage(
        batch.future("human").clone() if human is None else human,
        batch.future("objects").clone() if objects is None else objects,
        torch.tensor([[0, 1]] * B), predicted, batch.num_objects,
    )


def test_point_error_is_the_mean_euclidean_distance_not_squared():
    target = torch.zeros(2, 3)
    pred = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    assert point_error(pred, target).item() == pytest.approx(2.5)  # RMS would be 3.54
    with pytest.raises(ValueError, match="pred"):
        point_error(pred[:1], target)


def test_human_3_4_5_triangle_in_mm_and_cm():
    batch = make_batch()
    human = batch.future("human") + OFFSET_5MM
    for units, expected in (("mm", 5.0), ("cm", 0.5)):
        acc = MetricAccumulator(arm_index=ARMS, units=units)
        acc.update(batch, forecast_stage(batch, human=human), "0:2")
        result = acc.compute()
        assert result["units"] == units
        assert result["columns"]["0:2"]["human"] == pytest.approx(expected)
        assert result["columns"]["0:2"]["human_arm"] == pytest.approx(expected)
        assert result["columns"]["0:2"]["human_count"] == 3  # one window, three future frames


def _contact_example():
    """Masked left hand holds object 0 at both frames; the right hand holds object 1 at frame 1."""
    contact = torch.tensor([[[0, 4], [0, 1]]])  # (B=1, T=2, 2); 4 = none
    mask = torch.tensor([[True, True, True, False]])  # slot 3 padded
    return contact, mask


def test_categories_reconstruction_masked_hand_and_visible_object_excluded():
    contact, mask = _contact_example()
    cats = object_categories(contact, mask, column="-1:0", side=torch.tensor([0]))
    F, T = False, True
    assert cats["contact"][0].tolist() == [[T, F, F, F], [T, F, F, F]]
    assert cats["excluded"][0].tolist() == [[F, F, F, F], [F, T, F, F]]
    assert cats["distractor"][0].tolist() == [[F, T, T, F], [F, F, T, F]]
    switched = object_categories(contact, mask, column="-1:0", side=torch.tensor([0]),
                                 visible_object="contact")  # fmt: skip
    assert switched["contact"][0, 1].tolist() == [True, True, False, False]
    assert not switched["excluded"].any()
    right = object_categories(contact, mask, column="-1:0", side=torch.tensor([1]))
    assert right["contact"][0].tolist() == [[False] * 4, [False, True, False, False]]
    assert right["excluded"][0].tolist() == [[True, False, False, False]] * 2
    with pytest.raises(ValueError, match="side"):
        object_categories(contact, mask, column="-1:0")


def test_categories_forecast_either_hand_and_three_way_split():
    contact, mask = _contact_example()
    is_distractor = torch.tensor([[False, False, True, False]])
    cats = object_categories(contact, mask, column="0:2", is_distractor=is_distractor)
    F, T = False, True
    assert cats["contact"][0].tolist() == [[T, F, F, F], [T, T, F, F]]
    assert cats["distractor"][0].tolist() == [[F, T, T, F], [F, F, T, F]]
    assert not cats["excluded"].any()
    assert cats["distractor_sampled"][0].tolist() == [[False, False, True, False]] * 2
    assert cats["distractor_task"][0].tolist() == [[False, True, False, False], [False] * 4]
    for key in cats:  # padded slot 3 is in no category
        assert not cats[key][..., 3].any()


def test_overall_is_the_count_weighted_mean_of_the_categories():
    batch = make_batch(T1=2, T2=2, K=1)
    batch.contact[:, 2:, 0] = 0  # the left hand holds object 0 at both future frames
    objects = batch.future("objects").clone()
    objects[:, :, 0, :] = 10 * OFFSET_5MM  # contact object: 50 mm
    objects[:, :, 1, :] = torch.tensor([1.0, 0.0, 0.0])  # distractor: 10 mm; object 2 exact
    acc = MetricAccumulator()
    acc.update(batch, forecast_stage(batch, objects=objects), "0:2")
    row = acc.compute()["columns"]["0:2"]
    assert (row["contact"], row["contact_count"]) == (pytest.approx(50.0), 2)
    assert (row["distractor"], row["distractor_count"]) == (pytest.approx(5.0), 4)
    assert row["overall_count"] == 6
    assert row["overall"] == pytest.approx((2 * 50.0 + 4 * 5.0) / 6)  # 20, not (50 + 5) / 2
    assert row["human_arm"] is None and row["accuracy"] is None  # no arms given, no PEM


def test_padded_slots_never_count_and_match_the_unpadded_batch():
    padded = make_batch(N=3, K=1, real=[True, True, False])
    unpadded = make_batch(N=2, K=1)
    for b in (padded, unpadded):
        b.contact[:, :, 0] = 1  # the left hand holds object 1 throughout
        b.contact[:, :, 1] = b.num_objects  # none
    objects = padded.future("objects").clone()
    objects[:, :, 0] = OFFSET_5MM
    objects[:, :, 1] = 2 * OFFSET_5MM
    objects[:, :, 2] = float("inf")  # garbage on the padded slot must not leak
    results = []
    for b, o in ((padded, objects), (unpadded, objects[:, :, :2])):
        acc = MetricAccumulator()
        acc.update(b, forecast_stage(b, objects=o), "0:2")
        results.append(acc.compute()["columns"]["0:2"])
    assert results[0] == results[1]
    assert results[0]["distractor"] == pytest.approx(5.0)
    assert results[0]["contact"] == pytest.approx(10.0)


def test_both_masked_arms_enter_and_human_arm_follows_the_masked_side():
    batch = make_batch(B=2, side=[0, 1])
    recon = batch.past("human").clone()
    recon[:, :, 0:2] = OFFSET_5MM  # the left arm is off by 5 mm in both windows
    acc = MetricAccumulator(arm_index=ARMS)
    sides = batch.side[:, None]
    acc.update(batch, stage(recon, batch.past("objects").clone(), sides), "-1:0")
    forecast = batch.future("human").clone()
    forecast[:, :, 0:2] = OFFSET_5MM
    acc.update(batch, forecast_stage(batch, human=forecast), "0:2")
    cols = acc.compute()["columns"]
    # window 0 masks the left arm (5 mm), window 1 the right arm (0 mm): pooled 2.5 mm
    assert cols["-1:0"]["human_arm"] == pytest.approx(2.5)
    assert cols["-1:0"]["human_arm_count"] == 4  # 2 windows x 2 observed frames
    assert cols["-1:0"]["human"] == pytest.approx(2.0)  # 2 of 5 joints off by 5 mm
    assert cols["0:2"]["human_arm"] == pytest.approx(2.5)  # both arms: 2 of 4 joints
    assert cols["0:2"]["human_arm_count"] == 6


def test_human_arm_with_the_kit_skeleton():
    skeleton = Skeleton.kit_mmm()
    batch = make_batch(B=2, J=skeleton.num_joints, side=[0, 1])
    recon = batch.past("human").clone()
    recon[0, :, skeleton.arm_index[0]] = OFFSET_5MM  # window 0: its masked (left) arm is off
    acc = MetricAccumulator(skeleton=skeleton)
    acc.update(batch, stage(recon, batch.past("objects").clone(), batch.side[:, None]), "-1:0")
    row = acc.compute()["columns"]["-1:0"]
    assert row["human_arm"] == pytest.approx(2.5)
    assert row["human"] == pytest.approx(5.0 * 9 / 53 / 2)


def test_human_error_per_window_joints():
    pred = torch.zeros(2, 1, 4, 3)
    pred[0, :, 0] = torch.tensor([3.0, 4.0, 0.0])
    joints = torch.tensor([[0, 1], [2, 3]])
    assert human_error(pred, torch.zeros_like(pred), joints)[:, 0].tolist() == [2.5, 0.0]


def test_accuracy_counts_the_masked_hand_at_reconstruction_and_both_hands_in_forecast():
    batch = make_batch(B=2, T1=2, T2=2, N=3, side=[0, 1])
    batch.contact[0, :, 0] = 1  # window 0: masked left hand holds 1 throughout
    batch.contact[1, :, 0] = 2  # window 1: the visible left hand holds 2 (not classified at -1:0)
    predicted = torch.tensor([[[1], [3]], [[3], [3]]])  # (B, T1, 1): 3 of 4 right
    acc = MetricAccumulator()
    recon = stage(batch.past("human"), batch.past("objects"), batch.side[:, None], predicted, 3)
    acc.update(batch, recon, "-1:0")
    both = torch.full((2, 2, 2), 3)  # "none" everywhere: wrong for window 0 left and window 1 left
    acc.update(batch, forecast_stage(batch, predicted=both), "0:2")
    cols = acc.compute()["columns"]
    assert (cols["-1:0"]["accuracy"], cols["-1:0"]["accuracy_count"]) == (pytest.approx(75.0), 4)
    assert (cols["0:2"]["accuracy"], cols["0:2"]["accuracy_count"]) == (pytest.approx(50.0), 8)
    correct, valid = contact_correct(torch.tensor([[[1, 0]]]), torch.tensor([[[1, 3]]]),
                                     torch.tensor([[0, 1]]), column="-1:0", side=torch.tensor([1]))
    assert valid.tolist() == [[[False, True]]] and not correct.any()  # fmt: skip


def test_reductions_and_per_step_curves():
    values = torch.tensor([[[1.0, 3.0], [2.0, 0.0]], [[5.0, 7.0], [4.0, 0.0]]])  # (B, T, N)
    mask = torch.tensor([[[True, True], [True, False]], [[True, False], [False, False]]])
    mean, count = pooled_mean(values, mask, reduction="per_frame")
    assert mean.tolist() == [3.0, 2.0] and count.tolist() == [3, 1]
    mean, count = pooled_mean(values, mask, reduction="cumulative_mean")
    assert mean.tolist() == [3.0, 2.75] and count.tolist() == [3, 4]
    mean, count = pooled_mean(values, mask, reduction="window_mean")
    assert mean.item() == 2.75 and count.item() == 4
    with pytest.raises(ValueError, match="reduction"):
        pooled_mean(values, mask, reduction="mean")
    batch = make_batch(T2=3)
    human = batch.future("human").clone()
    human[:, 1:] = OFFSET_5MM  # at step 1: 0, steps 2 and 3: 5 mm
    acc = MetricAccumulator()
    acc.update(batch, forecast_stage(batch, human=human), "0:2")
    result = acc.compute()
    curve = result["curves"]["0:2"]
    assert curve["steps"] == [1, 2, 3]
    assert curve["at_step"]["human"] == pytest.approx([0.0, 5.0, 5.0])
    assert curve["mean_to_step"]["human"] == pytest.approx([0.0, 2.5, 10 / 3])
    assert curve["mean_to_step"]["human"][-1] == pytest.approx(result["columns"]["0:2"]["human"])
    assert curve["at_step"]["contact"] == [None] * 3  # no contact items at all


def test_per_window_aggregation_differs_from_pooling():
    batch = make_batch(B=2, T1=1, T2=4, K=1, side=[0, 0])
    batch.contact[0, 1, 0] = 0  # window 0: one contact item (future frame 1)
    batch.contact[1, 2:, 0] = 0  # window 1: three contact items (future frames 2-4)
    objects = batch.future("objects").clone()
    objects[0, :, 0] = torch.tensor([1.0, 0.0, 0.0])  # 10 mm
    objects[1, :, 0] = torch.tensor([2.0, 0.0, 0.0])  # 20 mm
    out = forecast_stage(batch, objects=objects)
    pooled, per_window = MetricAccumulator(), MetricAccumulator(aggregate="per_window")
    for acc in (pooled, per_window):
        acc.update(batch, out, "0:2")
    assert pooled.compute()["columns"]["0:2"]["contact"] == pytest.approx(17.5)
    row = per_window.compute()["columns"]["0:2"]
    assert row["contact"] == pytest.approx(15.0)
    assert (row["contact_count"], row["contact_windows"]) == (4, 2)


def test_batches_accumulate_exactly_and_compute_is_json_safe():
    torch.manual_seed(0)
    batch = make_batch(B=4, N=3, K=2, side=[0, 1, 0, 1])
    batch.contact[:2, :, 0] = 1
    pred_h = torch.randn_like(batch.future("human"))
    pred_o = torch.randn_like(batch.future("objects"))
    whole, parts = MetricAccumulator(arm_index=ARMS), MetricAccumulator(arm_index=ARMS)
    whole.update(batch, forecast_stage(batch, pred_h, pred_o), "0:2")
    for half in (slice(0, 2), slice(2, 4)):
        part = make_batch(B=2, N=3, K=2, side=batch.side[half].tolist())
        part.contact = batch.contact[half]
        parts.update(part, forecast_stage(part, pred_h[half], pred_o[half]), "0:2")
    a, b = whole.compute(), parts.compute()
    for key in ("human", "human_arm", "distractor", "contact", "overall"):
        assert a["columns"]["0:2"][key] == pytest.approx(b["columns"]["0:2"][key], rel=1e-12)
    text = json.dumps(a, allow_nan=False)
    assert json.loads(text)["columns"]["-1:0"]["human"] is None


def test_errors_name_the_argument():
    batch = make_batch()
    with pytest.raises(ValueError, match="units"):
        MetricAccumulator(units="m")
    with pytest.raises(ValueError, match="column"):
        MetricAccumulator().update(batch, forecast_stage(batch), "0:1")
    with pytest.raises(ValueError, match="output.human"):
        MetricAccumulator().update(batch, forecast_stage(batch), "-1:0")
    with pytest.raises(ValueError, match="is_distractor"):
        MetricAccumulator(three_way=True).update(batch, forecast_stage(batch), "0:2")
    with pytest.raises(ValueError, match="arm_index"):
        MetricAccumulator(arm_index=torch.zeros(3, 2, dtype=torch.long))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), column=st.sampled_from(["-1:0", "0:2", "0:2*"]),
       visible=st.sampled_from(["exclude", "contact"]))  # fmt: skip
def test_pooled_categories_match_a_naive_loop(seed, column, visible):
    g = torch.Generator().manual_seed(seed)
    B, N, K = 3, 4, 2
    real = torch.rand(B, N, generator=g) < 0.8
    sides = torch.randint(0, 2, (B,), generator=g).tolist()
    batch = make_batch(B=B, N=N, K=K, real=real, side=sides)
    batch.objects = torch.randn(batch.objects.shape, generator=g)
    for b in range(B):
        choices = [n for n in range(N) if real[b, n]] + [N]
        picks = torch.randint(0, len(choices), batch.contact[b].shape, generator=g)
        batch.contact[b] = torch.tensor(choices)[picks]
    frames = batch.past if column == "-1:0" else batch.future
    pred = frames("objects") + torch.randn(frames("objects").shape, generator=g)
    sides = batch.side[:, None] if column == "-1:0" else torch.tensor([[0, 1]] * B)
    out = stage(frames("human"), pred, sides)
    acc = MetricAccumulator(visible_object=visible)
    acc.update(batch, out, column)
    row = acc.compute()["columns"][column]
    sums, counts = {"contact": 0.0, "distractor": 0.0}, {"contact": 0, "distractor": 0}
    target, contact = frames("objects"), frames("contact")
    for b in range(B):
        s = int(batch.side[b])
        for t in range(target.shape[1]):
            for n in range(N):
                if not real[b, n]:
                    continue
                masked, visible_hand = contact[b, t, s] == n, contact[b, t, 1 - s] == n
                if column != "-1:0":
                    category = "contact" if (masked or visible_hand) else "distractor"
                elif masked or (visible_hand and visible == "contact"):
                    category = "contact"
                elif visible_hand:
                    continue
                else:
                    category = "distractor"
                e = sum(math.dist(pred[b, t, n, k].tolist(), target[b, t, n, k].tolist())
                        for k in range(K)) / K  # fmt: skip
                sums[category] += 10.0 * e
                counts[category] += 1
    for key in ("contact", "distractor"):
        assert row[f"{key}_count"] == counts[key]
        expected = sums[key] / counts[key] if counts[key] else None
        assert row[key] == (None if expected is None else pytest.approx(expected, rel=1e-9))
    total = counts["contact"] + counts["distractor"]
    if total:
        assert row["overall"] == pytest.approx((sums["contact"] + sums["distractor"]) / total)
