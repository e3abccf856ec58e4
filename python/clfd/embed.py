"""Trained encoders at inference: a checkpoint in, an :class:`Encoder` (frames in, embeddings
out) that validation during training, evaluation, the temporal suite, the environment and
``clfd embed`` all use.

    >>> encoder = Encoder.load("runs/clfd-resnet18-s0/best.pt")
    >>> encoder(store.read_batch([0, 0], [0, 1], ["front", "top"])).shape
    (2, 32)
    >>> per_demo = encoder.embed_demos(store, [0, 1], ["front", "top"])  # [demo][camera]: L x D
"""

from __future__ import annotations

import logging
import os
import pathlib
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.fx.experimental.optimization import fuse
from tqdm import tqdm

import clfd
from clfd import rundir
from clfd.config import TrainConfig
from clfd.data import DemoStore, check_generator
from clfd.encoders import build_encoder
from clfd.sampling import FrameIndex, Preprocess

log = logging.getLogger(__name__)

__all__ = [
    "Encoder",
    "cpu_has_fast_bf16",
    "device_named",
    "embed_split",
    "load_checkpoint",
    "preprocess",
    "read_checkpoint",
    "resolve_bf16",
]


def preprocess(config: TrainConfig, width: int) -> Preprocess:
    """The inference preprocessing of an encoder trained with ``config`` (its input size, no
    augmentation) for frames ``width`` pixels wide; a config from before clfd recorded the
    image size (0) means the frames' own."""
    return Preprocess(config.image_size or width, config.normalization)


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint's contents. Checkpoints are shared between people, so they are read with
    ``weights_only=True``: tensors and plain data only (the config is a dict of plain values),
    and a pickle that would build any other object, or run code, is refused.

    Raises:
        FileNotFoundError: no such file.
        DataError: the file is truncated, corrupt or not a clfd checkpoint.
    """
    state = rundir.load_tensors(path)
    if not isinstance(state, dict) or "encoder" not in state or "config" not in state:
        raise clfd.DataError(f"checkpoint {os.fspath(path)} is not a clfd training checkpoint")
    return state


def load_checkpoint(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[nn.Module, TrainConfig]:
    """The trained encoder network (in eval mode) and the config it was trained with; wrap
    them in :class:`Encoder` (or call :meth:`Encoder.load`) to embed frames.

    Raises:
        FileNotFoundError: no such file.
        DataError: the file is truncated, corrupt or not a clfd checkpoint.
    """
    state = read_checkpoint(path)
    unknown = TrainConfig.unknown_keys(state["config"])
    if unknown:
        raise clfd.DataError(
            f"checkpoint {os.fspath(path)} has config keys this clfd does not know "
            f"({', '.join(unknown)}): made by another version ({state.get('clfd_version')})?"
        )
    config = TrainConfig.from_dict(state["config"])  # flat, as before #17, or nested
    model = build_encoder(config.encoder, embedding_dim=config.embedding_dim)
    try:
        model.load_state_dict(state["encoder"])
    except (RuntimeError, KeyError) as e:
        raise clfd.DataError(
            f"checkpoint {os.fspath(path)}: its weights do not fit a {config.encoder} encoder "
            f"of {config.embedding_dim}-d embeddings ({str(e).splitlines()[0]})"
        ) from None
    return model.to(device).eval(), config


def device_named(name: str) -> torch.device:
    """``auto`` (a CUDA GPU when torch sees one, else the CPU), ``cpu`` or ``cuda``; the GPU
    of this process's ``LOCAL_RANK`` under torchrun.

    Raises:
        InvalidInputError: ``cuda`` without a GPU.
    """
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise clfd.InvalidInputError("device cuda was asked for, but torch sees no CUDA GPU")
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def cpu_has_fast_bf16() -> bool:
    """Whether this CPU has bf16 arithmetic in hardware (AMX or AVX512-BF16)."""
    try:
        flags = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_bf16(precision: str, device: torch.device) -> bool:
    """Whether ``precision`` (auto, fp32 or bf16) runs under bf16 autocast on ``device``.
    bf16 pays only with hardware support: on a CPU without AMX or AVX512-BF16 (our Zen 1
    machines) it makes ResNet18 ~8x slower, so ``auto`` leaves it off there."""
    if precision == "auto":
        if device.type == "cuda":
            return torch.cuda.is_bf16_supported()
        return cpu_has_fast_bf16()
    return precision == "bf16"


class Encoder:
    """A trained encoder network and its config: uint8 ``N x H x W x 3`` frames in, float32
    ``N x D`` embeddings out, in eval mode and without autograd (a network in training is put
    back in training mode after each call, so validation can use the one being trained), on
    the network's device, preprocessed as it was trained (:func:`preprocess`).

    ``bf16`` runs the network under bf16 autocast (training's validation does where the
    hardware makes it pay). A network in channels_last gets its input in channels_last too:
    :meth:`load` moves it there, in any precision (oneDNN's convolutions are faster in it: on a
    Zen 3 in fp32, 1.3x for the TCN encoder and 1.2-1.45x for ResNet18 at 64 px, from one
    image to 128; on a Zen 4 in bf16 the TCN encoder on one thread took 25 ms for 8 images
    against fp32's 45, and about the same for one, 11 ms). bf16 moves embeddings by 0.4-1.7 %
    of their norm (up to 0.04 in one coordinate), a seventh or less of what five control
    steps move them. With ``optimize`` the network runs with each batch norm folded into the
    convolution before it (``torch.fx``'s ``fuse``, made on the first call from the network as
    it is then): the embeddings equal eager mode's to float rounding (a test checks it), 1.05x
    for the TCN encoder on 8 images at 64 px (Zen 3, fp32). The environment uses it. (Before
    torch 2.16 removed ``torch.jit.trace`` this was a frozen TorchScript graph, which also cut
    Python's overhead: one 64 px image on one thread of the Sapphire Rapids, 9-10 ms eager and
    5.5-6.3 ms frozen.)

    Frames of another size than the data set the encoder was trained on (its config's
    ``data_resolution``) are resized as usual, with a warning logged (once per size): its
    embeddings of them are not comparable with those of its own data.
    """

    def __init__(
        self,
        model: nn.Module,
        config: TrainConfig,
        *,
        bf16: bool = False,
        batch_size: int = 128,
        optimize: bool = False,
    ) -> None:
        self.model = model
        self.config = config
        self.bf16 = bf16
        self.batch_size = batch_size
        self.optimize = optimize
        self._preprocess: dict[int, Preprocess] = {}
        self._fused: nn.Module | None = None
        self._fusing = threading.Lock()
        # Its layout tells the input's (training may move a shared network after this).
        self._first_conv = next(m for m in model.modules() if isinstance(m, nn.Conv2d))

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        device: str | torch.device = "cpu",
        *,
        precision: str = "fp32",
    ) -> Encoder:
        """The encoder of a ``clfd train`` checkpoint (``best.pt`` or ``last.pt``) on
        ``device`` (``auto``: a GPU when there is one), in ``precision`` (fp32, bf16, or auto:
        :func:`resolve_bf16`; bf16 also moves the network to channels_last).

        Raises:
            FileNotFoundError: no such file.
            DataError: the file is truncated, corrupt or not a clfd checkpoint.
        """
        if device == "auto":
            device = device_named("auto")
        model, config = load_checkpoint(path, device)
        bf16 = resolve_bf16(precision, next(model.parameters()).device)
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        return cls(model, config, bf16=bf16)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def embedding_dim(self) -> int:
        return self.config.embedding_dim

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        """The embeddings of ``frames`` (uint8 ``N x H x W x 3``), in one forward pass.

        Raises:
            InvalidInputError: ``frames`` are not ``N x H x W x 3`` uint8 images.
        """
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise clfd.InvalidInputError(
                f"frames must be uint8 N x H x W x 3 images, got {frames.dtype} {frames.shape}"
            )
        x = self._preprocess_for(frames.shape[2])(frames).to(self.device)
        if self._first_conv.weight.is_contiguous(memory_format=torch.channels_last):
            x = x.contiguous(memory_format=torch.channels_last)
        was_training = self.model.training
        if was_training:
            self.model.eval()
        try:
            network = self._fused_network() if self.optimize else self.model
            with (
                torch.inference_mode(),
                torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16),
            ):
                # A copy that owns its memory: a numpy view keeps the torch tensor alive, and
                # small tensors kept alive (the embeddings in an RL run's demo transitions) pin
                # the allocator's freed arenas around them: 13 GB resident after a bench run's
                # 100 demo episodes, 1.2 GB with the copy.
                return network(x).float().cpu().numpy().copy()
        finally:
            if was_training:
                self.model.train()

    def embed_rows(
        self,
        store: DemoStore,
        demos: Sequence[int],
        steps: Sequence[int],
        cameras: Sequence[str],
        *,
        progress: bool = False,
    ) -> np.ndarray:
        """``N x D``: the embedding of frame ``steps[i]`` of demo ``demos[i]`` (a position in
        ``store.demos()``) from camera ``cameras[i]``, read and encoded ``batch_size`` at a
        time."""
        chunks = []
        for start in tqdm(
            range(0, len(demos), self.batch_size), desc="embed", disable=not progress, leave=False
        ):
            end = start + self.batch_size
            frames = store.read_batch(
                list(demos[start:end]), list(steps[start:end]), list(cameras[start:end])
            )
            chunks.append(self(frames))
        return np.concatenate(chunks)

    def embed_demos(
        self,
        store: DemoStore,
        demos: Sequence[int],
        cameras: Sequence[str],
        *,
        progress: bool = False,
    ) -> list[list[np.ndarray]]:
        """``out[d][c]``: the ``L_d x D`` embeddings of every step of ``demos[d]`` (positions
        in ``store.demos()``) seen from ``cameras[c]``."""
        infos = store.demos()
        lengths = [infos[d]["steps"] for d in demos]
        requests = [(d, s, c) for d in demos for c in cameras for s in range(infos[d]["steps"])]
        flat = self.embed_rows(
            store,
            [r[0] for r in requests],
            [r[1] for r in requests],
            [r[2] for r in requests],
            progress=progress,
        )
        result, offset = [], 0
        for n in lengths:
            result.append(
                [flat[offset + k * n : offset + (k + 1) * n] for k in range(len(cameras))]
            )
            offset += n * len(cameras)
        return result

    def _preprocess_for(self, width: int) -> Preprocess:
        if width not in self._preprocess:
            trained = self.config.data_resolution
            if trained and width != trained:
                log.warning(
                    "this %s/%s encoder was trained on %d px frames and is given %d px ones: "
                    "they are resized to its %d px input, but its embeddings of them are not "
                    "comparable with those of its own data",
                    self.config.method,
                    self.config.encoder,
                    trained,
                    width,
                    self.config.image_size,
                )
            self._preprocess[width] = preprocess(self.config, width)
        return self._preprocess[width]

    def _fused_network(self) -> nn.Module:
        with self._fusing:  # the threads of a vector env share one encoder
            if self._fused is None:
                fused = fuse(self.model)  # a copy (in eval mode here): the network is untouched
                if self._first_conv.weight.is_contiguous(memory_format=torch.channels_last):
                    fused.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
                self._fused = fused
        return self._fused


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
    """``clfd embed``: writes ``out`` (.npz): ``embeddings`` (frames x cameras x D, float32),
    ``demo`` and ``step`` per frame, ``cameras``, ``split``: every step of every demo of
    ``split`` (``None``: all demos) from every camera of the store, or of ``cameras``.

    Raises:
        InvalidInputError: a camera the store lacks.
    """
    encoder = Encoder.load(checkpoint, "auto")
    encoder.batch_size = batch_size
    store = DemoStore(os.fspath(data))
    check_generator(store)
    cameras = list(cameras or store.cameras)
    missing = sorted(set(cameras) - set(store.cameras))
    if missing:
        raise clfd.InvalidInputError(
            f"{data} has no camera {', '.join(missing)} (it has {store.cameras})"
        )
    demos = FrameIndex(store, split).demos
    per_demo = encoder.embed_demos(store, demos, cameras, progress=progress)
    infos = store.demos()
    path = pathlib.Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npz")
    try:
        with rundir.writing(path), rundir.open_new(tmp) as f:
            np.savez(
                f,
                embeddings=np.concatenate([np.stack(views, axis=1) for views in per_demo]),
                demo=np.concatenate([np.full(infos[d]["steps"], infos[d]["index"]) for d in demos]),
                step=np.concatenate([np.arange(infos[d]["steps"]) for d in demos]),
                cameras=np.array(cameras),
                split=np.array(split or "all"),
            )
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path
