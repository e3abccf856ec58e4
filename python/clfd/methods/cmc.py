"""CMC (contrastive multiview coding, softmax variant): each view's embedding is scored against
a memory bank of the other camera's embeddings at its own step and at random other steps."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from clfd import InvalidInputError
from clfd.flags import check_positive, setting
from clfd.methods.base import PairMethod, RunConfig, gather, world_and_rank

if TYPE_CHECKING:
    from clfd.sampling import FrameIndex

__all__ = ["CMC", "CMCLoss", "CMCSettings"]


@dataclass
class CMCSettings:
    negatives: int = setting(1024, "cmc_negatives")
    """CMC: negatives per anchor from the memory bank"""
    temperature: float = setting(0.07, "cmc_temperature")
    """CMC: softmax temperature"""
    momentum: float = setting(0.5, "cmc_momentum")
    """CMC: memory bank momentum"""

    def validate(self) -> None:
        check_positive("cmc_temperature", self.temperature)
        if not 0 <= self.momentum < 1:
            raise InvalidInputError(f"cmc_momentum must be in [0, 1), got {self.momentum}")
        if self.negatives < 1:
            raise InvalidInputError(f"cmc_negatives must be at least 1, got {self.negatives}")


class CMCLoss(nn.Module):
    """Contrastive Multiview Coding (softmax variant) with one memory bank per camera.

    ``banks[c, i]`` holds the L2-normalised embedding of step ``i`` from camera ``c``. Each
    anchor is scored against the positive camera's bank at its own step and at ``negatives``
    random steps, and the positive against the anchor camera's bank likewise, both divided by
    ``temperature``; the loss is the cross-entropy of picking the own step. Banks are then
    updated with momentum: ``bank <- normalise(m * bank + (1 - m) * feature)``. Under DDP the
    features of every rank are gathered, so the banks stay identical on all ranks.
    """

    def __init__(
        self,
        num_cameras: int,
        num_steps: int,
        embedding_dim: int,
        *,
        negatives: int = 1024,
        temperature: float = 0.07,
        momentum: float = 0.5,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if num_steps < 2:
            raise InvalidInputError(
                f"CMC needs at least 2 steps in its memory bank, got {num_steps}"
            )
        self.negatives = min(negatives, num_steps - 1)
        self.temperature = temperature
        self.momentum = momentum
        bound = 1.0 / math.sqrt(embedding_dim / 3)
        init = torch.Generator().manual_seed(seed)
        banks = torch.rand(num_cameras, num_steps, embedding_dim, generator=init)
        self.register_buffer("banks", F.normalize(banks * 2 * bound - bound, dim=-1))
        self.sampler = torch.Generator().manual_seed(seed + 1)

    def forward(
        self,
        h_a: torch.Tensor,
        h_b: torch.Tensor,
        index: torch.Tensor,
        camera_a: torch.Tensor,
        camera_b: torch.Tensor,
    ) -> torch.Tensor:
        f_a, f_b = F.normalize(h_a.float(), dim=1), F.normalize(h_b.float(), dim=1)
        world, rank = world_and_rank()
        n = f_a.shape[0]
        # Drawn for the global batch and sliced, so every world size sees the same negatives.
        drawn = torch.randint(
            self.banks.shape[1], (n * world, self.negatives), generator=self.sampler
        )
        negative = drawn[rank * n : (rank + 1) * n].to(f_a.device)
        candidates = torch.cat([index.view(-1, 1).to(f_a.device), negative], dim=1)
        banks = self.banks.to(f_a.device)
        scores_a = torch.einsum("nd,nkd->nk", f_a, banks[camera_b.view(-1, 1), candidates])
        scores_b = torch.einsum("nd,nkd->nk", f_b, banks[camera_a.view(-1, 1), candidates])
        target = torch.zeros(n, dtype=torch.long, device=f_a.device)
        loss = F.cross_entropy(scores_a / self.temperature, target) + F.cross_entropy(
            scores_b / self.temperature, target
        )
        self._update(f_a.detach(), camera_a, index)
        self._update(f_b.detach(), camera_b, index)
        return loss

    @torch.no_grad()
    def fill(self, embeddings: Sequence[Sequence[np.ndarray]]) -> None:
        """Sets every bank entry: ``embeddings[d][c]`` holds the ``L_d x D`` embeddings of
        demo ``d`` (in bank order) from camera ``c``."""
        banks = torch.stack(
            [
                torch.from_numpy(np.concatenate([views[c] for views in embeddings]))
                for c in range(self.banks.shape[0])
            ]
        )
        if banks.shape != self.banks.shape:
            raise InvalidInputError(
                f"CMC banks hold {tuple(self.banks.shape)} entries, got {tuple(banks.shape)}"
            )
        self.banks.copy_(F.normalize(banks.float(), dim=-1).to(self.banks.device))

    @torch.no_grad()
    def _update(self, features: torch.Tensor, camera: torch.Tensor, index: torch.Tensor) -> None:
        features, camera, index = gather(features), gather(camera), gather(index)
        camera, index = camera.to(self.banks.device), index.to(self.banks.device)
        old = self.banks[camera, index]
        self.banks[camera, index] = F.normalize(
            self.momentum * old + (1 - self.momentum) * features.to(self.banks.device), dim=1
        )


class CMC(PairMethod):
    name: ClassVar[str] = "cmc"
    settings_class: ClassVar[type] = CMCSettings
    summary: ClassVar[str] = "CMC (memory bank)"

    def __init__(self, config: RunConfig, cameras: Sequence[str], frames: FrameIndex) -> None:
        super().__init__(config, cameras, frames)
        self.banks = CMCLoss(
            len(cameras),
            len(frames),
            config.embedding_dim,
            negatives=self.settings.negatives,
            temperature=self.settings.temperature,
            momentum=self.settings.momentum,
            seed=config.seed,
        )

    def start(self, untrained_embeddings: Callable[[], list[list[np.ndarray]]]) -> None:
        # A bank entry is written only when its (camera, step) is sampled: at small budgets most
        # stay at their random start and CMC learns nothing. Start from the untrained encoder's
        # embeddings instead (the reference CMC starts random but trains for hundreds of epochs).
        self.banks.fill(untrained_embeddings())

    def to(self, device: torch.device) -> None:
        self.banks.to(device)

    def state(self) -> dict[str, Any]:
        return {"cmc": self.banks.state_dict(), "cmc_sampler": self.banks.sampler.get_state()}

    def load_state(self, state: dict[str, Any]) -> None:
        self.banks.load_state_dict(state["cmc"])
        self.banks.sampler.set_state(state["cmc_sampler"])

    def loss(
        self,
        h: torch.Tensor,
        z: torch.Tensor | None,
        n: int,
        batch: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        return self.banks(h[:n], h[n : 2 * n], batch["index"], batch["camera_a"], batch["camera_b"])
