"""The four training objectives: CLfD's NT-Xent, TCN's triplet loss, CMC's memory-bank NCE and
TCC's cycle-back regression.

All four work unchanged under DistributedDataParallel: NT-Xent gathers the projections of
every rank (with gradients) so its negatives are the global batch, the triplet loss is a
per-sample mean, CMC gathers features to update its memory banks identically on all ranks, and
TCC gathers every rank's sequences (with gradients) so it cycles between all of them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from clfd import InvalidInputError

__all__ = ["CMCLoss", "nt_xent", "tcc_loss", "triplet_loss"]


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def _gather_with_grad(x: torch.Tensor) -> torch.Tensor:
    if not _distributed():
        return x
    from torch.distributed.nn.functional import all_gather

    return torch.cat(all_gather(x), dim=0)


@torch.no_grad()
def _gather(x: torch.Tensor) -> torch.Tensor:
    if not _distributed():
        return x
    parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts, dim=0)


def nt_xent(z_a: torch.Tensor, z_b: torch.Tensor, temperature: float = 0.5) -> torch.Tensor:
    """SimCLR's NT-Xent: row ``i`` of ``z_a`` and row ``i`` of ``z_b`` are a positive pair (the
    same step from two cameras); the other ``2(N-1)`` rows of the batch are its negatives.
    Cosine similarity, divided by ``temperature``; mean over all ``2N`` anchors."""
    if z_a.shape != z_b.shape or z_a.ndim != 2:
        raise InvalidInputError(f"nt_xent wants two N x D tensors, got {z_a.shape} and {z_b.shape}")
    z = F.normalize(torch.cat([_gather_with_grad(z_a), _gather_with_grad(z_b)]).float(), dim=1)
    n = z.shape[0] // 2
    logits = z @ z.T / temperature
    logits.fill_diagonal_(float("-inf"))
    targets = torch.cat([torch.arange(n, 2 * n), torch.arange(n)]).to(z.device)
    return F.cross_entropy(logits, targets)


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
    addition: ``sigma^2`` is floored at 1e-12 before the log (TCC takes the log as is).
    """
    if embeddings.ndim != 3 or times.shape != embeddings.shape[:2]:
        raise InvalidInputError(
            f"tcc_loss wants S x T x D embeddings and S x T times, got "
            f"{tuple(embeddings.shape)} and {tuple(times.shape)}"
        )
    x = _gather_with_grad(embeddings.float())
    t = _gather(times.float().to(x.device))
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


class CMCLoss(nn.Module):
    """Contrastive Multiview Coding (softmax variant) with one memory bank per camera.

    ``banks[c, i]`` holds the L2-normalised embedding of step ``i`` from camera ``c``. Each
    anchor is scored against the positive camera's bank at its own step and at ``negatives``
    random steps, and the positive against the anchor camera's bank likewise, both divided by
    ``temperature``; the loss is the cross-entropy of picking the own step. Banks are then
    updated with momentum: ``bank <- normalise(m * bank + (1 - m) * feature)``.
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
        world = dist.get_world_size() if _distributed() else 1
        rank = dist.get_rank() if _distributed() else 0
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
        features, camera, index = _gather(features), _gather(camera), _gather(index)
        camera, index = camera.to(self.banks.device), index.to(self.banks.device)
        old = self.banks[camera, index]
        self.banks[camera, index] = F.normalize(
            self.momentum * old + (1 - self.momentum) * features.to(self.banks.device), dim=1
        )
