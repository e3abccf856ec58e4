"""TCC (temporal cycle-consistency): sequences of one demo from one camera, each frame's soft
nearest neighbour in another sequence cycled back, its time regressed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import torch

from clfd import InvalidInputError
from clfd.flags import check_positive, setting
from clfd.methods.base import Batches, Method, gather, gather_with_grad, pair_plan
from clfd.sampling import SequenceBatches, SequencePlan

if TYPE_CHECKING:
    from clfd.data import DemoStore
    from clfd.sampling import Preprocess

__all__ = ["TCC", "TCCSettings", "tcc_loss"]


@dataclass
class TCCSettings:
    frames: int = setting(16, "tcc_frames")
    """TCC: frames per sequence (a batch holds 2 * batch_size / tcc_frames sequences)"""
    temperature: float = setting(0.1, "tcc_temperature")
    """TCC: softmax temperature (its authors' value)"""
    variance_lambda: float = setting(0.001, "tcc_variance_lambda")
    """TCC: weight of the log variance (its authors' value)"""

    def validate(self) -> None:
        check_positive("tcc_temperature", self.temperature)
        if self.frames < 2 or not (self.variance_lambda >= 0):
            raise InvalidInputError(
                "tcc_frames must be at least 2 and tcc_variance_lambda not negative; got "
                f"{self.frames}, {self.variance_lambda}"
            )


def tcc_loss(
    embeddings: torch.Tensor,
    times: torch.Tensor,
    *,
    temperature: float = 0.1,
    variance_lambda: float = 0.001,
) -> torch.Tensor:
    """Temporal Cycle-Consistency (Dwibedi et al. 2019), the cycle-back regression variant with
    the variance term that its authors recommend (``regression_mse_var`` in their code).

    ``embeddings`` is ``S x T x D``: ``T`` frames of each of ``S >= 2`` sequences, in time
    order; ``times`` (``S x T``) is each frame's time, normalised by its sequence's length as
    TCC's ``normalize_indices`` does. For every ordered pair of distinct sequences ``(u, v)``
    and every frame ``u_i``: the soft nearest neighbour ``v~ = sum_j alpha_j v_j`` with
    ``alpha = softmax_j(-|u_i - v_j|^2 / (D * temperature))``, then ``beta =
    softmax_k(-|v~ - u_k|^2 / (D * temperature))`` back over ``u``, whose mean time ``mu`` and
    variance ``sigma^2`` give ``(t_i - mu)^2 / sigma^2 + variance_lambda * log sigma^2``; the
    loss is the mean over frames and pairs. The defaults are TCC's (temperature 0.1, lambda
    0.001, squared Euclidean similarity divided by the embedding size, no normalisation). One
    addition: ``sigma^2`` is floored at 1e-12 before the log (TCC takes the log as is). Under
    DDP every rank's sequences are gathered (with gradients), so it cycles between all of them.
    """
    if embeddings.ndim != 3 or times.shape != embeddings.shape[:2]:
        raise InvalidInputError(
            f"tcc_loss wants S x T x D embeddings and S x T times, got "
            f"{tuple(embeddings.shape)} and {tuple(times.shape)}"
        )
    x = gather_with_grad(embeddings.float())
    t = gather(times.float().to(x.device))
    s, _, d = x.shape
    if s < 2:
        raise InvalidInputError(f"tcc_loss needs at least 2 sequences to cycle between, got {s}")
    q, r = (i.to(x.device) for i in torch.where(~torch.eye(s, dtype=torch.bool)))
    u, v, tu = x[q], x[r], t[q]  # P x T x D, P x T x D, P x T

    def logits(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        # -|a_i - b_j|^2 / (D * temperature), by differences (no cancellation, no sqrt at 0).
        return -(a[:, :, None, :] - b[:, None, :, :]).pow(2).sum(-1) / (d * temperature)

    alpha = torch.softmax(logits(u, v), dim=-1)  # P x T x T: u_i -> v
    v_tilde = alpha @ v  # P x T x D
    beta = torch.softmax(logits(v_tilde, u), dim=-1)  # P x T x T: v~_i -> u
    mu = (beta * tu[:, None, :]).sum(-1)  # P x T
    variance = (beta * (tu[:, None, :] - mu[..., None]).pow(2)).sum(-1)
    log_var = torch.log(variance.clamp_min(1e-12))
    return (torch.exp(-log_var) * (tu - mu).pow(2) + variance_lambda * log_var).mean()


class TCC(Method):
    name: ClassVar[str] = "tcc"
    settings_class: ClassVar[type] = TCCSettings
    summary: ClassVar[str] = "TCC (cycle-consistency)"

    def sequences(self) -> int:
        """Sequences per batch and process: about as many images as a CLfD batch of
        ``batch_size`` pairs (``2 * batch_size``), at least 2."""
        return max(2, 2 * self.config.batch_size // self.settings.frames)

    def epoch_batches(
        self, store: DemoStore, preprocess: Preprocess, epoch: int, rank: int, world: int
    ) -> Batches:
        # One budget: as many batches as the pair methods run, of about as many images.
        pairs = len(
            pair_plan(self.config, self.frames, self.cameras, epoch).shard(
                rank, world, self.config.batch_size
            )
        )
        plan = SequencePlan.draw(
            self.frames,
            self.cameras,
            seed=self.config.seed,
            epoch=epoch,
            batches=max(1, pairs // self.config.batch_size),
            sequences=self.sequences() * world,
            frames_per_sequence=self.settings.frames,
        )
        sequences = SequenceBatches(
            store, plan.shard(rank, world), preprocess, seed=self.config.seed + epoch
        )
        return sequences, [[b] for b in range(len(sequences))]

    def images(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int]:
        return batch["images"], 0

    def loss(
        self,
        h: torch.Tensor,
        z: torch.Tensor | None,
        n: int,
        batch: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        times = batch["times"].to(h.device)
        return tcc_loss(
            h.view(*times.shape, -1),
            times,
            temperature=self.settings.temperature,
            variance_lambda=self.settings.variance_lambda,
        )
