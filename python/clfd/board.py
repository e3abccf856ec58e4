"""TensorBoard logs of training runs, beside ``metrics.jsonl``.

    tensorboard --logdir runs/

Training writes ``<run>/tensorboard/``: per logged epoch ``losses/loss``,
``charts/val_alignment_error`` (and ``_raw``), ``charts/images_per_s`` and
``charts/learning_rate`` (CleanRL's namespaces), and now and then an embedding projection of
one validation demo (every camera, every step, with thumbnails) for the Projector tab. RL
runs log through stable-baselines3's own logger (``rollout/``, ``train/``) into the same
folder name. ``metrics.jsonl`` and ``episodes.csv`` stay the record the code reads back.
"""

from __future__ import annotations

import logging
import pathlib
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["TrainBoard", "sb3_logger", "val_projection"]

log = logging.getLogger(__name__)

#: Scalars of a ``metrics.jsonl`` row and their TensorBoard tags.
TAGS = {
    "loss": "losses/loss",
    "val_alignment_error": "charts/val_alignment_error",
    "val_alignment_error_raw": "charts/val_alignment_error_raw",
    "images_per_s": "charts/images_per_s",
}


def _writer(log_dir: pathlib.Path, purge_step: int | None):
    """A ``SummaryWriter``, or ``None`` (with one log line) when tensorboard is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:  # a dependency, but a broken install must not stop training
        log.warning("TensorBoard logs are off: %s (pip install tensorboard)", e)
        return None
    return SummaryWriter(str(log_dir), purge_step=purge_step)


class TrainBoard:
    """The TensorBoard log of one training run; :meth:`epoch` takes each ``metrics.jsonl`` row.

    ``purge_step``: the first epoch this process trains; events a killed run wrote from it on
    are dropped, so a resumed run shows each epoch once. ``projection`` returns the
    embeddings to project (``cameras x steps x D``), their camera names and the frames
    (``cameras x steps x H x W x 3`` uint8); it is called at the first and last epoch and every
    ``projection_every`` epochs.
    """

    def __init__(
        self,
        log_dir: str | pathlib.Path,
        *,
        enabled: bool = True,
        purge_step: int | None = None,
        last_epoch: int | None = None,
        projection: Callable[[], tuple[np.ndarray, list[str], np.ndarray]] | None = None,
        projection_every: int = 10,
    ) -> None:
        self.dir = pathlib.Path(log_dir)
        self.writer = _writer(self.dir, purge_step) if enabled else None
        self.last_epoch, self.projection = last_epoch, projection
        self.projection_every = projection_every

    def epoch(self, row: dict[str, Any], learning_rate: float | None = None) -> None:
        """Writes the scalars of ``row`` (a ``metrics.jsonl`` row) at step ``row['epoch']``."""
        if self.writer is None:
            return
        step = int(row["epoch"])
        for key, tag in TAGS.items():
            if row.get(key) is not None:
                self.writer.add_scalar(tag, float(row[key]), step)
        if learning_rate is not None:
            self.writer.add_scalar("charts/learning_rate", learning_rate, step)
        due = step == 0 or step == self.last_epoch or step % self.projection_every == 0
        if self.projection is not None and due:
            self._project(step)
        self.writer.flush()

    def _project(self, step: int) -> None:
        import torch

        embeddings, cameras, frames = self.projection()  # type: ignore[misc]
        steps = embeddings.shape[1]
        labels = [[camera, str(t)] for camera in cameras for t in range(steps)]
        thumbs = torch.from_numpy(frames.reshape(-1, *frames.shape[2:])).permute(0, 3, 1, 2)
        thumbs = torch.nn.functional.interpolate(thumbs.float() / 255.0, size=(32, 32))
        self.writer.add_embedding(  # type: ignore[union-attr]
            torch.from_numpy(np.ascontiguousarray(embeddings.reshape(-1, embeddings.shape[-1]))),
            metadata=labels,
            metadata_header=["camera", "step"],
            label_img=thumbs,
            global_step=step,
            tag="val_demo",
        )

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def val_projection(encoder, store, cameras: list[str]):
    """The ``projection`` of :class:`TrainBoard` for a training run: the first validation
    demo seen from ``cameras``, embedded by ``encoder`` (a :class:`clfd.embed.Encoder` of the
    network in training)."""
    from clfd.sampling import FrameIndex

    demos = FrameIndex(store, "val").demos

    def project() -> tuple[np.ndarray, list[str], np.ndarray]:
        demo = demos[0]
        steps = store.demos()[demo]["steps"]
        embedded = encoder.embed_demos(store, [demo], cameras)[0]
        frames = np.stack(
            [store.read_batch([demo] * steps, list(range(steps)), [c] * steps) for c in cameras]
        )
        return np.stack(embedded), list(cameras), frames

    return project


def sb3_logger(run_dir: pathlib.Path, enabled: bool = True):
    """stable-baselines3's logger writing TensorBoard events to ``<run_dir>/tensorboard``
    (``rollout/ep_rew_mean``, ``rollout/success_rate``, ``train/actor_loss``, ...), or one that
    writes nothing when off or when tensorboard is missing (one log line). Never SB3's own
    default: that makes a ``/tmp/SB3-<date>`` folder per run, left behind."""
    from stable_baselines3.common.logger import Logger, configure

    if enabled:
        try:
            import tensorboard  # noqa: F401
        except ImportError as e:
            log.warning("TensorBoard logs are off: %s (pip install tensorboard)", e)
        else:
            return configure(str(run_dir / "tensorboard"), ["tensorboard"])
    return Logger(folder=None, output_formats=[])
