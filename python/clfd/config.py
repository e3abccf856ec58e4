"""The settings of a training run, :class:`TrainConfig`, and where they come from (a file,
flags: :func:`load_config`). Training (``clfd.train``) and inference (``clfd.embed``) both
read it: a checkpoint carries the config its encoder was trained with."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import tomllib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from clfd import InvalidInputError
from clfd.encoders import ENCODERS
from clfd.flags import check_choices, check_positive, choice
from clfd.methods import METHODS

if TYPE_CHECKING:
    from clfd.data import DemoStore

__all__ = ["PRECISIONS", "TrainConfig", "flat_settings", "load_config"]

# auto: bf16 where the hardware has it (clfd.embed.resolve_bf16)
PRECISIONS = ("auto", "fp32", "bf16")


def flat_settings() -> dict[str, tuple[str, str]]:
    """Flat name (flag, old config.json key) -> (method, field): ``"cmc_negatives"`` ->
    ``("cmc", "negatives")``, over the methods registered now."""
    return {
        f.metadata["flag"]: (name, f.name)
        for name, method in METHODS.items()
        for f in dataclasses.fields(method.settings_class)
    }


def _method_settings_fields(cls: type) -> type:
    """Gives ``cls`` (before ``@dataclass`` makes it one) a field per registered method,
    named after it, holding that method's settings: a run uses, and records, only its own
    method's (:meth:`TrainConfig.record`), and only a CMC run builds a memory bank."""
    for name, method in METHODS.items():
        cls.__annotations__[name] = method.settings_class.__name__
        doc = f"{method.summary.split(' (')[0]}'s settings (--method {name})"
        setattr(cls, name, field(default_factory=method.settings_class, metadata={"doc": doc}))
    return cls


@dataclass
@_method_settings_fields
class TrainConfig:
    """Every setting of a training run; each is also a command-line flag (``--batch-size``,
    and a method's settings by their flat names: ``--cmc-negatives``). A run uses, and its
    config.json and checkpoints record, only its own method's settings (:meth:`record`)."""

    method: str = choice("clfd", METHODS)
    """the objective: CLfD (NT-Xent on two views), TCN (triplets), CMC (memory bank), TCC
    (cycle-consistency), or a method registered in clfd.methods.METHODS"""
    encoder: str = choice("resnet18", ENCODERS)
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
    normalization: str = choice("imagenet", ("imagenet", "centered", "unit"))
    """pixel normalisation"""
    augment: bool = False
    """random resized crops and colour jitter, drawn independently for every image of a pair
    (SimCLR's); off by default, as the paper trains without it"""
    augment_crop_scale: float = 0.7
    """with --augment: the smallest fraction of the image's area a crop keeps (aspect ratio
    3/4 to 4/3, resized back)"""
    augment_jitter: float = 0.4
    """with --augment: brightness, contrast and saturation factors drawn in [1 - j, 1 + j],
    hue shifted by up to j / 4"""
    frame_stride: int = 1
    """train on every n-th step per epoch (the offset drawn per epoch)"""
    eval_every: int = 1
    """epochs between validation, checkpoints and log rows"""
    precision: str = choice("auto", PRECISIONS)
    """auto: bf16 on GPUs and on CPUs with AMX or AVX512-BF16"""
    device: str = choice("auto", ("auto", "cpu", "cuda"))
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
        for name in _settings_fields(self):
            value = getattr(self, name)
            if isinstance(value, dict):
                setattr(self, name, METHODS[name].settings_class(**value))

    @property
    def settings(self) -> Any:
        """The settings of this run's method (``self.cmc`` for CMC; the defaults of a method
        registered after this class was made, which has no field here)."""
        if self.method in _settings_fields(self):
            return getattr(self, self.method)
        return METHODS[self.method].settings_class()

    def validate(self) -> None:
        check_choices(self)
        if not self.data:
            raise InvalidInputError(
                "no data set: pass --data DIR (a directory clfd gen-demos wrote)"
            )
        for name in ("batch_size", "epochs", "eval_every", "embedding_dim", "frame_stride"):
            if getattr(self, name) < 1:
                raise InvalidInputError(f"{name} must be at least 1, got {getattr(self, name)}")
        check_positive("lr", self.lr)
        if not 0 < self.augment_crop_scale <= 1 or not 0 <= self.augment_jitter < 1:
            raise InvalidInputError(
                "augment_crop_scale must be in (0, 1] and augment_jitter in [0, 1), got "
                f"{self.augment_crop_scale} and {self.augment_jitter}"
            )
        if self.image_size < 0:
            raise InvalidInputError(f"image_size must not be negative, got {self.image_size}")
        for name in _settings_fields(self):
            getattr(self, name).validate()
        if self.method not in _settings_fields(self):
            validate = getattr(self.settings, "validate", None)
            if validate is not None:
                validate()

    @classmethod
    def unknown_keys(cls, values: dict[str, Any]) -> list[str]:
        """The keys of ``values`` that :meth:`from_dict` does not know, sorted."""
        known = {f.name for f in dataclasses.fields(cls)} | set(flat_settings())
        unknown = set(values) - known
        for name in _settings_fields(cls):
            if isinstance(values.get(name), dict):
                names = {f.name for f in dataclasses.fields(METHODS[name].settings_class)}
                unknown |= {f"{name}.{k}" for k in set(values[name]) - names}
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
        methods = _settings_fields(cls)
        kwargs = {k: v for k, v in values.items() if k in fields and k not in methods}
        nested: dict[str, dict[str, Any]] = {m: {} for m in methods}
        for method in methods:
            given = values.get(method)
            if isinstance(given, dict):
                nested[method].update(
                    (k, v) for k, v in given.items() if f"{method}.{k}" not in unknown
                )
        flat = flat_settings()
        for name, value in values.items():
            if name in flat and flat[name][0] in nested:
                method, setting = flat[name]
                nested[method][setting] = value
        settings = {m: METHODS[m].settings_class(**v) for m, v in nested.items()}
        return cls(**kwargs, **settings)

    def record(self) -> dict[str, Any]:
        """What config.json and checkpoints hold: the shared settings and this run's method's
        own (``"cmc": {...}`` for CMC), none of the other methods'."""
        values = dataclasses.asdict(self)
        for name in _settings_fields(self):
            if name != self.method:
                del values[name]
        return values

    def flat(self) -> dict[str, Any]:
        """The :meth:`record` with the method's settings under their flat names."""
        values = self.record()
        values.pop(self.method, None)
        for f in dataclasses.fields(self.settings):
            values[f.metadata["flag"]] = getattr(self.settings, f.name)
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


def _settings_fields(config: TrainConfig | type[TrainConfig]) -> list[str]:
    """The names of the fields holding a method's settings (one per method registered when
    :class:`TrainConfig` was made)."""
    return [f.name for f in dataclasses.fields(config) if f.name in METHODS]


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
