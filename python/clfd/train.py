"""One trainer for every method (CLfD, TCN, CMC, TCC: :mod:`clfd.methods`): ``clfd train`` or
``python -m clfd.train``.

Read it top to bottom: the flags (the settings are :class:`clfd.config.TrainConfig`), devices,
the networks and losses, the run directory, then :func:`train`, which builds the encoder, its
loss and the optimiser, resumes from ``last.pt`` when there is one, and loops over epochs.
Every ``eval_every`` epochs it computes the validation alignment error (Rust kernels, on
L2-normalised embeddings for every method: :func:`clfd.evaluate.alignment_error`, through the
same :class:`clfd.embed.Encoder` evaluation uses), appends a row to
``metrics.jsonl`` and writes ``best.pt`` when the error is the lowest of the trained epochs so
far (the paper reports the lowest value; the untrained epoch 0 is logged but never best), then
``last.pt``. A kill at any moment leaves a directory that resumes consistently: rows after the
checkpointed epoch are dropped and redone.

A run directory holds::

    config.json     the resolved config: the cameras and image size used, the data set's
                    resolution (a rerun with other settings is refused)
    metrics.jsonl   epoch, loss, val alignment error (normalised, and raw), images/s, wall time
    last.pt         everything needed to resume: a killed run continues where it stopped
    best.pt         the checkpoint with the lowest validation alignment error
    tensorboard/    the same scalars, learning rate and embedding projections (clfd.board)

Runs under ``torchrun --nproc-per-node N`` (DistributedDataParallel: NCCL on GPUs, gloo on
CPUs); the global batch is ``N * batch_size`` and training matches one process with it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

import clfd
from clfd import flags, rundir
from clfd.board import TrainBoard, val_projection
from clfd.config import TrainConfig, load_config
from clfd.data import DemoStore, check_generator
from clfd.embed import Encoder, device_named, read_checkpoint, resolve_bf16
from clfd.encoders import build_encoder
from clfd.evaluate import alignment_error
from clfd.methods import METHODS
from clfd.methods.base import pair_plan
from clfd.sampling import FrameIndex, Preprocess, identity_collate

__all__ = ["TrainResult", "add_arguments", "run", "train"]

# Settings that may change when a run is resumed (the rest must match the run's config.json).
RESUMABLE_CHANGES = {"epochs", "progress", "workers", "out", "device", "tensorboard"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``clfd train``'s flags: ``--config FILE``, then one per :class:`TrainConfig` field; a
    flag left unset keeps the file's value (:mod:`clfd.flags`)."""
    parser.add_argument("--config", default=None, help="TOML/JSON/YAML file of settings")
    flags.add_arguments(parser, TrainConfig)


# ----------------------------------------------------------------------------------------------
# Devices, precision, processes


def resolve_device(config: TrainConfig) -> torch.device:
    return device_named(config.device)


def prepare_for_training(
    trainable: nn.Module, device: torch.device, bf16: bool, lr: float
) -> tuple[torch.optim.Optimizer, bool]:
    """Moves ``trainable`` to ``device`` in the memory layout its kernels want and makes its
    Adam; returns it and whether inputs must be channels_last too. channels_last pays with
    bf16 (oneDNN's AMX kernels) and on GPUs; the fused Adam updates every parameter in one
    kernel (1.1x per training step for ResNet18 at 64 px on 2 CPU cores)."""
    channels_last = bf16 or device.type == "cuda"
    trainable.to(device)
    if channels_last:
        trainable.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    return torch.optim.Adam(trainable.parameters(), lr=lr, fused=True), channels_last


def _init_distributed(device: torch.device) -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


# ----------------------------------------------------------------------------------------------
# What the optimiser trains


class Trainable(nn.Module):
    """What the optimiser trains: the encoder and the method's head (CLfD's projection head;
    none for the others). One forward returns ``(h, z)`` so that DistributedDataParallel sees
    every parameter used."""

    def __init__(self, encoder: nn.Module, head: nn.Module | None) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = head

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self.encoder(images)
        return h, (self.head(h) if self.head is not None else None)


# ----------------------------------------------------------------------------------------------
# The run directory: config.json, metrics.jsonl, checkpoints


def _check_resumable(run_dir: pathlib.Path, config: TrainConfig, store: DemoStore) -> None:
    """Refuses ``run_dir`` if it holds a run of other settings than (resolved) ``config``."""
    saved_path = run_dir / "config.json"
    if not saved_path.exists():
        return
    saved = rundir.read_json(saved_path)
    # A setting added after the run was made is absent from its config.json: it ran with the
    # default (so a run from before TCC's settings existed still resumes); one since removed
    # is ignored. A run from before config.json recorded resolved values has [] and 0 where
    # this one has what they meant, and one from before #17 flat keys (cmc_negatives). Only
    # the run's method's settings count: the flat view names them as the flags do.
    theirs = TrainConfig.from_dict(saved, strict=False).resolved(store).flat()
    rundir.refuse_other_settings(
        run_dir, "a run", theirs, config.flat(), may_change=RESUMABLE_CHANGES
    )


def _save_atomically(state: dict[str, Any], path: pathlib.Path) -> None:
    """Write to a temporary file, fsync, then rename: a kill never leaves a half checkpoint."""
    tmp = path.with_name(path.name + ".partial")
    try:
        with rundir.writing(path, "the previous checkpoint is intact: free space and rerun"):
            with rundir.open_new(tmp) as f:
                torch.save(state, f)
                f.flush()
                os.fsync(f.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def _read_history(run_dir: pathlib.Path, upto_epoch: int) -> list[dict[str, Any]]:
    """The log rows up to the checkpointed epoch; rows a killed run wrote after it go."""
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    rows = []
    for line in rundir.read_text(path).splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
        if not isinstance(row, dict) or not isinstance(row.get("epoch"), int):
            raise clfd.DataError(f"{path} has a line that is not a clfd log row: {line[:80]!r}")
        if row["epoch"] <= upto_epoch:
            rows.append(row)
    rundir.write_text(path, "".join(json.dumps(r) + "\n" for r in rows))
    return rows


# ----------------------------------------------------------------------------------------------
# Training


@dataclass
class TrainResult:
    run_dir: pathlib.Path
    best_alignment_error: float
    best_epoch: int
    epochs: int
    history: list[dict[str, Any]]


def train(config: TrainConfig) -> TrainResult:
    """Trains (or resumes) one run; returns its best validation alignment error. The run
    directory is held while it trains (:func:`clfd.rundir.exclusive`): a second ``clfd
    train`` on it is refused."""
    config.validate()
    if int(os.environ.get("RANK", "0")) != 0:  # DDP: rank 0 writes, and holds the directory
        return _train(config)
    with rundir.exclusive(config.run_dir(), "clfd train"):
        return _train(config)


def _train(config: TrainConfig) -> TrainResult:
    device = resolve_device(config)
    rank, world = _init_distributed(device)
    bf16 = resolve_bf16(config.precision, device)
    run_dir = config.run_dir()
    store = DemoStore(config.data)
    check_generator(store)
    config = config.resolved(store)  # what config.json records and checkpoints carry
    cameras, eval_cameras = config.cameras, config.eval_cameras
    missing = sorted(set(cameras + eval_cameras) - set(store.cameras))
    if missing:
        raise clfd.InvalidInputError(
            f"{config.data} has no camera {', '.join(missing)} (it has {', '.join(store.cameras)})"
        )

    # Everything that can refuse the run does so before anything is written: a refused run
    # must not leave a config.json that then refuses the corrected rerun as "other settings".
    frames = FrameIndex(store, "train")
    FrameIndex(store, "val")  # validation and best.pt need val demos
    preprocess = Preprocess(
        config.image_size,
        config.normalization,
        augment=config.augment,
        crop_scale=config.augment_crop_scale,
        jitter=config.augment_jitter,
    )
    samples = len(pair_plan(config, frames, cameras, 1).shard(rank, world, config.batch_size))
    if samples < config.batch_size:
        raise clfd.InvalidInputError(
            f"the training split has {samples} samples per epoch at frame stride "
            f"{config.frame_stride}, fewer than one batch of {config.batch_size} (x{world} "
            "processes): lower --batch-size"
        )
    torch.manual_seed(config.seed)
    encoder = build_encoder(
        config.encoder, embedding_dim=config.embedding_dim, weights=config.weights or None
    )
    if rank == 0:
        _check_resumable(run_dir, config, store)
        run_dir.mkdir(parents=True, exist_ok=True)
        rundir.write_json(run_dir / "config.json", config.record())

    method = METHODS[config.method](config, cameras, frames)
    trainable = Trainable(encoder, method.head)
    optimizer, channels_last = prepare_for_training(trainable, device, bf16, config.lr)
    validation = Encoder(encoder, config, bf16=bf16)  # the encoder in training, as evaluated

    start_epoch, best_error, best_epoch, history = 0, math.inf, -1, []
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    if last_path.exists():
        state = read_checkpoint(last_path)
        try:
            encoder.load_state_dict(state["encoder"])
            if trainable.head is not None:
                trainable.head.load_state_dict(state["head"])
            optimizer.load_state_dict(state["optimizer"])
            method.load_state(state)
            torch.set_rng_state(state["torch_rng"])
            start_epoch, best_error = int(state["epoch"]), float(state["best"])
            best_epoch = int(state["best_epoch"])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise clfd.DataError(
                f"{last_path} is not a checkpoint of this run ({rundir.one_line(e)})"
            ) from None
        history = _read_history(run_dir, upto_epoch=start_epoch)
    elif rank == 0:  # a fresh run: a log left without its checkpoint is stale (or planted)
        rundir.write_text(run_dir / "metrics.jsonl", "")
    if not last_path.exists():
        method.start(lambda: Encoder(encoder, config).embed_demos(store, frames.demos, cameras))
    method.to(device)

    model: nn.Module = trainable
    if world > 1 and device.type == "cuda":
        # Batch statistics over the global batch, as one process would compute them (the
        # converted layers keep the same parameters, so the optimizer stays valid). CPUs
        # have no SyncBatchNorm: there each process normalises over its own slice.
        nn.SyncBatchNorm.convert_sync_batchnorm(trainable)
    if world > 1:
        model = nn.parallel.DistributedDataParallel(
            trainable, device_ids=[device.index] if device.type == "cuda" else None
        )

    board = TrainBoard(
        run_dir / "tensorboard",
        enabled=config.tensorboard and rank == 0,
        purge_step=start_epoch + 1 if start_epoch else 0,
        last_epoch=config.epochs,
        projection=val_projection(validation, store, eval_cameras),
    )

    def log(row: dict[str, Any]) -> None:
        history.append(row)
        if rank == 0:
            with open(run_dir / "metrics.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
            board.epoch(row, optimizer.param_groups[0]["lr"])
            # One line per logged epoch, with or without progress bars.
            ae = row.get("val_alignment_error")
            done = (  # epoch 0 is the untrained encoder: no loss, no speed to tell (#31)
                "untrained"
                if row["epoch"] == 0
                else f"loss {row.get('loss', float('nan')):.4f}, "
                f"{row.get('images_per_s', 0):.0f} img/s"
            )
            print(
                f"[{config.method}/{config.encoder} s{config.seed}] epoch {row['epoch']}: "
                f"{done}, val AE {ae if ae is None else f'{ae:.2f} %'}",
                file=sys.stderr,
            )

    def checkpoint(epoch: int) -> None:
        if rank != 0:
            return
        state = {
            "clfd_version": clfd.__version__,
            "config": config.record(),
            "epoch": epoch,
            "encoder": encoder.state_dict(),
            "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "best": best_error,
            "best_epoch": best_epoch,
            "cameras": cameras,
        }
        # Only the method's own parts (checkpoints before #17 had None for the others).
        if trainable.head is not None:
            state["head"] = trainable.head.state_dict()
        state.update(method.state())
        # best.pt first: a kill between the two writes resumes from the older last.pt and
        # redoes this epoch (deterministically), so best.pt is never older than the log says.
        if best_epoch == epoch:
            _save_atomically(state, best_path)
        _save_atomically(state, last_path)

    started = time.perf_counter() - (history[-1]["wall_s"] if history else 0.0)
    if rank == 0:
        for leftover in run_dir.glob("*.pt.partial"):  # a write a kill interrupted
            leftover.unlink()
        if start_epoch == 0:  # rows of a run killed before its first checkpoint
            (run_dir / "metrics.jsonl").unlink(missing_ok=True)
    if start_epoch == 0 and rank == 0:
        # The untrained encoder's error: the baseline every run improves on (never "best").
        errors = alignment_error(validation, store, eval_cameras, "val")
        log(
            {
                "epoch": 0,
                "val_alignment_error": errors["normalised"],
                "val_alignment_error_raw": errors["raw"],
                "wall_s": time.perf_counter() - started,
            }
        )
        checkpoint(0)
    if world > 1:
        dist.barrier()

    for epoch in range(start_epoch + 1, config.epochs + 1):
        dataset, batch_list = method.epoch_batches(store, preprocess, epoch, rank, world)
        if not batch_list:
            raise clfd.InvalidInputError(
                f"the training split has {len(dataset)} samples per epoch, fewer than one batch "
                f"of {config.batch_size} (x{world} processes): lower --batch-size"
            )
        loader = torch.utils.data.DataLoader(
            dataset,
            batch_sampler=batch_list,
            collate_fn=identity_collate,
            num_workers=config.workers,
            persistent_workers=False,
        )
        model.train()
        losses, images, epoch_start = [], 0, time.perf_counter()
        bar = tqdm(
            loader,
            desc=f"{config.method}/{config.encoder} epoch {epoch}/{config.epochs}",
            disable=not config.progress or rank != 0,
            leave=False,
        )
        for batch in bar:
            x, n = method.images(batch)
            x = x.to(device, non_blocking=True)
            if channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                h, z = model(x)
            loss = method.loss(h.float(), None if z is None else z.float(), n, batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"loss became {loss.item()} at epoch {epoch}; last good checkpoint: "
                    f"{last_path} (try a lower --lr)"
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
            images += x.shape[0] * world
            rate = images / (time.perf_counter() - epoch_start)
            bar.set_postfix(loss=f"{losses[-1]:.4f}", img_s=f"{rate:.0f}")
        epoch_seconds = time.perf_counter() - epoch_start
        if epoch % config.eval_every == 0 or epoch == config.epochs:
            mean_loss = torch.tensor(float(np.mean(losses)), dtype=torch.float64)
            if world > 1:  # each rank's mean over its slices; ranks run equal batch counts
                dist.all_reduce(mean_loss)
                mean_loss /= world
            row: dict[str, Any] = {
                "epoch": epoch,
                "loss": float(mean_loss),
                "images_per_s": images / epoch_seconds,
            }
            if rank == 0:
                errors = alignment_error(validation, store, eval_cameras, "val")
                row["val_alignment_error"] = errors["normalised"]
                row["val_alignment_error_raw"] = errors["raw"]
                if errors["normalised"] < best_error:
                    best_error, best_epoch = errors["normalised"], epoch
                row["wall_s"] = time.perf_counter() - started
                log(row)  # before the checkpoint: a resume drops rows past the checkpoint
                checkpoint(epoch)
            if world > 1:
                dist.barrier()
    board.close()
    return TrainResult(run_dir, best_error, best_epoch, config.epochs, history)


def run(args: argparse.Namespace) -> int:
    """Trains (or resumes) one encoder: CLfD, TCN, CMC or TCC (see clfd train -h)."""
    config = load_config(args.config, flags.given(args, TrainConfig))
    result = train(config)
    if int(os.environ.get("RANK", "0")) == 0:
        print(
            f"{result.run_dir}: best val alignment error {result.best_alignment_error:.2f} % "
            f"at epoch {result.best_epoch} (best.pt); last.pt after epoch {result.epochs}"
        )
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":  # python -m clfd.train, as torchrun runs it
    parser = argparse.ArgumentParser(prog="clfd train", description=run.__doc__)
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
