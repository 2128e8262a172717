"""The evaluator: columns and their inputs, rows, both arms, and the results files."""

from __future__ import annotations

import csv
import json
import os

import pytest
import torch
from torch import nn

from omm_pem.data.batch import Batch
from omm_pem.evaluate import (
    Results,
    evaluate,
    load_results,
    render_results_markdown,
    uses_ground_truth_labels,
    write_results,
)
from omm_pem.metrics import COLUMNS
from omm_pem.model.output import ForecastOutput, StageOutput
from omm_pem.skeleton import Skeleton

T1, T2, J, N = 2, 3, 5, 3  # slot 2 is padded; "no contact" is class 3
ARMS = torch.tensor([[0, 1], [2, 3]])
TINY = Skeleton(name="tiny", joint_names=("la", "lh", "ra", "rh", "torso"),
                arm_joints=(("la", "lh"), ("ra", "rh")), hand_joints=(("lh",), ("rh",)))
STEP = torch.tensor([0.3, 0.4, 0.0])  # object 0 moves 5 mm per frame (model units are cm)


def window_pair(seed: int = 0) -> Batch:
    """One window, masked once per arm. The left hand holds object 0 throughout; it moves by STEP
    per frame; object 1 stands still; the body stands still."""
    g = torch.Generator().manual_seed(seed)
    T = T1 + T2
    human = torch.randn(J, 3, generator=g).expand(2, T, J, 3).clone()
    objects = torch.zeros(2, T, N, 1, 3)
    objects[:, :, 0, 0] = torch.arange(T, dtype=torch.float32)[:, None] * STEP
    objects[:, :, 1, 0] = torch.tensor([1.0, 2.0, 0.0])
    observed_human = human[:, :T1].clone()
    observed_human[0, :, ARMS[0]] = 0.0  # window 0 masks the left arm,
    observed_human[1, :, ARMS[1]] = 0.0  # window 1 the right arm
    observed_objects = objects[:, :T1].clone()
    observed_objects[0, :, 0] = objects[0, 0, 0]  # the masked left hand's object is frozen
    contact = torch.full((2, T, 2), N, dtype=torch.long)
    contact[:, :, 0] = 0
    return Batch(
        observed_human=observed_human, observed_objects=observed_objects, human=human,
        objects=objects, object_labels=torch.zeros(2, N, 4),
        object_mask=torch.tensor([[True, True, False]] * 2), side=torch.tensor([0, 1]),
        contact=contact, motion=torch.zeros(2, T, N, dtype=torch.bool), observed_steps=T1,
        unit_mm=10.0,
    ).validate()  # fmt: skip


class FakeForecaster(nn.Module):
    """Reconstructs by copying its input and forecasts by holding the last past frame.

    Its contact classifier says "no contact" unless driven by the ground-truth labels; it records
    how it was called.
    """

    def __init__(self, bimanual: bool = False, pem: bool = True) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(()))
        self.bimanual, self.pem = bimanual, pem
        self.calls: list[dict] = []

    def _stage(self, human, objects, sides, contact, labels) -> StageOutput:
        beta = None
        if self.pem:
            classes = contact.gather(2, sides[:, None, :].expand(-1, human.shape[1], -1))
            if not labels:
                classes = torch.full_like(classes, N)
            beta = nn.functional.one_hot(classes, N + 1).float()
        return StageOutput(human=human, objects=objects, human_base=human,
                           object_proposal=objects, sides=sides, beta=beta)  # fmt: skip

    def forward(self, batch, *, past="reconstruction", ground_truth_labels=False):
        self.calls.append({"past": past, "labels": ground_truth_labels, "training": self.training,
                           "grad": torch.is_grad_enabled()})  # fmt: skip
        B = batch.batch_size
        recon = self._stage(batch.observed_human, batch.observed_objects, batch.side[:, None],
                            batch.past("contact"), ground_truth_labels)  # fmt: skip
        source = recon if past == "reconstruction" else None
        human = batch.past("human") if source is None else source.human
        objects = batch.past("objects") if source is None else source.objects
        forecast = self._stage(
            human[:, -1:].expand(-1, T2, -1, -1), objects[:, -1:].expand(-1, T2, -1, -1, -1),
            torch.tensor([[0, 1]] * B), batch.future("contact"), ground_truth_labels,
        )  # fmt: skip
        return ForecastOutput(reconstruction=None if self.bimanual else recon, forecast=forecast)


def arm_error_mm(batch: Batch) -> float:
    """Human error of the zeroed arm, mean over both windows (the body is still)."""
    y = batch.human[:, 0]
    per_window = [y[b, ARMS[b]].norm(dim=-1).sum() / J for b in range(2)]
    return float(10.0 * sum(per_window) / 2)


def run(model, rows=("ours",), units="mm", batches=None):
    batches = [window_pair(0), window_pair(1)] if batches is None else batches
    results = evaluate(model, batches, rows=rows, skeleton=TINY, units=units)
    return results, batches


def test_columns_hand_computed_and_the_star_column_uses_the_true_past():
    model = FakeForecaster()
    results, batches = run(model)
    assert [c["past"] for c in model.calls] == ["reconstruction", "ground_truth"] * 2
    cols = results.rows["ours"]
    # -1:0: the frozen object of the masked hand (0 and 5 mm); the visible hand's object excluded
    assert (cols["-1:0"]["contact"], cols["-1:0"]["contact_count"]) == (pytest.approx(2.5), 4)
    assert (cols["-1:0"]["distractor"], cols["-1:0"]["distractor_count"]) == (0.0, 8)
    # 0:2 from the reconstruction: window 0 holds the frozen pose (10, 15, 20 mm), window 1 the
    # last observed pose (5, 10, 15 mm); 0:2* holds the true last pose in both (5, 10, 15 mm)
    assert (cols["0:2"]["contact"], cols["0:2"]["contact_count"]) == (pytest.approx(12.5), 12)
    assert (cols["0:2*"]["contact"], cols["0:2*"]["contact_count"]) == (pytest.approx(10.0), 12)
    assert cols["0:2"]["overall"] == pytest.approx((12 * 12.5 + 12 * 0.0) / 24)
    expected_human = sum(arm_error_mm(b) for b in batches) / 2
    assert cols["-1:0"]["human"] == pytest.approx(expected_human)
    assert cols["0:2"]["human"] == pytest.approx(expected_human)
    assert cols["0:2*"]["human"] == 0.0
    assert cols["-1:0"]["human_arm"] == pytest.approx(expected_human * J / 2)  # the masked arm
    assert cols["0:2"]["human_arm"] == pytest.approx(expected_human * J / 4)  # both arms
    assert results.windows["ours"] == {"left": 2, "right": 2}


def test_ground_truth_label_row_and_accuracy():
    model = FakeForecaster()
    results, _ = run(model, rows=("ours", "w/ GT"))
    assert {c["labels"] for c in model.calls} == {False, True}
    ours, gt = results.rows["ours"], results.rows["w/ GT"]
    # ours always says "none": right for the masked right hand only (-1:0), for right hands (0:2)
    assert (ours["-1:0"]["accuracy"], ours["-1:0"]["accuracy_count"]) == (50.0, 8)
    assert (ours["0:2"]["accuracy"], ours["0:2"]["accuracy_count"]) == (50.0, 24)
    for column in ("-1:0", "0:2", "0:2*"):
        assert gt[column]["accuracy"] == 100.0


def test_eval_mode_no_grad_and_training_state_restored():
    model = FakeForecaster().train()
    run(model)
    assert all(not c["training"] and not c["grad"] for c in model.calls)
    assert model.training


def test_units_in_centimetres():
    mm, _ = run(FakeForecaster())
    cm, _ = run(FakeForecaster(), units="cm")
    assert cm.units == "cm"
    for key in ("contact", "human", "overall"):
        assert cm.rows["ours"]["0:2"][key] == pytest.approx(mm.rows["ours"]["0:2"][key] / 10)


def test_rows_from_a_mapping_and_missing_rows():
    ours, plain = FakeForecaster(), FakeForecaster(pem=False)
    results, _ = run({"ours": ours, "w/o OMM+PEM": plain}, rows=("ours", "w/o OMM+PEM", "w/ GT"))
    assert {c["labels"] for c in ours.calls} == {False, True}  # "w/ GT" falls back to "ours"
    assert results.rows["w/o OMM+PEM"]["0:2"]["accuracy"] is None
    with pytest.raises(ValueError, match="mtgcn"):
        run({"ours": ours}, rows=("mtgcn",))


def test_a_row_with_the_ground_truth_suffix_runs_that_rows_model_with_labels():
    ours, backbone = FakeForecaster(), FakeForecaster()
    results, _ = run({"ours": ours, "mtgcn+omm+pem": backbone},
                     rows=("ours", "mtgcn+omm+pem", "mtgcn+omm+pem w/ GT"))  # fmt: skip
    assert {c["labels"] for c in ours.calls} == {False}  # ours is not the suffixed row's model
    assert {c["labels"] for c in backbone.calls} == {False, True}
    assert results.rows["mtgcn+omm+pem"]["0:2"]["accuracy"] == 50.0
    assert results.rows["mtgcn+omm+pem w/ GT"]["0:2"]["accuracy"] == 100.0
    assert uses_ground_truth_labels("w/ GT") and uses_ground_truth_labels("mod+omm+pem w/ GT")
    assert not uses_ground_truth_labels("mod+omm+pem") and not uses_ground_truth_labels(" w/ GT")
    with pytest.raises(ValueError, match="'cahmp w/ GT'"):  # no model for cahmp, nor for the row itself
        run({"ours": ours}, rows=("cahmp w/ GT",))


def test_one_sided_loader_warns():
    batch = window_pair()
    one_side = Batch(**{**batch.__dict__, "side": torch.tensor([0, 0])})
    with pytest.warns(UserWarning, match="each arm"):
        run(FakeForecaster(), batches=[one_side])


def test_results_files_round_trip(tmp_path):
    results, _ = run({"ours": FakeForecaster(), "mtgcn": FakeForecaster(bimanual=True, pem=False)},
                     rows=("ours", "mtgcn"))  # fmt: skip
    written = write_results(results, tmp_path, config={"split": "test", "path": tmp_path},
                            wall_time=1.5)  # fmt: skip
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["results.csv", "results.json", "results.md"]
    data = json.loads(written["json"].read_text())
    assert list(data["rows"]) == ["mtgcn", "ours"]  # the paper's order
    assert data["units"] == "mm" and data["wall_time_s"] == 1.5
    assert data["config"] == {"split": "test", "path": str(tmp_path)}
    assert data["rows"]["mtgcn"]["-1:0"]["human"] is None  # no reconstruction stage
    assert data["curves"]["ours"]["0:2"]["at_step"]["contact"] == pytest.approx([7.5, 12.5, 17.5])
    assert load_results(tmp_path).to_json() == data
    rows = {r["method"]: r for r in csv.DictReader(written["csv"].open())}
    assert float(rows["ours"]["contact 0:2"]) == pytest.approx(12.5)
    assert rows["mtgcn"]["accuracy 0:2"] == "" and rows["ours"]["contact_count 0:2"] == "12"
    markdown = written["markdown"].read_text()
    assert markdown == render_results_markdown(data)
    groups = ["Distractor (mm)", "Contact (mm)", "Overall (mm)", "Accuracy (%)", "Human (mm)"]
    table_1 = "| Method | " + " | ".join(f"{g} {c}" for g in groups for c in COLUMNS) + " |"
    assert table_1 in markdown.splitlines()  # the paper's Table 1 header, column for column
    mtgcn = next(line for line in markdown.splitlines() if line.startswith("| MTGCN |"))
    assert mtgcn.split(" | ")[1] == "-"
    assert "| Ours | 0.0 | 0.0 | 0.0 | 2.5 | 12.5 | 10.0 |" in markdown
    assert "at frame t" in markdown and "mean to t" in markdown


def test_merge_rows_from_several_runs(tmp_path):
    ours, _ = run(FakeForecaster())
    plain, _ = run({"w/o OMM+PEM": FakeForecaster(pem=False)}, rows=("w/o OMM+PEM",))
    write_results(ours, tmp_path)
    write_results(plain, tmp_path, merge=True)
    merged = load_results(tmp_path)
    assert list(merged.to_json()["rows"]) == ["ours", "w/o OMM+PEM"]
    assert merged.wall_time_s == pytest.approx(ours.wall_time_s + plain.wall_time_s)
    cm, _ = run(FakeForecaster(), units="cm")
    with pytest.raises(ValueError, match="units"):
        write_results(cm, tmp_path, merge=True)


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_a_failed_write_leaves_the_earlier_results_intact(tmp_path, monkeypatch):
    results, _ = run(FakeForecaster())
    write_results(results, tmp_path)
    before = _snapshot(tmp_path)
    changed = Results(**{**results.__dict__, "rows": {"mod": results.rows["ours"]}})

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", fail)  # fails while results.json's temp file is written
    with pytest.raises(OSError, match="disk full"):
        write_results(changed, tmp_path)
    monkeypatch.undo()
    assert _snapshot(tmp_path) == before  # no partial file, no temp file left behind
    monkeypatch.setattr("omm_pem.evaluate.render_results_csv", fail)  # fails after rendering JSON
    with pytest.raises(OSError):
        write_results(changed, tmp_path)
    monkeypatch.undo()
    assert _snapshot(tmp_path) == before
    nan = Results(**{**results.__dict__, "rows": {"ours": {"0:2": {"human": float("nan")}}}})
    with pytest.raises(ValueError, match="rows/ours/0:2/human"):
        write_results(nan, tmp_path)
    assert _snapshot(tmp_path) == before


def test_public_names():
    import omm_pem
    import omm_pem.evaluate

    for name in ("MetricAccumulator", "Results", "load_results", "render_results_markdown",
                 "write_results"):  # fmt: skip
        assert name in omm_pem.__all__ and hasattr(omm_pem, name)
    assert callable(omm_pem.evaluate.evaluate)  # the module is not hidden by the function
