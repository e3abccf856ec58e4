"""CLfD (the paper's objective): SimCLR's NT-Xent on a projection of the embeddings of the same
step seen from two cameras; the other steps of the batch are the negatives."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import torch
import torch.nn.functional as F

from clfd import InvalidInputError
from clfd.encoders import ProjectionHead
from clfd.flags import check_positive, setting
from clfd.methods.base import PairMethod, RunConfig, gather_with_grad

if TYPE_CHECKING:
    from collections.abc import Sequence

    from clfd.sampling import FrameIndex

__all__ = ["CLfD", "CLfDSettings", "nt_xent"]


@dataclass
class CLfDSettings:
    temperature: float = setting(0.5, "temperature")
    """CLfD: NT-Xent temperature"""
    projection_dim: int = setting(64, "projection_dim")
    """CLfD: projection head output size"""

    def validate(self) -> None:
        check_positive("temperature", self.temperature)


def nt_xent(z_a: torch.Tensor, z_b: torch.Tensor, temperature: float = 0.5) -> torch.Tensor:
    """SimCLR's NT-Xent: row ``i`` of ``z_a`` and row ``i`` of ``z_b`` are a positive pair (the
    same step from two cameras); the other ``2(N-1)`` rows of the batch are its negatives.
    Cosine similarity, divided by ``temperature``; mean over all ``2N`` anchors. Under DDP the
    projections of every rank are gathered (with gradients): the negatives are the global
    batch."""
    if z_a.shape != z_b.shape or z_a.ndim != 2:
        raise InvalidInputError(f"nt_xent wants two N x D tensors, got {z_a.shape} and {z_b.shape}")
    z = F.normalize(torch.cat([gather_with_grad(z_a), gather_with_grad(z_b)]).float(), dim=1)
    n = z.shape[0] // 2
    logits = z @ z.T / temperature
    logits.fill_diagonal_(float("-inf"))
    targets = torch.cat([torch.arange(n, 2 * n), torch.arange(n)]).to(z.device)
    return F.cross_entropy(logits, targets)


class CLfD(PairMethod):
    name: ClassVar[str] = "clfd"
    settings_class: ClassVar[type] = CLfDSettings
    summary: ClassVar[str] = "CLfD (NT-Xent on two views)"

    def __init__(self, config: RunConfig, cameras: Sequence[str], frames: FrameIndex) -> None:
        super().__init__(config, cameras, frames)
        self.head = ProjectionHead(config.embedding_dim, self.settings.projection_dim)

    def loss(
        self,
        h: torch.Tensor,
        z: torch.Tensor | None,
        n: int,
        batch: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        assert z is not None
        return nt_xent(z[:n], z[n : 2 * n], self.settings.temperature)
