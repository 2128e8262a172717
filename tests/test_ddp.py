"""Distributed training: two CPU processes under ``torchrun`` (gloo) against one process.

Run by pytest, this file launches itself under ``python -m torch.distributed.run`` for a few steps
of two configs; each rank then saves its parameters and buffers. Two properties are checked:

- the plain model (``modules=none``) trained on two processes with a global batch of 8 equals the
  one-process run with the same global batch, to float tolerance. The data give every window the
  same number of real objects, so each rank's masked mean weighs its items as the global mean does;
- the full model (OMM + PEM, BatchNorm in the refiner, Gumbel noise drawn per rank) keeps its
  parameters and buffers bit-identical across ranks.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from omm_pem.config import apply_overrides, load_config, preset, save_config
from omm_pem.train import train


def _worker(out: Path, configs: list[str]) -> None:
    """Train each config in one process group (joined here, so ``train`` leaves it open)."""
    rank = int(os.environ["RANK"])
    torch.distributed.init_process_group("gloo")
    for path in configs:
        result = train(load_config(path), progress=False)
        state = {k: v.clone() for k, v in result.model.state_dict().items()}
        torch.save({"state": state, "history": result.history}, out / f"{Path(path).stem}_rank{rank}.pt")
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    _worker(Path(sys.argv[1]), sys.argv[2:])
    sys.exit(0)

import pytest  # noqa: E402  (only the pytest side needs it)
from seq_factory import make_sequence  # noqa: E402

pytestmark = pytest.mark.skipif(not torch.distributed.is_available(), reason="torch built without distributed")


def _data(root: Path) -> Path:
    root.mkdir(parents=True)
    for take in range(3):  # two objects per recording and no distractors: equal masks on every rank
        for k, task in enumerate(("Cut", "Pour", "Stir", "Mix")):
            seq = make_sequence(name=f"{task}/take_{take}", task=task, seed=10 * take + k, duration=2.4,
                                raw_rate=20.0, num_objects=2)  # fmt: skip
            seq.save(root / f"{task}_take_{take}.npz")
    return root


def _config(root: Path, out: Path, *extra: str):
    return apply_overrides(preset("tiny"), [
        "data.source=npz", f"data.root={root}", f"train.out_dir={out}", "train.batch_size=8",
        "train.epochs=2", "train.max_batches_per_epoch=3", "train.device=cpu", "train.num_workers=0",
        "data.window.max_distractors=0", *extra,
    ])  # fmt: skip


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("ddp")
    root = _data(base / "data")
    plain = save_config(_config(root, base / "plain_ddp", "modules=none"), base / "plain.yaml")
    full = save_config(_config(root, base / "full_ddp", "data.window.max_distractors=2"), base / "full.yaml")
    out = base / "out"
    out.mkdir()
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               __file__, str(out), str(plain), str(full)]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out, root


def _states(out: Path, name: str) -> list[dict]:
    return [torch.load(out / f"{name}_rank{r}.pt", weights_only=True) for r in range(2)]


def test_ranks_keep_identical_parameters_and_buffers(ddp_run) -> None:
    out, _ = ddp_run
    for name in ("plain", "full"):
        a, b = (s["state"] for s in _states(out, name))
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), f"{name}: {key} differs between ranks"
    assert any("running_mean" in k for k in _states(out, "full")[0]["state"])  # BatchNorm buffers included


def test_two_processes_match_one_with_the_same_global_batch(ddp_run, tmp_path: Path) -> None:
    out, root = ddp_run
    single = train(_config(root, tmp_path / "single", "modules=none"), progress=False)
    distributed = _states(out, "plain")[0]
    worst = 0.0
    for key, value in single.model.state_dict().items():
        worst = max(worst, (value - distributed["state"][key]).abs().max().item())
        torch.testing.assert_close(distributed["state"][key], value, rtol=1e-4, atol=1e-5)
    for one, two in zip(single.history, distributed["history"], strict=True):
        for key in (k for k in one if k.startswith(("train/", "val/"))):
            assert two[key] == pytest.approx(one[key], rel=1e-4), key
    print(f"largest parameter difference, 2 processes vs 1: {worst:.3g}")
