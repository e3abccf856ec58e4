"""Image encoders (``resnet18``, ``tcn``) to 32-d embeddings, and CLfD's projection head.

ImageNet weights cannot be downloaded on our machines, so encoders start from random
initialisation; ``weights=PATH`` loads a torchvision state dict of the backbone from a local file
(``resnet18-f37072fd.pth`` or ``inception_v3_google-0cc3c7bd.pth`` as torchvision saves them).

    >>> encoder = build_encoder("resnet18", embedding_dim=32)
    >>> encoder(torch.zeros(2, 3, 64, 64)).shape
    torch.Size([2, 32])
"""

from __future__ import annotations

import os
from collections import OrderedDict

import torch
import torchvision
from torch import nn

from clfd import DataError, InvalidInputError

__all__ = ["ENCODERS", "ProjectionHead", "SpatialSoftmax", "TCNEncoder", "build_encoder"]

ENCODERS = ("resnet18", "tcn")

# Inception-v3's layers up to Mixed_5d, in torchvision's attribute names (so its weights load).
_INCEPTION_TRUNK = (
    "Conv2d_1a_3x3",
    "Conv2d_2a_3x3",
    "Conv2d_2b_3x3",
    "maxpool1",
    "Conv2d_3b_1x1",
    "Conv2d_4a_3x3",
    "maxpool2",
    "Mixed_5b",
    "Mixed_5c",
    "Mixed_5d",
)


class SpatialSoftmax(nn.Module):
    """Per channel, the softmax-weighted mean image position (x, y in [-1, 1]): ``B x 2C``."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        b, c, h, w = features.shape
        weights = features.flatten(2).float().softmax(dim=-1).view(b, c, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=features.device)
        xs = torch.linspace(-1.0, 1.0, w, device=features.device)
        x = (weights.sum(dim=2) * xs).sum(dim=-1)
        y = (weights.sum(dim=3) * ys).sum(dim=-1)
        return torch.cat([x, y], dim=1)


class TCNEncoder(nn.Module):
    """The TCN paper's encoder: Inception-v3 to Mixed_5d, two 3x3 conv layers (512, 512),
    spatial softmax, fully connected to ``embedding_dim``. Works from 64 px up."""

    def __init__(self, embedding_dim: int = 32) -> None:
        super().__init__()
        inception = torchvision.models.inception_v3(
            weights=None, aux_logits=False, init_weights=True, transform_input=False
        )
        self.trunk = nn.Sequential(
            OrderedDict((name, getattr(inception, name)) for name in _INCEPTION_TRUNK)
        )
        self.head = nn.Sequential(
            nn.Conv2d(288, 512, 3, padding=1, bias=False),
            nn.BatchNorm2d(512),
            nn.ReLU(inplace=True),
            nn.Conv2d(512, 512, 3, padding=1, bias=False),
            nn.BatchNorm2d(512),
            nn.ReLU(inplace=True),
        )
        self.spatial_softmax = SpatialSoftmax()
        self.fc = nn.Linear(2 * 512, embedding_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.fc(self.spatial_softmax(self.head(self.trunk(images))))

    def load_backbone(self, state: dict[str, torch.Tensor]) -> int:
        return _load_matching(self.trunk, state, what="Inception-v3")


class ResNet18Encoder(nn.Module):
    """torchvision's ResNet18 with its final layer replaced by ``512 -> embedding_dim``."""

    def __init__(self, embedding_dim: int = 32) -> None:
        super().__init__()
        self.net = torchvision.models.resnet18(weights=None)
        self.net.fc = nn.Linear(self.net.fc.in_features, embedding_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images)

    def load_backbone(self, state: dict[str, torch.Tensor]) -> int:
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        return _load_matching(self.net, state, what="ResNet18")


def _load_matching(module: nn.Module, state: dict[str, torch.Tensor], *, what: str) -> int:
    own = module.state_dict()
    matching = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    missing = [k for k in own if k not in matching and not k.endswith("num_batches_tracked")]
    if not matching or len(missing) > len(own) // 10:
        raise DataError(
            f"the weights file is not a torchvision {what} state dict: {len(matching)} of "
            f"{len(own)} tensors match (first missing: {missing[:3]})"
        )
    module.load_state_dict(matching, strict=False)
    return len(matching)


class ProjectionHead(nn.Module):
    """CLfD's projector g: ``embedding_dim -> embedding_dim`` (ReLU) ``-> out_dim``; the loss
    sees its output z, everything downstream the encoder's h."""

    def __init__(self, embedding_dim: int = 32, out_dim: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(embedding_dim, embedding_dim),
            nn.ReLU(inplace=True),
            nn.Linear(embedding_dim, out_dim),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)


def build_encoder(
    name: str, *, embedding_dim: int = 32, weights: str | os.PathLike[str] | None = None
) -> nn.Module:
    """The encoder ``name`` (``resnet18`` or ``tcn``), from random init or a local weights file.

    Raises:
        InvalidInputError: an unknown name.
        DataError: a weights file that is not a state dict or does not fit the backbone.
        FileNotFoundError: ``weights`` does not exist.
    """
    if name == "resnet18":
        encoder: nn.Module = ResNet18Encoder(embedding_dim)
    elif name == "tcn":
        encoder = TCNEncoder(embedding_dim)
    else:
        raise InvalidInputError(f"unknown encoder {name!r}; choose from {', '.join(ENCODERS)}")
    if weights:
        if not os.path.isfile(weights):
            raise FileNotFoundError(f"encoder weights {os.fspath(weights)!r} do not exist")
        try:
            state = torch.load(weights, map_location="cpu", weights_only=True)
        except Exception as e:  # a text file gave KeyError, a foreign pickle UnpicklingError
            raise DataError(
                f"encoder weights {os.fspath(weights)!r} are not a torch state dict file ({e!r})"
            ) from None
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise DataError(
                f"encoder weights {os.fspath(weights)!r} hold a {type(state).__name__}, "
                "not a state dict"
            )
        encoder.load_backbone(state)  # type: ignore[operator]
    return encoder
