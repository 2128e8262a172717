"""The trainer: Adam on the paper's loss, on one process or many under ``torchrun`` (DESIGN §6).

Each epoch draws a new order (a ``DistributedSampler`` seeded by ``train.seed`` and the epoch, also
on one process, so the global batches are the same whatever the number of processes) and new
window draws (``WindowDataset.set_epoch``); the forecasting stage trains with teacher forcing
(``ForecasterConfig.teacher_forcing``). ``train.batch_size`` is the global batch; each of P
processes takes ``batch_size / P`` windows and DDP averages the gradients.

The validation loss is the paper's objective (:class:`~omm_pem.losses.ForecastLoss`) computed
with the model in eval mode, without gradients: autoregressive rollout, hard OMM gates, argmax
contact. In eval mode the reference model runs Φ for the selected object only and returns no
per-object refinements, so the ``refined`` term is absent and ``val/total`` weighs the other terms
as training does. It is the mean over validation windows, each arm masked once, and picks
``best.pt``; ``train.patience`` counts epochs since its last improvement.

After every epoch rank 0 writes ``best.pt`` (when the validation loss improved), then ``last.pt``,
then ``metrics.csv``, all atomically, and ``config.yaml`` at the start. ``resume=True`` reloads
``last.pt`` with the random generators of every process, so the resumed run produces the same
losses as an uninterrupted one, bit for bit on the same machine and process count.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import Subset

from .allocator import map_large_blocks
from .checkpoint import (
    CheckpointError,
    capture_rng_state,
    config_differences,
    read_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from .config import ConfigError, ExperimentConfig, save_config
from .data.dataset import make_loader, set_loader_epoch
from .data.sources import build_datasets, fit_model_config
from .distributed import (
    DistributedContext,
    all_gather_objects,
    all_reduce_sum,
    barrier,
    broadcast_buffers,
    setup_distributed,
    teardown_distributed,
)
from .losses import ForecastLoss
from .model.registry import build_model
from .train_log import RunLogger, write_metrics_csv

__all__ = ["train", "TrainResult", "seed_everything", "RESUMABLE_KEYS"]

#: Config keys a resumed run may change; any other difference from the checkpoint is an error.
RESUMABLE_KEYS = ("train.epochs", "train.patience", "train.num_workers", "train.device", "train.log_every",
                  "train.out_dir", "train.malloc_mmap_threshold_mb", "train.malloc_tcache", "train.malloc_hugepages",
                  "data.root",
                  "eval")  # fmt: skip


@dataclass
class TrainResult:
    """What a run produced.

    Attributes:
        out_dir (Path): the run folder. last_checkpoint (Path): ``last.pt``.
        best_checkpoint (Path | None): ``best.pt``, None before the first validation.
        history (list[dict]): one row per epoch, as in ``metrics.csv``.
        config (ExperimentConfig): the config with the model sizes of the data.
        stopped_early (bool): early stopping ended the run.
        model (nn.Module): the trained model of this process (not ``best.pt``'s weights).
    """

    out_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path | None
    history: list[dict[str, Any]]
    config: ExperimentConfig
    stopped_early: bool
    model: nn.Module


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, numpy's global generator and torch (CPU and CUDA)."""
    import random

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _process_seed(seed: int, rank: int) -> int:
    """A separate stream per process for what the model draws in training (Gumbel noise)."""
    return int(np.random.SeedSequence([seed, rank]).generate_state(1)[0])


def train(config: ExperimentConfig, *, resume: bool = False, progress: bool = True) -> TrainResult:
    """Train ``config``'s model; the same call works on one process and under ``torchrun``.

    Args:
        config (ExperimentConfig): the experiment; ``train.out_dir`` receives the run.
        resume (bool): continue the run in ``train.out_dir`` from its ``last.pt``.
        progress (bool): show progress bars (rank 0, on a terminal only).

    Returns:
        TrainResult: the checkpoints, the history and the resolved config.

    Raises:
        ConfigError: bad settings, missing data; ``out_dir`` already holds a run and ``resume`` is
            False. CheckpointError: ``resume`` without a readable ``last.pt``, or one made with
            another config. FloatingPointError: the loss became non-finite (``last.pt`` keeps the
            last good epoch).
    """
    context = setup_distributed(config.train.device)
    try:
        return _Run(config, context, resume, progress).run()
    finally:
        teardown_distributed(context)


class _Run:
    """One training run's state; :meth:`run` executes it."""

    def __init__(self, config: ExperimentConfig, ctx: DistributedContext, resume: bool, progress: bool) -> None:
        tc, self.ctx, self.progress = config.train, ctx, progress
        if tc.malloc_mmap_threshold_mb is not None and not map_large_blocks(tc.malloc_mmap_threshold_mb):
            warnings.warn("train.malloc_mmap_threshold_mb: not applied, the C library is not glibc", stacklevel=3)
        self.out = Path(tc.out_dir)
        self.last, self.best = self.out / "last.pt", self.out / "best.pt"
        state = None
        if resume:
            if not self.last.is_file():
                raise CheckpointError(f"resume: {self.last} does not exist; start the run without resume")
            state = read_checkpoint(self.last)
        elif self.last.exists():
            raise ConfigError(f"train.out_dir: {self.out} already holds a run ({self.last.name}); resume it "
                              "or choose another out_dir")  # fmt: skip
        if tc.batch_size % ctx.world_size:
            raise ConfigError(f"train.batch_size: {tc.batch_size} does not split over {ctx.world_size} processes")
        splits = build_datasets(config)
        self.config = config = fit_model_config(config, splits.train)
        if state is not None:
            # Through from_dict, a key the saved config predates takes its default instead of
            # counting as a difference.
            saved = ExperimentConfig.from_dict(state["config"]).to_dict()
            diffs = config_differences(saved, config.to_dict(), ignore=RESUMABLE_KEYS)
            if diffs:
                raise CheckpointError(f"resume: {self.last} was made with another config: {'; '.join(diffs)}")
        if len(splits.val) < ctx.world_size:
            raise ConfigError(f"data: {len(splits.val)} validation windows cannot serve {ctx.world_size} processes")
        seed_everything(tc.seed)  # the same initial weights on every process
        self.model = build_model(config).to(ctx.device)
        seed_everything(_process_seed(tc.seed, ctx.rank))
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        self.loss_fn = ForecastLoss(torch.tensor(config.model.arm_index)).to(ctx.device)
        self.epoch, self.step, self.wall = 0, 0, 0.0
        self.best_val, self.best_epoch, self.stopped_early = None, None, False
        self.history: list[dict[str, Any]] = []
        if state is not None:
            self._restore(state)
        self.net = self.model
        if ctx.distributed:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None,
                find_unused_parameters=tc.find_unused_parameters,
            )  # fmt: skip
        pin = ctx.device.type == "cuda"
        self.train_loader = make_loader(
            splits.train, tc.batch_size // ctx.world_size, shuffle=True, num_workers=tc.num_workers,
            distributed=True, drop_last=True, seed=tc.seed, pin_memory=pin, num_replicas=ctx.world_size,
            rank=ctx.rank,
        )  # fmt: skip
        if len(self.train_loader) == 0:
            raise ConfigError(f"train.batch_size: {tc.batch_size} exceeds the {len(splits.train)} training windows")
        shard = Subset(splits.val, range(ctx.rank, len(splits.val), ctx.world_size))  # no padding duplicates
        self.val_loader = make_loader(shard, config.eval.batch_size, num_workers=tc.num_workers, pin_memory=pin)

    def _restore(self, state: dict[str, Any]) -> None:
        try:
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.epoch, self.step, self.wall = int(state["epoch"]), int(state["step"]), float(state["wall_time_s"])
            self.best_val, self.best_epoch = state["best_val"], state["best_epoch"]
            self.stopped_early, self.history = bool(state["stopped_early"]), list(state["history"])
            states = state["rng"]
            if self.ctx.rank < len(states):  # another process count cannot replay the same draws
                restore_rng_state(states[self.ctx.rank])
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise CheckpointError(f"resume: {self.last} cannot be restored ({type(exc).__name__}: {exc})") from None

    # -- the loop ---------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        tc, ctx = self.config.train, self.ctx
        if ctx.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            save_config(self.config, self.out / "config.yaml")
            write_metrics_csv(self.history, self.out / "metrics.csv")
        barrier(ctx)
        log = RunLogger(self.out, ctx.is_main, self.progress)
        try:
            while self.epoch < tc.epochs and not self.stopped_early:
                start = time.perf_counter()
                terms = self._train_epoch(log)
                row: dict[str, Any] = {"epoch": self.epoch + 1, "step": self.step, **terms}
                improved = False
                if (self.epoch + 1) % tc.val_every == 0 or self.epoch + 1 == tc.epochs:
                    val = self._validate()
                    row.update({f"val/{k}": v for k, v in val.items()})
                    improved = self.best_val is None or val["total"] < self.best_val
                    if improved:
                        self.best_val, self.best_epoch = val["total"], self.epoch + 1
                self.epoch += 1
                self.wall += time.perf_counter() - start
                row.update(lr=self.optimizer.param_groups[0]["lr"], wall_time_s=self.wall)
                self.history.append(row)
                if tc.patience is not None and self.best_epoch is not None:
                    self.stopped_early = self.epoch - self.best_epoch >= tc.patience
                self._save(improved)
                log.epoch(row, tc.epochs)
        finally:
            log.close()
        best = self.best if self.best_epoch is not None else None
        return TrainResult(self.out, self.last, best, list(self.history), self.config, self.stopped_early,
                           self.model)  # fmt: skip

    def _train_epoch(self, log: RunLogger) -> dict[str, float]:
        tc = self.config.train
        set_loader_epoch(self.train_loader, self.epoch)
        total = len(self.train_loader)
        if tc.max_batches_per_epoch is not None:
            total = min(total, tc.max_batches_per_epoch)
        self.net.train()
        keys, sums = None, None
        with log.bar(total, self.epoch, tc.epochs) as bar:
            for i, batch in enumerate(self.train_loader):
                if i == total:
                    break
                batch = batch.to(self.ctx.device)
                terms = self.loss_fn(self.net(batch), batch)
                self.optimizer.zero_grad(set_to_none=True)
                terms["total"].backward()
                if tc.grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(self.model.parameters(), tc.grad_clip)
                self.optimizer.step()
                self.step += 1
                keys = keys or list(terms)
                values = torch.stack([terms[k].detach() for k in keys])
                sums = values if sums is None else sums + values
                if self.step % tc.log_every == 0:
                    log.step(bar, self.step, dict(zip(keys, (sums / (i + 1)).tolist(), strict=True)))
                bar.update()
        means = all_reduce_sum(sums / total, self.ctx) / self.ctx.world_size
        result = dict(zip((f"train/{k}" for k in keys), means.tolist(), strict=True))
        bad = [k for k, v in result.items() if not np.isfinite(v)]
        if bad:
            raise FloatingPointError(f"training loss: {bad} became non-finite in epoch {self.epoch + 1} (step "
                                     f"{self.step}); {self.last} keeps the last good epoch; lower train.lr or "
                                     "set train.grad_clip")  # fmt: skip
        return result

    @torch.no_grad()
    def _validate(self) -> dict[str, float]:
        broadcast_buffers(self.model, self.ctx)
        self.model.eval()
        keys, sums, count = None, None, 0
        for batch in self.val_loader:
            batch = batch.to(self.ctx.device)
            terms = self.loss_fn(self.model(batch), batch)
            keys = keys or list(terms)
            values = torch.stack([terms[k] for k in keys]) * batch.batch_size
            sums = values if sums is None else sums + values
            count += batch.batch_size
        self.model.train()
        reduced = all_reduce_sum(torch.cat([sums, sums.new_tensor([count])]), self.ctx)
        return dict(zip(keys, (reduced[:-1] / reduced[-1]).tolist(), strict=True))

    def _save(self, improved: bool) -> None:
        broadcast_buffers(self.model, self.ctx)
        rng = all_gather_objects(capture_rng_state(), self.ctx)
        if self.ctx.is_main:
            state = {
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "epoch": self.epoch, "step": self.step, "best_val": self.best_val,
                "best_epoch": self.best_epoch, "stopped_early": self.stopped_early,
                "epochs_since_best": None if self.best_epoch is None else self.epoch - self.best_epoch,
                "history": self.history, "wall_time_s": self.wall, "world_size": self.ctx.world_size,
                "config": self.config.to_dict(), "rng": rng,
            }  # fmt: skip
            if improved:  # best first: a stop in between leaves last.pt behind best.pt, never ahead
                save_checkpoint(state, self.best)
            save_checkpoint(state, self.last)
            write_metrics_csv(self.history, self.out / "metrics.csv")
        barrier(self.ctx)
