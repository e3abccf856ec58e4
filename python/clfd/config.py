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

__all__ = [
    "METHODS",
    "CLfDSettings",
    "CMCSettings",
    "TCCSettings",
    "TCNSettings",
    "TrainConfig",
    "load_config",
]

METHODS = ("clfd", "tcn", "cmc", "tcc")


def _choice(default: str, choices: tuple[str, ...], **metadata: Any) -> Any:
    return field(default=default, metadata={"choices": choices, **metadata})


def _setting(default: Any, flag: str) -> Any:
    """A method's setting; ``flag`` is its name on the command line (``--cmc-negatives``) and
    in flat config files and in the flat config.json of runs before #17."""
    return field(default=default, metadata={"flag": flag})


def _positive(name: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):  # temperature 0 gave a NaN loss
        raise InvalidInputError(f"{name} must be a positive number, got {value}")


# Each method's own settings: a run records only its method's (config.json and checkpoints:
# ``"cmc": {"negatives": 1024, ...}``), and only a CMC run builds and checkpoints a memory bank.


@dataclass
class CLfDSettings:
    temperature: float = _setting(0.5, "temperature")
    """CLfD: NT-Xent temperature"""
    projection_dim: int = _setting(64, "projection_dim")
    """CLfD: projection head output size"""

    def validate(self) -> None:
        _positive("temperature", self.temperature)


@dataclass
class TCNSettings:
    margin: float = _setting(0.2, "margin")
    """TCN: triplet margin"""
    normalize: bool = _setting(True, "triplet_normalize")
    """TCN: L2-normalise before the triplet loss"""
    negative: str = _choice("random", ("random", "window"), flag="negative")
    """TCN negatives: random (the CLfD paper) or outside a window (multi-view TCN)"""
    negative_window: int = _setting(10, "negative_window")
    """TCN: steps around the anchor no window negative is drawn from"""

    def validate(self) -> None:
        check_choices(self)
        if self.margin < 0:
            raise InvalidInputError(f"margin must not be negative, got {self.margin}")


@dataclass
class CMCSettings:
    negatives: int = _setting(1024, "cmc_negatives")
    """CMC: negatives per anchor from the memory bank"""
    temperature: float = _setting(0.07, "cmc_temperature")
    """CMC: softmax temperature"""
    momentum: float = _setting(0.5, "cmc_momentum")
    """CMC: memory bank momentum"""

    def validate(self) -> None:
        _positive("cmc_temperature", self.temperature)
        if not 0 <= self.momentum < 1:
            raise InvalidInputError(f"cmc_momentum must be in [0, 1), got {self.momentum}")
        if self.negatives < 1:
            raise InvalidInputError(f"cmc_negatives must be at least 1, got {self.negatives}")


@dataclass
class TCCSettings:
    frames: int = _setting(16, "tcc_frames")
    """TCC: frames per sequence (a batch holds 2 * batch_size / tcc_frames sequences)"""
    temperature: float = _setting(0.1, "tcc_temperature")
    """TCC: softmax temperature (its authors' value)"""
    variance_lambda: float = _setting(0.001, "tcc_variance_lambda")
    """TCC: weight of the log variance (its authors' value)"""

    def validate(self) -> None:
        _positive("tcc_temperature", self.temperature)
        if self.frames < 2 or not (self.variance_lambda >= 0):
            raise InvalidInputError(
                "tcc_frames must be at least 2 and tcc_variance_lambda not negative; got "
                f"{self.frames}, {self.variance_lambda}"
            )


MethodSettings = CLfDSettings | TCNSettings | CMCSettings | TCCSettings
# The settings class of each method; TrainConfig has one field per method, named after it.
METHOD_SETTINGS: dict[str, type[MethodSettings]] = {
    "clfd": CLfDSettings,
    "tcn": TCNSettings,
    "cmc": CMCSettings,
    "tcc": TCCSettings,
}
# Flat name (flag, old config.json key) -> (method, field): "cmc_negatives" -> ("cmc", "negatives").
FLAT_SETTINGS: dict[str, tuple[str, str]] = {
    f.metadata["flag"]: (method, f.name)
    for method, cls in METHOD_SETTINGS.items()
    for f in dataclasses.fields(cls)
}


@dataclass
class TrainConfig:
    """Every setting of a training run; each is also a command-line flag (``--batch-size``,
    and a method's settings by their flat names: ``--cmc-negatives``). A run uses, and its
    config.json and checkpoints record, only its own method's settings (:meth:`record`)."""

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
    clfd: CLfDSettings = field(default_factory=CLfDSettings)
    """CLfD's settings (--method clfd)"""
    tcn: TCNSettings = field(default_factory=TCNSettings)
    """TCN's settings (--method tcn)"""
    cmc: CMCSettings = field(default_factory=CMCSettings)
    """CMC's settings (--method cmc)"""
    tcc: TCCSettings = field(default_factory=TCCSettings)
    """TCC's settings (--method tcc)"""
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

    def __post_init__(self) -> None:
        # TrainConfig(**json.load(...)): a method's settings come as a dict.
        for method, cls in METHOD_SETTINGS.items():
            value = getattr(self, method)
            if isinstance(value, dict):
                setattr(self, method, cls(**value))

    @property
    def settings(self) -> MethodSettings:
        """The settings of this run's method (``self.cmc`` for CMC)."""
        return getattr(self, self.method)

    def validate(self) -> None:
        check_choices(self)
        if not self.data:
            raise InvalidInputError(
                "no data set: pass --data DIR (a directory clfd gen-demos wrote)"
            )
        for name in ("batch_size", "epochs", "eval_every", "embedding_dim", "frame_stride"):
            if getattr(self, name) < 1:
                raise InvalidInputError(f"{name} must be at least 1, got {getattr(self, name)}")
        _positive("lr", self.lr)
        if self.image_size < 0:
            raise InvalidInputError(f"image_size must not be negative, got {self.image_size}")
        for method in METHODS:
            getattr(self, method).validate()

    @classmethod
    def unknown_keys(cls, values: dict[str, Any]) -> list[str]:
        """The keys of ``values`` that :meth:`from_dict` does not know, sorted."""
        known = {f.name for f in dataclasses.fields(cls)} | set(FLAT_SETTINGS)
        unknown = set(values) - known
        for method, settings in METHOD_SETTINGS.items():
            if isinstance(values.get(method), dict):
                names = {f.name for f in dataclasses.fields(settings)}
                unknown |= {f"{method}.{k}" for k in set(values[method]) - names}
        return sorted(unknown)

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, strict: bool = True) -> TrainConfig:
        """A config from ``values``: a :meth:`record` (config.json, a checkpoint's config), a
        config file's keys, or flat keys as before #17 (``cmc_negatives``, the flags' names;
        they win over the nested form, so flags override a file). Missing keys take their
        defaults; unknown ones are errors, or ignored when not ``strict``.

        Raises:
            InvalidInputError: unknown keys (when ``strict``), so typos do not pass silently.
        """
        unknown = cls.unknown_keys(values)
        if unknown and strict:
            raise InvalidInputError(f"unknown config keys: {', '.join(unknown)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in values.items() if k in fields and k not in METHODS}
        nested: dict[str, dict[str, Any]] = {m: {} for m in METHODS}
        for method in METHODS:
            given = values.get(method)
            if isinstance(given, dict):
                nested[method].update(
                    (k, v) for k, v in given.items() if f"{method}.{k}" not in unknown
                )
        for name, value in values.items():
            if name in FLAT_SETTINGS:
                method, setting = FLAT_SETTINGS[name]
                nested[method][setting] = value
        return cls(**kwargs, **{m: METHOD_SETTINGS[m](**v) for m, v in nested.items()})

    def record(self) -> dict[str, Any]:
        """What config.json and checkpoints hold: the shared settings and this run's method's
        own (``"cmc": {...}`` for CMC), none of the other methods'."""
        values = dataclasses.asdict(self)
        for method in METHODS:
            if method != self.method:
                del values[method]
        return values

    def flat(self) -> dict[str, Any]:
        """The :meth:`record` with the method's settings under their flat names."""
        values = self.record()
        settings = values.pop(self.method)
        for f in dataclasses.fields(self.settings):
            values[f.metadata["flag"]] = settings[f.name]
        return values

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
    """A config from a TOML, JSON or YAML file (keys as in :class:`TrainConfig`; a method's
    settings flat, ``cmc_negatives = 256``, or as a table, ``[cmc] negatives = 256``), then
    ``overrides`` (flat names, as the flags give them) on top. Unknown keys are errors, so
    typos do not pass silently."""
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
    config = TrainConfig.from_dict(values)
    config.validate()
    return config
