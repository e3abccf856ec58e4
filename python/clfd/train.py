"""One trainer for CLfD, TCN, CMC and TCC: ``clfd train`` or ``python -m clfd.train``.

Read it top to bottom: the config, the run directory, then :func:`train`, which builds the
encoder, its loss and the optimiser, resumes from ``last.pt`` when there is one, and loops over
epochs. Every ``eval_every`` epochs it computes the validation alignment error (Rust kernels,
on L2-normalised embeddings for every method: see :func:`validation_error`), appends a row to
``metrics.jsonl`` and writes ``best.pt`` when the error is the lowest of the trained epochs so
far (the paper reports the lowest value; the untrained epoch 0 is logged but never best), then
``last.pt``. A kill at any moment leaves a directory that resumes consistently: rows after the
checkpointed epoch are dropped and redone.

A run directory holds::

    config.json     the resolved config (a rerun with other settings is refused)
    metrics.jsonl   epoch, loss, val alignment error (normalised, and raw), images/s, wall time
    last.pt         everything needed to resume: a killed run continues where it stopped
    best.pt         the checkpoint with the lowest validation alignment error
    tensorboard/    the same scalars, learning rate and embedding projections (clfd.board)

Runs under ``torchrun --nproc-per-node N`` (DistributedDataParallel: NCCL on GPUs, gloo on
CPUs); the global batch is ``N * batch_size`` and training matches one process with it.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import math
import os
import pathlib
import pickle
import shutil
import sys
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

import clfd
from clfd import metrics
from clfd.board import TrainBoard, val_projection
from clfd.data import DemoStore
from clfd.datasets import (
    EpochPlan,
    FrameIndex,
    Preprocess,
    SequenceBatches,
    SequencePlan,
    ViewPairs,
    batches,
    identity_collate,
)
from clfd.encoders import ENCODERS, ProjectionHead, build_encoder
from clfd.losses import CMCLoss, nt_xent, tcc_loss, triplet_loss

__all__ = ["METHODS", "TrainConfig", "embed_frames", "load_checkpoint", "load_config", "train"]

METHODS = ("clfd", "tcn", "cmc", "tcc")


@dataclass
class TrainConfig:
    """Every setting of a training run; each is also a command-line flag (``--batch-size``)."""

    method: str = "clfd"  # clfd | tcn | cmc | tcc
    encoder: str = "resnet18"  # resnet18 | tcn
    data: str = ""  # demo store directory
    out: str = ""  # run directory (default runs/<method>-<encoder>-s<seed>)
    cameras: list[str] = field(default_factory=list)  # training cameras; empty = all
    eval_cameras: list[str] = field(default_factory=list)  # empty = the training cameras
    image_size: int = 0  # encoder input side; 0 = the store's resolution
    embedding_dim: int = 32
    batch_size: int = 32  # per process
    epochs: int = 100
    lr: float = 3e-4
    seed: int = 0
    weights: str = ""  # local torchvision backbone weights (ImageNet); empty = random init
    normalization: str = "imagenet"  # imagenet | centered | unit
    augment: bool = False
    frame_stride: int = 1  # train on every n-th step per epoch (offset drawn per epoch)
    temperature: float = 0.5  # CLfD NT-Xent
    projection_dim: int = 64  # CLfD projection head output
    margin: float = 0.2  # TCN triplet margin
    triplet_normalize: bool = True  # TCN: L2-normalise before the triplet loss
    negative: str = "random"  # TCN negatives: random (CLfD paper) | window (multi-view TCN)
    negative_window: int = 10
    cmc_negatives: int = 1024
    cmc_temperature: float = 0.07
    cmc_momentum: float = 0.5
    tcc_frames: int = 16  # TCC: frames per sequence (a batch holds 2*batch_size/tcc_frames)
    tcc_temperature: float = 0.1  # TCC softmax temperature (its authors' value)
    tcc_variance_lambda: float = 0.001  # TCC: weight of log variance (its authors' value)
    eval_every: int = 1  # epochs between validation, checkpoints and log rows
    precision: str = "auto"  # auto | fp32 | bf16 (auto: bf16 on GPUs and AMX/AVX512-BF16 CPUs)
    device: str = "auto"  # auto | cpu | cuda
    workers: int = 0  # DataLoader worker processes
    progress: bool = True
    tensorboard: bool = True  # also log to <out>/tensorboard (metrics.jsonl is always written)

    def validate(self) -> None:
        choices = {
            "method": METHODS,
            "encoder": ENCODERS,
            "precision": ("auto", "fp32", "bf16"),
            "negative": ("random", "window"),
            "device": ("auto", "cpu", "cuda"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise clfd.InvalidInputError(
                    f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )
        if not self.data:
            raise clfd.InvalidInputError(
                "no data set: pass --data DIR (a directory clfd gen-demos wrote)"
            )
        for name in ("batch_size", "epochs", "eval_every", "embedding_dim", "frame_stride"):
            if getattr(self, name) < 1:
                raise clfd.InvalidInputError(
                    f"{name} must be at least 1, got {getattr(self, name)}"
                )
        for name in ("lr", "temperature", "cmc_temperature", "tcc_temperature"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):  # temperature 0 gave a NaN loss
                raise clfd.InvalidInputError(f"{name} must be a positive number, got {value}")
        if self.tcc_frames < 2 or not (self.tcc_variance_lambda >= 0):
            raise clfd.InvalidInputError(
                "tcc_frames must be at least 2 and tcc_variance_lambda not negative; got "
                f"{self.tcc_frames}, {self.tcc_variance_lambda}"
            )
        if not 0 <= self.cmc_momentum < 1:
            raise clfd.InvalidInputError(f"cmc_momentum must be in [0, 1), got {self.cmc_momentum}")
        if self.cmc_negatives < 1 or self.margin < 0 or self.image_size < 0:
            raise clfd.InvalidInputError(
                "cmc_negatives must be at least 1, margin and image_size not negative; got "
                f"{self.cmc_negatives}, {self.margin}, {self.image_size}"
            )

    def run_dir(self) -> pathlib.Path:
        return pathlib.Path(self.out or f"runs/{self.method}-{self.encoder}-s{self.seed}")


# Settings that may change when a run is resumed (the rest must match the run's config.json).
RESUMABLE_CHANGES = {"epochs", "progress", "workers", "out", "device", "tensorboard"}


def load_config(path: str | os.PathLike[str] | None, overrides: dict[str, Any]) -> TrainConfig:
    """A config from a TOML, JSON or YAML file (flat keys as in :class:`TrainConfig`), then
    ``overrides`` on top. Unknown keys are errors, so typos do not pass silently."""
    values: dict[str, Any] = {}
    if path:
        text = pathlib.Path(path).read_bytes()
        suffix = pathlib.Path(path).suffix.lower()
        if suffix == ".toml":
            values = tomllib.loads(text.decode())
        elif suffix == ".json":
            values = json.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml  # optional: pip install pyyaml

            values = yaml.safe_load(text) or {}
        else:
            raise clfd.InvalidInputError(f"config {path}: use a .toml, .json or .yaml file")
    values.update({k: v for k, v in overrides.items() if v is not None})
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise clfd.InvalidInputError(f"unknown config keys: {', '.join(unknown)}")
    config = TrainConfig(**values)
    config.validate()
    return config


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`TrainConfig` field; an unset flag leaves the file's value."""
    parser.add_argument("--config", default=None, help="TOML/JSON/YAML file of settings")
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else "[]"
        if f.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None)
        elif f.type == "list[str]":
            parser.add_argument(
                flag,
                default=None,
                type=lambda s: [c for c in s.split(",") if c],
                help=f"comma-separated (default: {default or 'all'})",
            )
        else:
            kind = {"int": int, "float": float}.get(str(f.type), str)
            parser.add_argument(flag, type=kind, default=None, help=f"(default: {default})")


def overrides_from(args: argparse.Namespace) -> dict[str, Any]:
    return {f.name: getattr(args, f.name, None) for f in dataclasses.fields(TrainConfig)}


# ----------------------------------------------------------------------------------------------
# Devices, precision, processes


def _cpu_has_fast_bf16() -> bool:
    try:
        flags = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_device(config: TrainConfig) -> torch.device:
    if config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise clfd.InvalidInputError("device cuda was asked for, but torch sees no CUDA GPU")
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def resolve_bf16(config: TrainConfig, device: torch.device) -> bool:
    """bf16 autocast pays only with hardware support: on a CPU without AMX or AVX512-BF16
    (our Zen 1 machines) it makes ResNet18 ~8x slower, so ``auto`` leaves it off there."""
    if config.precision == "auto":
        if device.type == "cuda":
            return torch.cuda.is_bf16_supported()
        return _cpu_has_fast_bf16()
    return config.precision == "bf16"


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
# Checkpoints


def _save_atomically(state: dict[str, Any], path: pathlib.Path) -> None:
    """Write to a temporary file, fsync, then rename: a kill never leaves a half checkpoint."""
    tmp = path.with_name(path.name + ".partial")
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
    except (OSError, RuntimeError) as e:
        tmp.unlink(missing_ok=True)
        # A full disk surfaces from torch as "[enforce fail at inline_container.cc] unexpected
        # pos": say what it is.
        free = shutil.disk_usage(path.parent).free
        if isinstance(e, OSError) and e.errno == errno.ENOSPC or free < 64 << 20:
            raise OSError(
                errno.ENOSPC,
                f"the disk is full writing {path} ({free >> 20} MiB free); the previous "
                "checkpoint is intact: free space and rerun to resume",
            ) from None
        raise
    os.replace(tmp, path)


def _read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint's contents. Checkpoints are shared between people, so they are read with
    ``weights_only=True``: tensors and plain data only (the config is a dict of plain values),
    and a pickle that would build any other object, or run code, is refused."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except pickle.UnpicklingError as e:
        raise clfd.DataError(
            f"checkpoint {os.fspath(path)} holds objects other than tensors and plain data; "
            f"refused without running them (a clfd checkpoint never does): {e}"
        ) from None
    except Exception as e:  # torch raises several types for truncated or foreign files
        raise clfd.DataError(f"checkpoint {os.fspath(path)} is unreadable ({e})") from None
    if not isinstance(state, dict) or "encoder" not in state or "config" not in state:
        raise clfd.DataError(f"checkpoint {os.fspath(path)} is not a clfd training checkpoint")
    return state


def load_checkpoint(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[nn.Module, TrainConfig]:
    """The trained encoder (in eval mode) and the config it was trained with.

    Raises:
        FileNotFoundError: no such file.
        DataError: the file is truncated, corrupt or not a clfd checkpoint.
    """
    state = _read_checkpoint(path)
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(state["config"]) - known)
    if unknown:
        raise clfd.DataError(
            f"checkpoint {os.fspath(path)} has config keys this clfd does not know "
            f"({', '.join(unknown)}): made by another version ({state.get('clfd_version')})?"
        )
    config = TrainConfig(**state["config"])
    encoder = build_encoder(config.encoder, embedding_dim=config.embedding_dim)
    try:
        encoder.load_state_dict(state["encoder"])
    except (RuntimeError, KeyError) as e:
        raise clfd.DataError(
            f"checkpoint {os.fspath(path)}: its weights do not fit a {config.encoder} encoder "
            f"of {config.embedding_dim}-d embeddings ({str(e).splitlines()[0]})"
        ) from None
    return encoder.to(device).eval(), config


# ----------------------------------------------------------------------------------------------
# Embedding frames (validation, `clfd embed`, evaluation and RL use this)


@torch.inference_mode()
def embed_frames(
    encoder: nn.Module,
    store: DemoStore,
    preprocess: Preprocess,
    demos: Sequence[int],
    cameras: Sequence[str],
    *,
    batch_size: int = 128,
    bf16: bool = False,
    progress: bool = False,
) -> list[list[np.ndarray]]:
    """``out[d][c]``: the ``L_d x D`` float32 embeddings of every step of ``demos[d]`` seen from
    ``cameras[c]`` (positions in ``store.demos()``)."""
    device = next(encoder.parameters()).device
    infos = store.demos()
    steps = [infos[d]["steps"] for d in demos]
    requests = [(d, s, c) for d in demos for c in cameras for s in range(infos[d]["steps"])]
    chunks = []
    for start in tqdm(
        range(0, len(requests), batch_size), desc="embed", disable=not progress, leave=False
    ):
        part = requests[start : start + batch_size]
        frames = store.read_batch([r[0] for r in part], [r[1] for r in part], [r[2] for r in part])
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            chunks.append(encoder(preprocess(frames).to(device)).float().cpu().numpy())
    flat = np.concatenate(chunks)
    result, offset = [], 0
    for n in steps:
        result.append([flat[offset + k * n : offset + (k + 1) * n] for k in range(len(cameras))])
        offset += n * len(cameras)
    return result


def unit_rows(embeddings: list[list[np.ndarray]]) -> list[list[np.ndarray]]:
    """The same nested embeddings, each row L2-normalised (zero rows stay zero)."""
    return [
        [v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12) for v in views]
        for views in embeddings
    ]


def alignment_errors(embeddings: list[list[np.ndarray]]) -> dict[str, float]:
    """Alignment error (percent) over every ordered camera pair of every demo, in the two
    geometries: ``normalised`` (the rule for every method: nearest neighbours of L2-normalised
    embeddings, i.e. by cosine similarity, the geometry all three losses train in) and ``raw``."""
    return {
        "normalised": float(metrics.alignment_error_set(unit_rows(embeddings))),
        "raw": float(metrics.alignment_error_set(embeddings)),
    }


def validation_error(
    encoder: nn.Module,
    store: DemoStore,
    preprocess: Preprocess,
    split: str,
    cameras: Sequence[str],
    *,
    bf16: bool,
) -> dict[str, float]:
    """:func:`alignment_errors` of every demo of ``split``."""
    was_training = encoder.training
    encoder.eval()
    demos = FrameIndex(store, split).demos
    embeddings = embed_frames(encoder, store, preprocess, demos, cameras, bf16=bf16)
    encoder.train(was_training)
    return alignment_errors(embeddings)


# ----------------------------------------------------------------------------------------------
# Training


@dataclass
class TrainResult:
    run_dir: pathlib.Path
    best_alignment_error: float
    best_epoch: int
    epochs: int
    history: list[dict[str, Any]]


def _check_resumable(run_dir: pathlib.Path, config: TrainConfig) -> None:
    saved_path = run_dir / "config.json"
    if not saved_path.exists():
        return
    try:
        saved = json.loads(saved_path.read_text())
    except json.JSONDecodeError as e:
        raise clfd.DataError(f"{saved_path} is unreadable ({e})") from None
    mine = dataclasses.asdict(config)
    # A setting added after the run was made is absent from its config.json: it ran with the
    # default (so a run from before TCC's settings existed still resumes).
    defaults = dataclasses.asdict(TrainConfig())
    changed = {
        k: (saved.get(k, defaults[k]), v)
        for k, v in mine.items()
        if k not in RESUMABLE_CHANGES and saved.get(k, defaults[k]) != v
    }
    if changed:
        detail = ", ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in changed.items())
        raise clfd.DataError(
            f"{run_dir} holds a run with other settings ({detail}); use another --out "
            "or delete the directory"
        )


def train(config: TrainConfig) -> TrainResult:
    """Trains (or resumes) one run; returns its best validation alignment error."""
    config.validate()
    device = resolve_device(config)
    rank, world = _init_distributed(device)
    bf16 = resolve_bf16(config, device)
    run_dir = config.run_dir()
    store = DemoStore(config.data)
    cameras = list(config.cameras or store.cameras)
    eval_cameras = list(config.eval_cameras or cameras)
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
        config.image_size or store.width, config.normalization, augment=config.augment
    )
    eval_preprocess = Preprocess(config.image_size or store.width, config.normalization)
    first_plan = _epoch_plan(config, frames, cameras, 1).shard(rank, world, config.batch_size)
    if len(first_plan) < config.batch_size:
        raise clfd.InvalidInputError(
            f"the training split has {len(first_plan)} samples per epoch at frame stride "
            f"{config.frame_stride}, fewer than one batch of {config.batch_size} (x{world} "
            "processes): lower --batch-size"
        )
    torch.manual_seed(config.seed)
    encoder = build_encoder(
        config.encoder, embedding_dim=config.embedding_dim, weights=config.weights or None
    )
    if rank == 0:
        _check_resumable(run_dir, config)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))

    head = ProjectionHead(config.embedding_dim, config.projection_dim)
    cmc = None
    if config.method == "cmc":
        cmc = CMCLoss(
            len(cameras),
            len(frames),
            config.embedding_dim,
            negatives=config.cmc_negatives,
            temperature=config.cmc_temperature,
            momentum=config.cmc_momentum,
            seed=config.seed,
        )
    trainable = Trainable(encoder, head if config.method == "clfd" else None)
    optimizer, channels_last = prepare_for_training(trainable, device, bf16, config.lr)

    start_epoch, best_error, best_epoch, history = 0, math.inf, -1, []
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    if last_path.exists():
        state = _read_checkpoint(last_path)
        encoder.load_state_dict(state["encoder"])
        if trainable.head is not None:
            trainable.head.load_state_dict(state["head"])
        optimizer.load_state_dict(state["optimizer"])
        if cmc is not None:
            cmc.load_state_dict(state["cmc"])
            cmc.sampler.set_state(state["cmc_sampler"])
        torch.set_rng_state(state["torch_rng"])
        start_epoch, best_error, best_epoch = state["epoch"], state["best"], state["best_epoch"]
        history = _read_history(run_dir, upto_epoch=start_epoch)
    elif cmc is not None:
        # A bank entry is written only when its (camera, step) is sampled: at small budgets most
        # stay at their random start and CMC learns nothing. Start from the untrained encoder's
        # embeddings instead (the reference CMC starts random but trains for hundreds of epochs).
        cmc.fill(embed_frames(encoder.eval(), store, eval_preprocess, frames.demos, cameras))
        encoder.train()
    if cmc is not None:
        cmc.to(device)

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
        projection=val_projection(encoder, store, eval_preprocess, eval_cameras, bf16=bf16),
    )

    def log(row: dict[str, Any]) -> None:
        history.append(row)
        if rank == 0:
            with open(run_dir / "metrics.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
            board.epoch(row, optimizer.param_groups[0]["lr"])
        if config.progress and rank == 0:
            ae = row.get("val_alignment_error")
            print(
                f"[{config.method}/{config.encoder} s{config.seed}] epoch {row['epoch']}: "
                f"loss {row.get('loss', float('nan')):.4f}, val AE "
                f"{ae if ae is None else f'{ae:.2f} %'}, {row.get('images_per_s', 0):.0f} img/s",
                file=sys.stderr,
            )

    def checkpoint(epoch: int) -> None:
        if rank != 0:
            return
        state = {
            "clfd_version": clfd.__version__,
            "config": dataclasses.asdict(config),
            "epoch": epoch,
            "encoder": encoder.state_dict(),
            "head": trainable.head.state_dict() if trainable.head is not None else None,
            "optimizer": optimizer.state_dict(),
            "cmc": cmc.state_dict() if cmc is not None else None,
            "cmc_sampler": cmc.sampler.get_state() if cmc is not None else None,
            "torch_rng": torch.get_rng_state(),
            "best": best_error,
            "best_epoch": best_epoch,
            "cameras": cameras,
        }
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
        errors = validation_error(encoder, store, eval_preprocess, "val", eval_cameras, bf16=bf16)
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
        plan = _epoch_plan(config, frames, cameras, epoch).shard(rank, world, config.batch_size)
        dataset: ViewPairs | SequenceBatches
        if config.method == "tcc":
            # One budget: as many batches as the pair methods run, of about as many images.
            tcc_plan = _sequence_plan(config, frames, cameras, epoch, len(plan), world)
            dataset = SequenceBatches(
                store, tcc_plan.shard(rank, world), preprocess, seed=config.seed + epoch
            )
            batch_list = [[b] for b in range(len(dataset))]
        else:
            dataset = ViewPairs(
                store,
                plan,
                preprocess,
                with_negative=config.method == "tcn",
                seed=config.seed + epoch,
            )
            batch_list = batches(dataset, config.batch_size)
        if not batch_list:
            raise clfd.InvalidInputError(
                f"the training split has {len(plan)} samples per epoch, fewer than one batch "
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
            if config.method == "tcc":
                x = batch["images"].to(device, non_blocking=True)
                n = 0
            else:
                views = ["anchor", "positive"] + (["negative"] if config.method == "tcn" else [])
                x = torch.cat([batch[v] for v in views]).to(device, non_blocking=True)
                n = batch["anchor"].shape[0]
            if channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                h, z = model(x)
            loss = _loss(config, cmc, h.float(), None if z is None else z.float(), n, batch)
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
                errors = validation_error(
                    encoder, store, eval_preprocess, "val", eval_cameras, bf16=bf16
                )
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


def tcc_sequences(config: TrainConfig) -> int:
    """Sequences per TCC batch and process: about as many images as a CLfD batch of
    ``batch_size`` pairs (``2 * batch_size``), at least 2."""
    return max(2, 2 * config.batch_size // config.tcc_frames)


def _sequence_plan(
    config: TrainConfig,
    frames: FrameIndex,
    cameras: Sequence[str],
    epoch: int,
    samples: int,
    world: int,
) -> SequencePlan:
    return SequencePlan.draw(
        frames,
        cameras,
        seed=config.seed,
        epoch=epoch,
        batches=max(1, samples // config.batch_size),
        sequences=tcc_sequences(config) * world,
        frames_per_sequence=config.tcc_frames,
    )


def _epoch_plan(
    config: TrainConfig, frames: FrameIndex, cameras: Sequence[str], epoch: int
) -> EpochPlan:
    return EpochPlan.draw(
        frames,
        cameras,
        seed=config.seed,
        epoch=epoch,
        frame_stride=config.frame_stride,
        negative=config.negative,  # type: ignore[arg-type]
        negative_window=config.negative_window,
    )


class Trainable(nn.Module):
    """What the optimiser trains: the encoder and, for CLfD, its projection head. One forward
    returns ``(h, z)`` so that DistributedDataParallel sees every parameter used."""

    def __init__(self, encoder: nn.Module, head: nn.Module | None) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = head

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self.encoder(images)
        return h, (self.head(h) if self.head is not None else None)


def _loss(
    config: TrainConfig,
    cmc: CMCLoss | None,
    h: torch.Tensor,
    z: torch.Tensor | None,
    n: int,
    batch: dict[str, torch.Tensor],
) -> torch.Tensor:
    """The method's loss on one batch; rows ``[0, n)`` are anchors, ``[n, 2n)`` positives and,
    for TCN, ``[2n, 3n)`` negatives; for TCC the rows are ``S`` sequences of ``T`` frames."""
    if config.method == "tcc":
        times = batch["times"].to(h.device)
        return tcc_loss(
            h.view(*times.shape, -1),
            times,
            temperature=config.tcc_temperature,
            variance_lambda=config.tcc_variance_lambda,
        )
    h_anchor, h_positive = h[:n], h[n : 2 * n]
    if config.method == "clfd":
        assert z is not None
        return nt_xent(z[:n], z[n : 2 * n], config.temperature)
    if config.method == "tcn":
        return triplet_loss(
            h_anchor,
            h_positive,
            h[2 * n :],
            margin=config.margin,
            normalize=config.triplet_normalize,
        )
    assert cmc is not None
    return cmc(h_anchor, h_positive, batch["index"], batch["camera_a"], batch["camera_b"])


def _read_history(run_dir: pathlib.Path, upto_epoch: int) -> list[dict[str, Any]]:
    """The log rows up to the checkpointed epoch; rows a killed run wrote after it go."""
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
        if row["epoch"] <= upto_epoch:
            rows.append(row)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return rows


def embed_split(
    checkpoint: str | os.PathLike[str],
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    split: str | None = "test",
    cameras: Sequence[str] | None = None,
    batch_size: int = 128,
    progress: bool = True,
) -> pathlib.Path:
    """Writes ``out`` (.npz): ``embeddings`` (frames x cameras x D, float32), ``demo`` and
    ``step`` per frame, ``cameras``, ``split``: every step of every demo of ``split`` (``None``:
    all demos) from every camera of the store, or of ``cameras``."""
    encoder, config = load_checkpoint(checkpoint, resolve_device(TrainConfig(data="-")))
    store = DemoStore(os.fspath(data))
    cameras = list(cameras or store.cameras)
    missing = sorted(set(cameras) - set(store.cameras))
    if missing:
        raise clfd.InvalidInputError(
            f"{data} has no camera {', '.join(missing)} (it has {store.cameras})"
        )
    demos = FrameIndex(store, split).demos
    preprocess = Preprocess(config.image_size or store.width, config.normalization)
    per_demo = embed_frames(
        encoder, store, preprocess, demos, cameras, batch_size=batch_size, progress=progress
    )
    infos = store.demos()
    path = pathlib.Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez(
        tmp,
        embeddings=np.concatenate([np.stack(views, axis=1) for views in per_demo]),
        demo=np.concatenate([np.full(infos[d]["steps"], infos[d]["index"]) for d in demos]),
        step=np.concatenate([np.arange(infos[d]["steps"]) for d in demos]),
        cameras=np.array(cameras),
        split=np.array(split or "all"),
    )
    os.replace(tmp, path)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="clfd train", description=__doc__.split("\n\n")[0])
    add_config_arguments(parser)
    args = parser.parse_args(argv)
    config = load_config(args.config, overrides_from(args))
    result = train(config)
    if int(os.environ.get("RANK", "0")) == 0:
        print(
            f"{result.run_dir}: best val alignment error {result.best_alignment_error:.2f} % "
            f"at epoch {result.best_epoch} (best.pt); last.pt after epoch {result.epochs}"
        )
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
