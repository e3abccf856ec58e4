"""The settings of a training run, :class:`TrainConfig`, and where they come from (a file,
flags: :func:`load_config`). Training (``clfd.train``) and inference (``clfd.embed``) both
read it: a checkpoint carries the config its encoder was trained with."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import tomllib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from clfd import InvalidInputError
from clfd.encoders import ENCODERS
from clfd.flags import check_choices

if TYPE_CHECKING:
    from clfd.data import DemoStore

__all__ = ["METHODS", "TrainConfig", "load_config"]

METHODS = ("clfd", "tcn", "cmc", "tcc")


def _choice(default: str, choices: tuple[str, ...]) -> Any:
    return field(default=default, metadata={"choices": choices})


@dataclass
class TrainConfig:
    """Every setting of a training run; each is also a command-line flag (``--batch-size``)."""

    method: str = _choice("clfd", METHODS)
    """the objective: CLfD (NT-Xent on two views), TCN (triplets), CMC (memory bank), TCC"""
    encoder: str = _choice("resnet18", ENCODERS)
    """the image encoder"""
    data: str = field(default="", metadata={"required": True})
    """demo store directory (one clfd gen-demos or clfd import-videos wrote)"""
    out: str = ""
    """run directory (default: runs/<method>-<encoder>-s<seed>)"""
    cameras: list[str] = field(default_factory=list)
    """training cameras (default: all of the data set's)"""
    eval_cameras: list[str] = field(default_factory=list)
    """validation cameras (default: the training cameras)"""
    image_size: int = 0
    """encoder input side in pixels (default: the data set's resolution)"""
    embedding_dim: int = 32
    """embedding size"""
    batch_size: int = 32
    """pairs per batch and process"""
    epochs: int = 100
    """training epochs"""
    lr: float = 3e-4
    """Adam learning rate"""
    seed: int = 0
    """seed of the initialisation and of every epoch's sampling"""
    weights: str = ""
    """a local torchvision backbone weights file, ImageNet's (default: random init)"""
    normalization: str = _choice("imagenet", ("imagenet", "centered", "unit"))
    """pixel normalisation"""
    augment: bool = False
    """random resized crops and colour jitter"""
    frame_stride: int = 1
    """train on every n-th step per epoch (the offset drawn per epoch)"""
    temperature: float = 0.5
    """CLfD: NT-Xent temperature"""
    projection_dim: int = 64
    """CLfD: projection head output size"""
    margin: float = 0.2
    """TCN: triplet margin"""
    triplet_normalize: bool = True
    """TCN: L2-normalise before the triplet loss"""
    negative: str = _choice("random", ("random", "window"))
    """TCN negatives: random (the CLfD paper) or outside a window (multi-view TCN)"""
    negative_window: int = 10
    """TCN: steps around the anchor no window negative is drawn from"""
    cmc_negatives: int = 1024
    """CMC: negatives per anchor from the memory bank"""
    cmc_temperature: float = 0.07
    """CMC: softmax temperature"""
    cmc_momentum: float = 0.5
    """CMC: memory bank momentum"""
    tcc_frames: int = 16
    """TCC: frames per sequence (a batch holds 2 * batch_size / tcc_frames sequences)"""
    tcc_temperature: float = 0.1
    """TCC: softmax temperature (its authors' value)"""
    tcc_variance_lambda: float = 0.001
    """TCC: weight of the log variance (its authors' value)"""
    eval_every: int = 1
    """epochs between validation, checkpoints and log rows"""
    precision: str = _choice("auto", ("auto", "fp32", "bf16"))
    """auto: bf16 on GPUs and on CPUs with AMX or AVX512-BF16"""
    device: str = _choice("auto", ("auto", "cpu", "cuda"))
    """auto: a CUDA GPU when torch sees one"""
    workers: int = 0
    """DataLoader worker processes"""
    progress: bool = True
    """progress bars (--no-progress hides them; the per-epoch lines stay)"""
    tensorboard: bool = True
    """also log to <out>/tensorboard (metrics.jsonl is always written)"""
    data_resolution: int = field(default=0, metadata={"cli": False})
    """the side of the data set's frames, recorded by the trainer (0: not recorded, a run
    from before clfd recorded it); an encoder warns on frames of another size"""

    def validate(self) -> None:
        check_choices(self)
        if not self.data:
            raise InvalidInputError(
                "no data set: pass --data DIR (a directory clfd gen-demos wrote)"
            )
        for name in ("batch_size", "epochs", "eval_every", "embedding_dim", "frame_stride"):
            if getattr(self, name) < 1:
                raise InvalidInputError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("lr", "temperature", "cmc_temperature", "tcc_temperature"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):  # temperature 0 gave a NaN loss
                raise InvalidInputError(f"{name} must be a positive number, got {value}")
        if self.tcc_frames < 2 or not (self.tcc_variance_lambda >= 0):
            raise InvalidInputError(
                "tcc_frames must be at least 2 and tcc_variance_lambda not negative; got "
                f"{self.tcc_frames}, {self.tcc_variance_lambda}"
            )
        if not 0 <= self.cmc_momentum < 1:
            raise InvalidInputError(f"cmc_momentum must be in [0, 1), got {self.cmc_momentum}")
        if self.cmc_negatives < 1 or self.margin < 0 or self.image_size < 0:
            raise InvalidInputError(
                "cmc_negatives must be at least 1, margin and image_size not negative; got "
                f"{self.cmc_negatives}, {self.margin}, {self.image_size}"
            )

    def run_dir(self) -> pathlib.Path:
        return pathlib.Path(self.out or f"runs/{self.method}-{self.encoder}-s{self.seed}")

    def resolved(self, store: DemoStore) -> TrainConfig:
        """This config with what ``store`` decides filled in, as the run uses it and its
        ``config.json`` records it: the cameras (all of the store's when empty), the
        validation cameras (the training cameras when empty), the image size (the store's
        resolution when 0) and ``data_resolution``."""
        cameras = list(self.cameras or store.cameras)
        return dataclasses.replace(
            self,
            cameras=cameras,
            eval_cameras=list(self.eval_cameras or cameras),
            image_size=self.image_size or store.width,
            data_resolution=store.width,
        )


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
            raise InvalidInputError(f"config {path}: use a .toml, .json or .yaml file")
    values.update({k: v for k, v in overrides.items() if v is not None})
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise InvalidInputError(f"unknown config keys: {', '.join(unknown)}")
    config = TrainConfig(**values)
    config.validate()
    return config
