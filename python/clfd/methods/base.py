"""What a training objective is to the trainer: :class:`Method`, and :class:`PairMethod` for
the objectives that train on the same step seen from two cameras (CLfD, TCN, CMC).

:func:`clfd.train.train` builds the run's method once (``METHODS[config.method](...)``) and
asks it, never its name, for what differs between objectives: what it trains beside the
encoder (:attr:`Method.head`), what it keeps in a checkpoint, what one epoch samples, the
images of one batch and the loss on their embeddings.

Under DistributedDataParallel every loss works unchanged: :func:`gather_with_grad` and
:func:`gather` collect a tensor from every rank (the first keeping gradients), a no-op in one
process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from clfd.sampling import EpochPlan, FrameIndex, Preprocess, ViewPairs, batches

if TYPE_CHECKING:
    from clfd.data import DemoStore

__all__ = [
    "Batches",
    "Method",
    "PairMethod",
    "RunConfig",
    "gather",
    "gather_with_grad",
    "pair_plan",
]


class RunConfig(Protocol):
    """What a method reads of its run's settings (:class:`clfd.config.TrainConfig` has them:
    the methods do not import it, it imports them)."""

    seed: int
    batch_size: int
    frame_stride: int
    embedding_dim: int

    @property
    def settings(self) -> Any:
        """the run's method's settings, an instance of its :attr:`Method.settings_class`"""


# One epoch's samples: a dataset and the index lists of its batches (a DataLoader's
# batch_sampler).
Batches = tuple[torch.utils.data.Dataset, list[list[int]]]


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def gather_with_grad(x: torch.Tensor) -> torch.Tensor:
    """``x`` of every rank, concatenated along dim 0, gradients flowing back to each rank."""
    if not _distributed():
        return x
    from torch.distributed.nn.functional import all_gather

    return torch.cat(all_gather(x), dim=0)


@torch.no_grad()
def gather(x: torch.Tensor) -> torch.Tensor:
    """``x`` of every rank, concatenated along dim 0 (no gradients)."""
    if not _distributed():
        return x
    parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts, dim=0)


def world_and_rank() -> tuple[int, int]:
    return (dist.get_world_size(), dist.get_rank()) if _distributed() else (1, 0)


def pair_plan(
    config: RunConfig,
    frames: FrameIndex,
    cameras: Sequence[str],
    epoch: int,
    *,
    negative: str = "random",
    negative_window: int = 10,
) -> EpochPlan:
    """The view pairs of one epoch (every ``frame_stride``-th step of every train demo, two
    cameras each). It also sets every method's budget: TCC draws as many batches as it has."""
    return EpochPlan.draw(
        frames,
        cameras,
        seed=config.seed,
        epoch=epoch,
        frame_stride=config.frame_stride,
        negative=negative,  # type: ignore[arg-type]
        negative_window=negative_window,
    )


class Method:
    """One training objective, built once per run.

    A subclass sets :attr:`name`, :attr:`settings_class` (a dataclass of its own settings; a
    registered method gets a field of it in :class:`clfd.config.TrainConfig`, named after it,
    and one flag per setting) and :attr:`views`, and writes :meth:`epoch_batches`,
    :meth:`images` and :meth:`loss`; the rest has defaults for a method that trains nothing
    but the encoder and keeps no state.
    """

    name: ClassVar[str]
    settings_class: ClassVar[type]
    summary: ClassVar[str] = ""
    """one line for ``--method``'s help"""
    views: ClassVar[int] = 2
    """images per sample (TCN's triplets: 3): the profile's time estimate counts them"""

    def __init__(self, config: RunConfig, cameras: Sequence[str], frames: FrameIndex) -> None:
        self.config = config
        self.cameras = list(cameras)
        self.frames = frames
        self.settings: Any = config.settings
        """this run's instance of :attr:`settings_class`"""
        self.head: nn.Module | None = None
        """trained beside the encoder (CLfD's projection head), its output the loss's ``z``"""

    def start(self, untrained_embeddings: Callable[[], list[list[np.ndarray]]]) -> None:
        """Called once when a run starts fresh (not on resume); ``untrained_embeddings()``
        gives the untrained encoder's embeddings of every train demo, per camera."""

    def to(self, device: torch.device) -> None:
        """Moves what the method keeps (not :attr:`head`: the trainer moves it) to ``device``."""

    def state(self) -> dict[str, Any]:
        """Checkpoint entries besides the encoder and :attr:`head` (``{}``: none)."""
        return {}

    def load_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state` from a checkpoint (raises KeyError if it lacks an entry)."""

    def epoch_batches(
        self, store: DemoStore, preprocess: Preprocess, epoch: int, rank: int, world: int
    ) -> Batches:
        """This process's samples of ``epoch`` and their batches."""
        raise NotImplementedError

    def images(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int]:
        """A batch's images as one encoder input, and the number of anchors ``n``."""
        raise NotImplementedError

    def loss(
        self,
        h: torch.Tensor,
        z: torch.Tensor | None,
        n: int,
        batch: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """The loss on one batch's embeddings ``h`` (and :attr:`head`'s ``z``), as floats."""
        raise NotImplementedError


class PairMethod(Method):
    """An objective on view pairs: each sample is one step of a train demo from two cameras
    (``anchor`` and ``positive``, rows ``[0, n)`` and ``[n, 2n)`` of the embeddings) and, when
    :attr:`negative`, another step from the anchor's camera (rows ``[2n, 3n)``)."""

    negative: ClassVar[bool] = False

    def plan(self, epoch: int) -> EpochPlan:
        return pair_plan(self.config, self.frames, self.cameras, epoch)

    def epoch_batches(
        self, store: DemoStore, preprocess: Preprocess, epoch: int, rank: int, world: int
    ) -> Batches:
        plan = self.plan(epoch).shard(rank, world, self.config.batch_size)
        pairs = ViewPairs(
            store, plan, preprocess, with_negative=self.negative, seed=self.config.seed + epoch
        )
        return pairs, batches(pairs, self.config.batch_size)

    def images(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int]:
        views = ["anchor", "positive"] + (["negative"] if self.negative else [])
        return torch.cat([batch[v] for v in views]), batch["anchor"].shape[0]
