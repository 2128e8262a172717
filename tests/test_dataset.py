"""WindowDataset, collation into a Batch, padding, loaders and the windowing benchmark."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from seq_factory import make_dataset_sequences, make_sequence

from omm_pem.data.batch import Batch, validate_batch
from omm_pem.data.bench_data import benchmark_windowing
from omm_pem.data.dataset import WindowDataset, collate_windows, make_loader, set_loader_epoch
from omm_pem.data.windows import WindowConfig

FAST = settings(max_examples=10, deadline=None, derandomize=True)
NO_BPS = {"bps_points": 0}


def test_collated_batch_validates_with_the_documented_dtypes():
    ds = WindowDataset(make_dataset_sequences(), WindowConfig(**NO_BPS), train=True)
    batch = collate_windows([ds[i] for i in range(0, len(ds), 3)])
    validate_batch(batch)
    B = batch.batch_size
    assert batch.human.shape == (B, 30, 53, 3) and batch.observed_human.shape == (B, 10, 53, 3)
    assert batch.objects.shape == (B, 30, 8, 4, 3) and batch.object_labels.shape == (B, 8, 20)
    assert batch.fingers.shape == (B, 30, 2, 19) and batch.observed_fingers.shape == (B, 10, 2, 19)
    for name in ("human", "observed_human", "objects", "observed_objects", "object_labels",
                 "fingers", "observed_fingers"):  # fmt: skip
        assert getattr(batch, name).dtype == torch.float32, name
    for name in ("object_mask", "motion", "is_distractor"):
        assert getattr(batch, name).dtype == torch.bool, name
    for name in ("side", "contact", "masked_object"):
        assert getattr(batch, name).dtype == torch.long, name
    assert batch.bps is None and batch.observed_steps == 10 and batch.unit_mm == pytest.approx(10)
    assert batch.is_distractor.any() and batch.motion.any() and (batch.contact < 8).any()
    assert {"sequence", "start", "task", "side"} <= set(batch.meta[0])


def test_bps_is_computed_once_per_object_and_follows_distractors():
    config = WindowConfig(bps_points=32, bps_samples=200)
    ds = WindowDataset(make_dataset_sequences(), config, train=False)
    batch = collate_windows([ds[i] for i in range(len(ds))]).validate()
    assert batch.bps.shape == (len(ds), 8, 32) and batch.bps.dtype == torch.float32
    assert (batch.bps[~batch.object_mask] == 0).all() and (batch.bps[batch.object_mask] > 0).all()
    codes = {p.name: p for p in ds.prepared}
    for b, meta in enumerate(batch.meta):
        if meta["distractor_source"] is None:
            continue
        donor = codes[meta["distractor_source"]]
        for slot in torch.nonzero(batch.is_distractor[b]).flatten().tolist():
            own = donor.names.index(meta["object_names"][slot])
            np.testing.assert_array_equal(batch.bps[b, slot].numpy(), donor.bps[own])


@FAST
@given(seed=st.integers(0, 1000), extra=st.integers(0, 4), distractors=st.sampled_from([0, 4]))
def test_padded_plus_mask_equals_unpadded(seed, extra, distractors):
    # Four real objects at most and up to four distractors: 8 slots (4 without distractors) hold
    # everything, so more slots only add padding, and the seeded draws are the same.
    seqs = make_dataset_sequences(seed=seed % 5)
    tight_slots = 4 + distractors
    slots = tight_slots + extra
    config = {"max_distractors": distractors, **NO_BPS}
    tight = WindowDataset(seqs, WindowConfig(num_slots=tight_slots, **config), False, seed)
    wide = WindowDataset(seqs, WindowConfig(num_slots=slots, **config), False, seed)
    assert len(tight) == len(wide)
    indices = list(range(0, len(tight), 3))
    small = collate_windows([tight[i] for i in indices])
    big = collate_windows([wide[i] for i in indices])
    validate_batch(big)
    n = tight_slots
    assert not big.object_mask[:, n:].any()
    slot_axis = {"objects": 2, "observed_objects": 2, "motion": 2, "object_labels": 1,
                 "object_mask": 1, "is_distractor": 1}  # fmt: skip
    for name, axis in slot_axis.items():
        assert torch.equal(getattr(big, name).narrow(axis, 0, n), getattr(small, name)), name
    for name in ("human", "observed_human", "fingers", "observed_fingers", "side", "masked_object"):
        assert torch.equal(getattr(small, name), getattr(big, name)), name
    none_small, none_big = small.contact == n, big.contact == slots
    assert torch.equal(none_small, none_big)
    assert torch.equal(small.contact[~none_small], big.contact[~none_big])


def test_collate_pads_windows_with_fewer_slots():
    seqs = make_dataset_sequences()
    tight = WindowDataset(seqs, WindowConfig(num_slots=4, max_distractors=0, **NO_BPS), train=False)
    wide = WindowDataset(seqs, WindowConfig(num_slots=8, max_distractors=0, **NO_BPS), train=False)
    indices = [0, len(wide) // 2, len(wide) - 1]
    mixed = collate_windows([tight[indices[0]], wide[indices[1]], tight[indices[2]]]).validate()
    reference = collate_windows([wide[i] for i in indices])
    for name in ("objects", "observed_objects", "object_labels", "object_mask", "contact",
                 "motion", "is_distractor", "human"):  # fmt: skip
        assert torch.equal(getattr(mixed, name), getattr(reference, name)), name


def test_side_both_yields_every_window_left_then_right():
    ds = WindowDataset(make_dataset_sequences(), WindowConfig(side="both", **NO_BPS), train=False)
    assert len(ds) == 2 * len(ds.windows)
    for window in (0, 5):
        left, right = ds[2 * window], ds[2 * window + 1]
        assert (left["side"], right["side"]) == (0, 1)
        assert left["meta"]["start_frame"] == right["meta"]["start_frame"]
        assert left["meta"]["sequence"] == right["meta"]["sequence"]
        np.testing.assert_array_equal(left["human"][:, :, :], right["human"])


def test_windows_touching_two_objects_with_one_hand_are_skipped():
    seq = make_sequence(duration=6.0)
    contact = seq.contact.copy()
    contact[(seq.times >= 3.0) & (seq.times < 3.3), 0] = 2  # left hand grabs a second object
    seq = seq.replace(contact=contact)
    left = WindowDataset([seq], WindowConfig(side="left", **NO_BPS), train=False)
    right = WindowDataset([seq], WindowConfig(side="right", **NO_BPS), train=False)
    assert left.skipped > 0 and right.skipped == 0
    assert len(left) + left.skipped == len(right)
    for index in range(len(left)):
        left[index]  # every kept window masks without error


def test_loader_yields_batches_and_distributed_ranks_partition_the_data():
    ds = WindowDataset(make_dataset_sequences(), WindowConfig(**NO_BPS), train=True, seed=2)
    loader = make_loader(ds, batch_size=8, shuffle=True, seed=3)
    set_loader_epoch(loader, 1)
    batches = list(loader)
    assert ds.epoch == 1 and all(isinstance(b, Batch) for b in batches)
    assert sum(b.batch_size for b in batches) == len(ds)
    seen = []
    for rank in (0, 1):
        dist = make_loader(ds, batch_size=4, shuffle=True, distributed=True, num_replicas=2,
                           rank=rank)  # fmt: skip
        seen += [m["index"] for b in dist for m in b.meta]
    assert len(ds) % 2 == 0 and sorted(seen) == list(range(len(ds)))


def test_dataset_reports_bad_inputs():
    with pytest.raises(ValueError, match="num_slots"):
        WindowDataset([make_sequence(task="Pour")], WindowConfig(num_slots=3, **NO_BPS))
    with pytest.raises(ValueError, match="table"):
        WindowDataset([make_sequence().replace(table=None)], WindowConfig(**NO_BPS))
    with pytest.raises(ValueError, match="no window"):
        WindowDataset([make_sequence(duration=2.0)], WindowConfig(**NO_BPS))
    with pytest.raises(ValueError, match="at least one"):
        collate_windows([])
    ok = WindowDataset([make_sequence().replace(table=None)], WindowConfig(centre="none", **NO_BPS))
    assert len(ok) > 0


def test_benchmark_reports_windows_per_second():
    rate = benchmark_windowing(make_dataset_sequences(), WindowConfig(**NO_BPS), n=64, repeats=1)
    assert np.isfinite(rate) and rate > 0


def test_synthetic_recordings_make_valid_evaluation_batches():
    from omm_pem.data.synthetic import generate_sequence

    seqs = [generate_sequence(task, seed=k, subject=0) for k, task in enumerate(("Cut", "Pour"))]
    config = WindowConfig(side="both", bps_points=16, bps_samples=200)
    ds = WindowDataset(seqs, config, train=False, seed=0)
    batch = collate_windows([ds[i] for i in range(len(ds))]).validate()
    assert batch.bps.shape[-1] == 16 and (batch.side[::2] == 0).all() and (batch.side[1::2] == 1).all()
    # Masked arm exactly zero in the observed frames, distractors never move.
    arms = seqs[0].skeleton.arm_index[batch.side]  # (B, A)
    observed = torch.gather(batch.observed_human, 2, arms[:, None, :, None].expand(-1, 10, -1, 3))
    assert (observed == 0).all() and batch.is_distractor.any()
    extra = batch.objects.transpose(1, 2)[batch.is_distractor]  # (M, T, K, D)
    assert (extra == extra[:, :1]).all()
    # A synthetic object nobody holds stays exactly still, so its motion target is 0.
    real = batch.object_mask & ~batch.is_distractor
    steps = (batch.objects[:, 1:] - batch.objects[:, :-1]).abs().amax(dim=(-1, -2))  # (B, T-1, N)
    held = torch.zeros_like(batch.motion)
    for hand in (0, 1):
        held |= torch.nn.functional.one_hot(batch.contact[..., hand], 9)[..., :8].bool()
    still = ~held[:, 1:] & (steps == 0) & real[:, None]
    assert still.any() and not batch.motion[:, 1:][still].any()
    assert held.any() and batch.motion[held].all()
