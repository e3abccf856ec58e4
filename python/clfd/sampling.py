"""What training samples and how it reaches the network (torch data sets over the demo store):
CLfD pairs, TCN triplets, CMC's indexed pairs and TCC's sequences (``clfd.data`` is the demo
store itself).

Every sample is decided up front by an :class:`EpochPlan`: for each synchronized step of the
training split, which two cameras form the anchor-positive pair and, for TCN, which step of the
anchor's camera is the negative. The plan is a pure function of ``(seed, epoch)``, so an
interrupted run resumes with exactly the samples it would have drawn, and DistributedDataParallel
ranks take disjoint slices of one plan.

Batches are read through ``DemoStore.read_batch`` (parallel, GIL released): the data sets define
``__getitems__``, which torch's ``DataLoader`` calls with a whole batch of indices.

    >>> frames = FrameIndex(store, "train")
    >>> plan = EpochPlan.draw(frames, cameras=["front", "top", "wrist"], seed=0, epoch=0)
    >>> pairs = ViewPairs(store, plan, Preprocess(image_size=64))
    >>> pairs.__getitems__([0, 1])["anchor"].shape
    torch.Size([2, 3, 64, 64])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from clfd import InvalidInputError
from clfd.data import DemoStore

__all__ = [
    "EpochPlan",
    "FrameIndex",
    "Preprocess",
    "SequenceBatches",
    "SequencePlan",
    "ViewPairs",
    "batches",
    "identity_collate",
]

NORMALIZATIONS = {
    "imagenet": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
    "unit": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
    "centered": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
}


class FrameIndex:
    """Every synchronized step of the demos of one split, as global ids ``0..len-1``.

    The global id of a step is also CMC's memory-bank index.
    """

    def __init__(self, store: DemoStore, split: str | None) -> None:
        demos = store.demos()
        self.demos = [i for i, d in enumerate(demos) if split is None or d["split"] == split]
        if not self.demos:
            found = sorted({d["split"] for d in demos})
            raise InvalidInputError(f"{store.path}: no demos in split {split!r} (splits: {found})")
        self.lengths = np.array([demos[i]["steps"] for i in self.demos], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])
        self.demo_of = np.repeat(np.array(self.demos, dtype=np.int64), self.lengths)
        self.step_of = np.concatenate([np.arange(n) for n in self.lengths])

    def __len__(self) -> int:
        return int(self.offsets[-1])


@dataclass(frozen=True)
class EpochPlan:
    """The samples of one epoch: one row per synchronized step, in training order.

    ``demo``, ``step``: the step; ``anchor`` and ``positive``: indices into ``cameras`` (always
    different); ``negative_step``: a step of the same demo seen from the anchor's camera (TCN);
    ``index``: the step's global id in its :class:`FrameIndex` (CMC's bank index).
    """

    cameras: tuple[str, ...]
    demo: np.ndarray
    step: np.ndarray
    anchor: np.ndarray
    positive: np.ndarray
    negative_step: np.ndarray
    index: np.ndarray

    @staticmethod
    def draw(
        frames: FrameIndex,
        cameras: Sequence[str],
        *,
        seed: int,
        epoch: int,
        frame_stride: int = 1,
        negative: Literal["random", "window"] = "random",
        negative_window: int = 10,
        shuffle: bool = True,
    ) -> EpochPlan:
        """Draws epoch ``epoch``'s samples; the same arguments give the same plan.

        ``negative="random"`` takes any other step of the demo (the CLfD paper's TCN);
        ``"window"`` one at least ``negative_window`` steps away (multi-view TCN's rule).
        ``frame_stride`` keeps every n-th step, cycling through the n offsets without
        replacement: every n consecutive epochs (1..n, n+1..2n, ...) see every step once.
        """
        if len(cameras) < 2:
            raise InvalidInputError(
                f"need at least 2 training cameras for pairs, got {list(cameras)}"
            )
        rng = np.random.default_rng([seed, epoch])
        ids = np.arange(len(frames))
        if frame_stride > 1:
            cycle, position = divmod(max(epoch, 1) - 1, frame_stride)
            offsets = np.random.default_rng([seed, cycle, frame_stride]).permutation(frame_stride)
            ids = ids[(frames.step_of + offsets[position]) % frame_stride == 0]
        if shuffle:
            ids = rng.permutation(ids)
        n = len(ids)
        anchor = rng.integers(len(cameras), size=n)
        # A positive camera different from the anchor's: shift by 1..C-1.
        positive = (anchor + rng.integers(1, len(cameras), size=n)) % len(cameras)
        demo_pos = np.searchsorted(frames.offsets, ids, side="right") - 1
        length = frames.lengths[demo_pos]
        step = frames.step_of[ids]
        if negative == "random":
            gap_lo = np.ones(n, dtype=np.int64)
        elif negative == "window":
            gap_lo = np.full(n, max(1, negative_window), dtype=np.int64)
        else:
            raise InvalidInputError(f"negative must be 'random' or 'window', got {negative!r}")
        negative_step = _draw_far_step(rng, step, length, gap_lo)
        return EpochPlan(
            cameras=tuple(cameras),
            demo=frames.demo_of[ids],
            step=step,
            anchor=anchor,
            positive=positive,
            negative_step=negative_step,
            index=ids,
        )

    def __len__(self) -> int:
        return len(self.step)

    def shard(self, rank: int, world_size: int, batch_size: int) -> EpochPlan:
        """This rank's part of the plan: batch ``b`` of every rank is global batch ``b``'s
        ``rank``-th slice, so ``world_size`` ranks with ``batch_size`` each train on the same
        global batches as one process with ``world_size * batch_size``."""
        if world_size == 1:
            return self
        global_batch = batch_size * world_size
        usable = len(self) // global_batch * global_batch
        keep = np.arange(usable).reshape(-1, world_size, batch_size)[:, rank].reshape(-1)
        return EpochPlan(
            self.cameras,
            *(getattr(self, f)[keep] for f in _PLAN_ARRAYS),
        )


_PLAN_ARRAYS = ("demo", "step", "anchor", "positive", "negative_step", "index")


def _draw_far_step(
    rng: np.random.Generator, step: np.ndarray, length: np.ndarray, gap: np.ndarray
) -> np.ndarray:
    """A step ``s`` of ``[0, length)`` with ``|s - step| >= gap``, uniform over those; where
    the demo is too short for the gap, the farthest end."""
    before = np.clip(step - gap + 1, 0, None)  # candidates 0..step-gap
    after = np.clip(length - (step + gap), 0, None)  # candidates step+gap..length-1
    total = before + after
    pick = (rng.random(len(step)) * np.maximum(total, 1)).astype(np.int64)
    chosen = np.where(pick < before, pick, step + gap + (pick - before))
    farthest = np.where(step >= length - 1 - step, 0, length - 1)
    return np.where(total > 0, chosen, farthest)


@dataclass(frozen=True)
class Preprocess:
    """uint8 ``B x H x W x 3`` frames to the encoder's float ``B x 3 x S x S`` input.

    Augmentation (random resized crop keeping at least ``crop_scale`` of the area, and colour
    jitter of strength ``jitter``: :class:`clfd.config.TrainConfig`'s ``augment_*``) is off by
    default, as the paper trains without it; when on, every image gets its own draw (the two
    views of a pair differ), seeded per batch so that resumed runs repeat it.
    """

    image_size: int
    normalization: str = "imagenet"
    augment: bool = False
    crop_scale: float = 0.7
    jitter: float = 0.4

    def __post_init__(self) -> None:
        if self.normalization not in NORMALIZATIONS:
            raise InvalidInputError(
                f"normalization must be one of {sorted(NORMALIZATIONS)}, got {self.normalization!r}"
            )
        if self.image_size < 16:
            raise InvalidInputError(f"image_size must be at least 16, got {self.image_size}")

    def __call__(self, frames: np.ndarray, seed: int | None = None) -> torch.Tensor:
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(255.0)
        if self.augment:
            x = self._augment(x, seed if seed is not None else 0)
        if x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            x = F.interpolate(
                x, size=(self.image_size, self.image_size), mode="bilinear", antialias=True
            )
        mean, std = NORMALIZATIONS[self.normalization]
        mean_t = torch.tensor(mean).view(1, 3, 1, 1)
        std_t = torch.tensor(std).view(1, 3, 1, 1)
        return x.sub_(mean_t).div_(std_t).contiguous()

    def _augment(self, x: torch.Tensor, seed: int) -> torch.Tensor:
        from torchvision.transforms import v2

        j = self.jitter
        transform = v2.Compose(
            [
                v2.RandomResizedCrop(x.shape[-2:], scale=(self.crop_scale, 1.0), antialias=True),
                v2.ColorJitter(j, j, j, j / 4),
            ]
        )
        state = torch.get_rng_state()
        torch.manual_seed(seed)
        try:
            return torch.stack([transform(image) for image in x])
        finally:
            torch.set_rng_state(state)


class ViewPairs(torch.utils.data.Dataset):
    """The samples of an :class:`EpochPlan` as tensors.

    Each item is a dict with ``anchor`` and ``positive`` (the same step from two cameras),
    ``index`` (its global step id, for CMC) and, when ``with_negative``, ``negative`` (another
    step from the anchor's camera, for TCN). Read whole batches with ``__getitems__``.
    """

    def __init__(
        self,
        store: DemoStore,
        plan: EpochPlan,
        preprocess: Preprocess,
        *,
        with_negative: bool = False,
        seed: int = 0,
    ) -> None:
        self.store = store
        self.plan = plan
        self.preprocess = preprocess
        self.with_negative = with_negative
        self.seed = seed

    def __len__(self) -> int:
        return len(self.plan)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([i]).items()}

    def __getitems__(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        idx = np.asarray(indices, dtype=np.int64)
        p = self.plan
        cams = np.array(p.cameras)
        demos = p.demo[idx].tolist()
        views = {
            "anchor": (p.step[idx], cams[p.anchor[idx]]),
            "positive": (p.step[idx], cams[p.positive[idx]]),
        }
        if self.with_negative:
            views["negative"] = (p.negative_step[idx], cams[p.anchor[idx]])
        n = len(idx)
        frames = self.store.read_batch(
            demos * len(views),
            np.concatenate([steps for steps, _ in views.values()]).tolist(),
            np.concatenate([c for _, c in views.values()]).tolist(),
        )
        # One augmentation seed per batch, derived from the run seed and the batch's first row.
        images = self.preprocess(frames, seed=self.seed * 1_000_003 + int(idx[0]))
        batch = {name: images[k * n : (k + 1) * n] for k, name in enumerate(views)}
        batch["index"] = torch.from_numpy(p.index[idx])
        batch["camera_a"] = torch.from_numpy(p.anchor[idx])
        batch["camera_b"] = torch.from_numpy(p.positive[idx])
        return batch


@dataclass(frozen=True)
class SequencePlan:
    """TCC's samples of one epoch: ``batch x sequence`` arrays. Each sequence is ``frames``
    steps of one demo from one camera, in time order: the demo cut into ``frames`` equal
    segments and one step drawn uniformly in each (so a sequence spans its whole demo). The
    sequences of a batch come from distinct demos where the split has enough. A pure function
    of ``(seed, epoch)``, as :class:`EpochPlan` is.
    """

    cameras: tuple[str, ...]
    demo: np.ndarray  # B x S demo positions in store.demos()
    camera: np.ndarray  # B x S indices into cameras
    step: np.ndarray  # B x S x T steps, non-decreasing along T
    length: np.ndarray  # B x S demo lengths (TCC normalises times by them)

    @staticmethod
    def draw(
        frames: FrameIndex,
        cameras: Sequence[str],
        *,
        seed: int,
        epoch: int,
        batches: int,
        sequences: int,
        frames_per_sequence: int,
    ) -> SequencePlan:
        if sequences < 2 or frames_per_sequence < 2 or batches < 1:
            raise InvalidInputError(
                "TCC needs at least 2 sequences of at least 2 frames per batch and 1 batch, got "
                f"{sequences} sequences of {frames_per_sequence} frames, {batches} batches"
            )
        rng = np.random.default_rng([seed, epoch, 20])
        n = len(frames.demos)
        picks = np.stack(
            [rng.choice(n, sequences, replace=sequences > n) for _ in range(batches)]
        )  # B x S positions in frames.demos
        length = frames.lengths[picks]
        segment = (
            np.arange(frames_per_sequence) + rng.random((batches, sequences, frames_per_sequence))
        ) / frames_per_sequence
        step = np.minimum((segment * length[..., None]).astype(np.int64), length[..., None] - 1)
        return SequencePlan(
            cameras=tuple(cameras),
            demo=np.asarray(frames.demos, dtype=np.int64)[picks],
            camera=rng.integers(len(cameras), size=(batches, sequences)),
            step=np.sort(step, axis=-1),
            length=length,
        )

    def __len__(self) -> int:
        return len(self.demo)

    def shard(self, rank: int, world_size: int) -> SequencePlan:
        """This rank's sequences of every batch: batch ``b`` holds ``world_size`` equal slices
        of global batch ``b``'s sequences (the TCC loss gathers them back)."""
        if world_size == 1:
            return self
        per_rank = self.demo.shape[1] // world_size
        part = slice(rank * per_rank, (rank + 1) * per_rank)
        return SequencePlan(
            self.cameras, self.demo[:, part], self.camera[:, part], self.step[:, part],
            self.length[:, part],
        )  # fmt: skip


class SequenceBatches(torch.utils.data.Dataset):
    """The batches of a :class:`SequencePlan`; item ``b`` is a whole batch: ``images``
    (``S*T`` frames, sequence-major) and ``times`` (``S x T``, steps over demo lengths)."""

    def __init__(
        self, store: DemoStore, plan: SequencePlan, preprocess: Preprocess, *, seed: int = 0
    ) -> None:
        self.store = store
        self.plan = plan
        self.preprocess = preprocess
        self.seed = seed

    def __len__(self) -> int:
        return len(self.plan)

    def __getitem__(self, b: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([b])

    def __getitems__(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        if len(indices) != 1:
            raise InvalidInputError(
                f"SequenceBatches reads one batch at a time, got {len(indices)}"
            )
        b = int(indices[0])
        p = self.plan
        s, t = p.step.shape[1:]
        cams = np.array(p.cameras)
        frames = self.store.read_batch(
            np.repeat(p.demo[b], t).tolist(),
            p.step[b].reshape(-1).tolist(),
            np.repeat(cams[p.camera[b]], t).tolist(),
        )
        images = self.preprocess(frames, seed=self.seed * 1_000_003 + b)
        times = torch.from_numpy(p.step[b] / p.length[b][:, None]).float()
        return {"images": images, "times": times}


def batches(dataset: ViewPairs, batch_size: int, *, drop_last: bool = True) -> list[list[int]]:
    """Consecutive index batches over ``dataset`` (the plan is already shuffled)."""
    n = len(dataset)
    end = n // batch_size * batch_size if drop_last else n
    return [list(range(i, min(i + batch_size, end))) for i in range(0, end, batch_size)]


def identity_collate(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``__getitems__`` already returns a collated batch."""
    return batch
