"""TCN (time-contrastive networks): a triplet loss that pulls the same step from two cameras
together and pushes another step of the anchor's camera away."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F

from clfd import InvalidInputError
from clfd.flags import check_choices, choice, setting
from clfd.methods.base import PairMethod, pair_plan
from clfd.sampling import EpochPlan

__all__ = ["TCN", "TCNSettings", "triplet_loss"]


@dataclass
class TCNSettings:
    margin: float = setting(0.2, "margin")
    """TCN: triplet margin"""
    normalize: bool = setting(True, "triplet_normalize")
    """TCN: L2-normalise before the triplet loss"""
    negative: str = choice("random", ("random", "window"), flag="negative")
    """TCN negatives: random (the CLfD paper) or outside a window (multi-view TCN)"""
    negative_window: int = setting(10, "negative_window")
    """TCN: steps around the anchor no window negative is drawn from"""

    def validate(self) -> None:
        check_choices(self)
        if self.margin < 0:
            raise InvalidInputError(f"margin must not be negative, got {self.margin}")


def triplet_loss(
    anchor: torch.Tensor,
    positive: torch.Tensor,
    negative: torch.Tensor,
    *,
    margin: float = 0.2,
    normalize: bool = True,
) -> torch.Tensor:
    """TCN's triplet loss ``max(0, |a - p|^2 - |a - n|^2 + margin)``, mean over the batch.

    The defaults are the TCN paper's: L2-normalised embeddings, margin 0.2. (A popular PyTorch
    port uses margin 2.0 on unnormalised embeddings: ``normalize=False, margin=2.0``.)
    """
    a, p, n = (x.float() for x in (anchor, positive, negative))
    if normalize:
        a, p, n = (F.normalize(x, dim=1) for x in (a, p, n))
    return F.relu((a - p).pow(2).sum(1) - (a - n).pow(2).sum(1) + margin).mean()


class TCN(PairMethod):
    name: ClassVar[str] = "tcn"
    settings_class: ClassVar[type] = TCNSettings
    summary: ClassVar[str] = "TCN (triplets)"
    views: ClassVar[int] = 3
    negative: ClassVar[bool] = True

    def plan(self, epoch: int) -> EpochPlan:
        return pair_plan(
            self.config,
            self.frames,
            self.cameras,
            epoch,
            negative=self.settings.negative,
            negative_window=self.settings.negative_window,
        )

    def loss(
        self,
        h: torch.Tensor,
        z: torch.Tensor | None,
        n: int,
        batch: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        return triplet_loss(
            h[:n],
            h[n : 2 * n],
            h[2 * n :],
            margin=self.settings.margin,
            normalize=self.settings.normalize,
        )
