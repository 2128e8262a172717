"""Resampling, window starts, centring, targets, masking and distractors of single windows."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from seq_factory import HOLD_LEFT, make_dataset_sequences, make_sequence

from omm_pem.data.dataset import WindowDataset
from omm_pem.data.resample import interpolate, resample, resample_times
from omm_pem.data.vocab import DISJOINT_ACTIONS
from omm_pem.data.windows import (
    WindowConfig,
    centre,
    motion_targets,
    prepare_sequence,
    uncentre,
    window_starts,
)
from omm_pem.masking import mask_unimanual

FAST = settings(max_examples=15, deadline=None, derandomize=True)
NO_BPS = {"bps_points": 0}


# -- resampling ------------------------------------------------------------------------------
@FAST
@given(seed=st.integers(0, 10_000), raw_rate=st.sampled_from([30.0, 100.0, 120.0]))
def test_resample_grid_is_exact_and_linear_streams_are_reproduced(seed, raw_rate):
    seq = make_sequence(seed=seed, raw_rate=raw_rate, irregular=True, duration=3.3)
    out = resample(seq, rate=10.0)
    k = np.arange(out.num_frames)
    assert np.array_equal(out.times, seq.times[0] + k / 10.0)
    assert out.times[-1] <= seq.times[-1] + 1e-6 < out.times[-1] + 0.1
    # A linear function of time is reproduced exactly by linear interpolation.
    slope = np.random.default_rng(seed).normal(size=(4, 3))
    values = seq.times[:, None, None] * slope
    np.testing.assert_allclose(interpolate(seq.times, values, out.times),
                               out.times[:, None, None] * slope, atol=1e-9)  # fmt: skip


def test_resample_keeps_still_objects_bitwise_and_takes_previous_contact():
    seq = make_sequence(irregular=True, raw_rate=100.0)
    out = resample(seq)
    still = out.objects[:, 2]  # object 2 is never held
    assert (still == still[0]).all()
    for f, t in enumerate(out.times):
        previous = np.searchsorted(seq.times, t + 1e-6, side="right") - 1
        assert (out.contact[f] == seq.contact[previous]).all()
    assert out.meta["rate"] == 10.0
    assert resample(out) is out  # already on the grid


def test_resample_clamps_ends_and_rejects_bad_rate():
    times = np.array([0.0, 0.5, 1.0])
    values = np.array([[1.0], [3.0], [5.0]])
    np.testing.assert_array_equal(interpolate(times, values, np.array([-1.0, 2.0])), [[1.0], [5.0]])
    assert resample_times(times, 4.0).tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]
    with pytest.raises(ValueError, match="rate"):
        resample_times(times, 0.0)


def test_resample_keeps_undetected_joints_undetected():
    seq = make_sequence(raw_rate=25.0, duration=3.0)
    confidence = np.ones((seq.num_frames, 53))
    confidence[10, 4] = 0.0  # raw t = 0.4 s: grid frame 4 lies on it
    confidence[22, 7] = 0.0  # raw t = 0.88 s: grid frame 9 (0.9 s) blends it with t = 0.92 s
    human = seq.human.copy()
    human[confidence == 0] = 0.0
    out = resample(seq.replace(human=human, human_confidence=confidence))
    undetected = np.argwhere(out.human_confidence == 0).tolist()
    assert undetected == [[4, 4], [9, 7]]
    assert (out.human[out.human_confidence == 0] == 0).all()
    assert (out.human_confidence[out.human_confidence > 0] == 1).all()


# -- window starts and centring --------------------------------------------------------------
@FAST
@given(frames=st.integers(0, 200), observed=st.integers(1, 12), future=st.integers(1, 25),
       stride=st.sampled_from([0.1, 0.2, 0.5, 1.0]))  # fmt: skip
def test_windows_never_cross_the_end_and_stride_is_exact(frames, observed, future, stride):
    config = WindowConfig(observed=observed, future=future, stride_s=stride, **NO_BPS)
    starts = window_starts(frames, config)
    assert (starts + config.length <= frames).all()
    assert (np.diff(starts) == round(stride * 10)).all()
    if frames >= config.length:
        assert starts[0] == 0 and starts[-1] + config.stride_steps + config.length > frames
    else:
        assert starts.size == 0


@FAST
@given(duration=st.floats(3.0, 9.0), raw_rate=st.sampled_from([25.0, 100.0, 120.0]),
       seed=st.integers(0, 100))  # fmt: skip
def test_dataset_windows_stay_inside_their_recordings(duration, raw_rate, seed):
    seq = make_sequence(duration=duration, raw_rate=raw_rate, irregular=True, seed=seed)
    ds = WindowDataset([seq], WindowConfig(side="left", **NO_BPS), train=False)
    frames = resample(seq).num_frames
    starts = ds.windows[:, 1]
    assert (ds.windows[:, 0] == 0).all() and ds.skipped == 0
    assert starts[0] == 0 and (np.diff(starts) == 2).all()
    assert starts[-1] + 30 <= frames < starts[-1] + 32  # no window crosses the end, none is lost
    last_time = seq.times[0] + (starts[-1] + 29) / 10.0
    assert last_time <= seq.times[-1] + 1e-6
    for index in (0, len(ds) - 1):
        assert ds[index]["meta"]["start"] == pytest.approx(starts[index] * 0.1, abs=1e-12)


@FAST
@given(seed=st.integers(0, 10_000), scale=st.sampled_from([0.1, 1.0, 0.001]))
def test_centring_then_uncentring_is_the_identity(seed, scale):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(7, 5, 4, 3)) * 1000.0
    table = rng.normal(size=(7, 3)) * 500.0
    centred = centre(points, table, scale)
    np.testing.assert_allclose(uncentre(centred, table, scale), points, rtol=1e-12, atol=1e-9)
    # The table itself lands on the origin at every frame.
    np.testing.assert_allclose(centre(table[:, None], table, scale), 0.0, atol=1e-12)


def test_window_uncentres_to_the_resampled_recording():
    seqs = make_dataset_sequences(table_wobble=5.0, irregular=True)
    ds = WindowDataset(seqs, WindowConfig(max_distractors=0, **NO_BPS), train=False)
    for index in (0, len(ds) // 2, len(ds) - 1):
        item = ds[index]
        _, recording, start = ds.locate(index)
        ref = resample(seqs[recording])
        frames = slice(start, start + 30)
        human = uncentre(item["human"], item["meta"]["table"], 0.1)
        np.testing.assert_allclose(human, ref.human[frames], atol=2e-3)
        n = ref.num_objects
        objects = uncentre(item["objects"][:, :n], item["meta"]["table"], 0.1)
        np.testing.assert_allclose(objects, ref.objects[frames], atol=2e-3)
        np.testing.assert_array_equal(item["fingers"], ref.fingers[frames].astype(np.float32))
        assert item["meta"]["start"] == start / 10.0 and start % 2 == 0


# -- targets ---------------------------------------------------------------------------------
def test_motion_targets_mark_held_and_displaced_objects_only():
    objects = np.zeros((5, 3, 4, 3))
    objects[3:, 1, :, 0] = 10.0  # object 1 jumps 10 mm at frame 3
    objects[2:, 2, 0, 0] = 1.0  # object 2 jitters 1 mm, below the threshold
    contact = -np.ones((5, 2), dtype=np.int64)
    contact[1:3, 0] = 0
    moving = motion_targets(objects, contact, threshold=2.0)
    expected = np.zeros((5, 3), bool)
    expected[1:3, 0] = True
    expected[3, 1] = True
    np.testing.assert_array_equal(moving, expected)


def test_contact_targets_use_slots_with_n_for_none():
    seq = make_sequence()
    ds = WindowDataset([seq], WindowConfig(**NO_BPS), train=False)
    ref = resample(seq)
    for index in range(len(ds)):
        item = ds[index]
        start = item["meta"]["start_frame"]
        truth = ref.contact[start : start + 30]
        np.testing.assert_array_equal(item["contact"], np.where(truth < 0, 8, truth))
        held = item["motion"][np.arange(30)[:, None], np.clip(item["contact"], 0, 7)]
        assert held[item["contact"] < 8].all()


# -- masking composed with windowing ---------------------------------------------------------
@FAST
@given(seed=st.integers(0, 10_000), side=st.sampled_from(["left", "right"]))
def test_masking_follows_the_rules(seed, side):
    seq = make_sequence(seed=seed)
    config = WindowConfig(side=side, max_distractors=0, **NO_BPS)
    ds = WindowDataset([seq], config, train=False)
    prep = prepare_sequence(seq, config)
    s = 0 if side == "left" else 1
    arm = seq.skeleton.arm_index[s].numpy()
    keep = seq.skeleton.arm_mask_numpy(s)
    cases = set()
    for index in range(len(ds)):
        item = ds[index]
        start = item["meta"]["start_frame"]
        obs_h, true_h = item["observed_human"], item["human"]
        assert item["side"] == s and (obs_h[:, arm] == 0).all()
        np.testing.assert_array_equal(obs_h[:, keep], true_h[:10, keep])
        assert (item["observed_fingers"][:, s] == 0).all()
        other = item["fingers"][:10, 1 - s]
        np.testing.assert_array_equal(item["observed_fingers"][:, 1 - s], other)
        # Targets and the future are the true data: nothing is masked there.
        np.testing.assert_array_equal(true_h, prep.human[start : start + 30])
        n = prep.objects.shape[1]
        np.testing.assert_array_equal(item["objects"][:, :n], prep.objects[start : start + 30])
        hand = prep.contact[start : start + 10, s]
        masked = item["masked_object"]
        obs_o = item["observed_objects"]
        cases.add("none" if (hand < 0).all() else "held" if (hand >= 0).all() else int(hand[0] < 0))
        if (hand < 0).all():
            assert masked == -1
            np.testing.assert_array_equal(obs_o, item["objects"][:10])
            continue
        assert masked == hand[hand >= 0][0]
        if (hand >= 0).all():
            frozen = prep.initial[masked]  # the pose at the recording's time 0
        elif hand[0] < 0:
            frozen = item["objects"][0, masked]  # picked up inside the window
        else:
            frozen = item["objects"][int(np.argmax(hand < 0)), masked]  # released
        assert (obs_o[:, masked] == frozen).all()
        others = [j for j in range(8) if j != masked]
        np.testing.assert_array_equal(obs_o[:, others], item["objects"][:10, others])
    assert len(cases) == (4 if side == "left" else 3)  # every rule of A.10.9 was exercised


def test_masking_equals_mask_unimanual_on_the_window():
    seq = make_sequence(seed=3)
    config = WindowConfig(side="left", max_distractors=0, **NO_BPS)
    ds = WindowDataset([seq], config, train=False)
    prep = prepare_sequence(seq, config)
    start = int(round(HOLD_LEFT[0] * 10)) + 2  # the left hand holds object 0 throughout
    index = int(np.flatnonzero(ds.windows[:, 1] == start)[0])
    item = ds[index]
    window = slice(start, start + 10)
    direct = mask_unimanual(prep.human[window], prep.objects[window], prep.contact[window], 0,
                            seq.skeleton, prep.fingers[window], initial_objects=prep.initial)
    np.testing.assert_array_equal(item["observed_human"], direct.human)
    np.testing.assert_array_equal(item["observed_objects"][:, :3], direct.objects)
    assert item["masked_object"] == direct.masked_object == 0
    assert (item["observed_objects"][:, 0] == prep.initial[0]).all()


# -- distractors and noise -------------------------------------------------------------------
@FAST
@given(seed=st.integers(0, 10_000), limit=st.integers(0, 6))
def test_distractors_are_new_frozen_and_from_disjoint_tasks(seed, limit):
    seqs = make_dataset_sequences(seed=seed % 7)
    ds = WindowDataset(seqs, WindowConfig(max_distractors=limit, **NO_BPS), train=False, seed=seed)
    donors = {p.name: p for p in ds.prepared}
    seen = 0
    for index in range(0, len(ds), 5):
        item = ds[index]
        scene = ds.prepared[ds.locate(index)[1]]
        extra = item["is_distractor"]
        n = scene.class_ids.size
        assert extra.sum() <= min(limit, 8 - n) and not extra[:n].any()
        assert (item["object_mask"] == (np.arange(8) < n + extra.sum())).all()
        names = item["meta"]["object_names"]
        assert len(set(names)) == len(names)
        classes = item["object_labels"][item["object_mask"]].argmax(-1)
        assert len(set(classes.tolist())) == len(classes)
        if not extra.any():
            continue
        seen += 1
        objects = item["objects"][:, extra]
        assert (objects == objects[:1]).all()
        assert (item["observed_objects"][:, extra] == objects[:1]).all()
        assert not item["motion"][:, extra].any()
        donor = donors[item["meta"]["distractor_source"]]
        assert donor.task in DISJOINT_ACTIONS[scene.task]
        for name, pose in zip(names[n:], objects[0], strict=True):
            np.testing.assert_array_equal(pose, donor.initial[donor.names.index(name)])
    assert (seen > 0) == (limit > 0)


def test_evaluation_draws_are_fixed_and_training_draws_change_per_epoch():
    seqs = make_dataset_sequences()
    config = WindowConfig(side="random", **NO_BPS)
    a = WindowDataset(seqs, config, train=False, seed=5)
    b = WindowDataset(seqs, config, train=False, seed=5)
    for index in (0, 7, len(a) - 1):
        x, y = a[index], b[index]
        assert x["side"] == y["side"] and x["meta"]["object_names"] == y["meta"]["object_names"]
        np.testing.assert_array_equal(x["objects"], y["objects"])
    train = WindowDataset(seqs, config, train=True, seed=5)
    draws = {}
    for epoch in (0, 1):
        train.set_epoch(epoch)
        draws[epoch] = [(train[i]["side"], tuple(train[i]["meta"]["object_names"]))
                        for i in range(len(train))]  # fmt: skip
    assert draws[0] != draws[1]
    train.set_epoch(0)
    assert [(train[i]["side"], tuple(train[i]["meta"]["object_names"]))
            for i in range(len(train))] == draws[0]  # fmt: skip


def test_noise_is_a_global_horizontal_shift_in_training_only():
    seqs = make_dataset_sequences()
    config = WindowConfig(noise_scale=2.0, noise_probability=1.0, side="left", **NO_BPS)
    plain = WindowDataset(seqs, WindowConfig(side="left", **NO_BPS), train=True, seed=1)
    noisy = WindowDataset(seqs, config, train=True, seed=1)
    for index in (0, 9):
        x, y = plain[index], noisy[index]
        shift = y["human"] - x["human"]
        np.testing.assert_allclose(shift, np.broadcast_to(shift[0, 0], shift.shape), atol=1e-4)
        assert shift[0, 0, 2] == 0 and np.abs(shift[0, 0, :2]).max() > 0
        mask = x["object_mask"]
        moved = y["objects"][:, mask] - x["objects"][:, mask]
        np.testing.assert_allclose(moved, np.broadcast_to(shift[0, 0], moved.shape), atol=1e-4)
        assert (y["objects"][:, ~mask] == 0).all()
        assert (y["observed_human"][:, plain.prepared[0].skeleton.arm_index[0].numpy()] == 0).all()
    evaluation = WindowDataset(seqs, config, train=False, seed=1)
    reference = WindowDataset(seqs, WindowConfig(side="left", **NO_BPS), train=False, seed=1)
    np.testing.assert_array_equal(evaluation[3]["human"], reference[3]["human"])


@pytest.mark.parametrize("changes, field", [
    ({"stride_s": 0.25}, "stride_s"), ({"side": "up"}, "side"), ({"centre": "hip"}, "centre"),
    ({"noise_probability": 2.0}, "noise_probability"), ({"observed": 0}, "observed"),
])  # fmt: skip
def test_window_config_rejects_bad_values(changes, field):
    with pytest.raises(ValueError, match=field):
        WindowConfig(**changes)
