"""The methods registry (#30): a method is one class in one file plus a registry line, and the
trainer asks the method, never its name. A tiny method defined here trains, checkpoints its own
state and resumes through the same ``train()`` as the four built-in ones."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import pytest
import torch
import torch.nn.functional as F
from clfd import InvalidInputError
from clfd.cli import command_parser
from clfd.config import TrainConfig
from clfd.flags import setting
from clfd.methods import METHODS, PairMethod
from clfd.train import train


@dataclass
class CosineSettings:
    weight: float = setting(1.0, "cosine_weight")
    """Cosine: weight of the loss"""

    def validate(self) -> None:
        if self.weight <= 0:
            raise InvalidInputError(f"cosine_weight must be positive, got {self.weight}")


class Cosine(PairMethod):
    """Pulls the two views of a step together by cosine similarity and pushes the batch's mean
    embedding to zero (so it does not collapse); counts the batches it has seen, as state."""

    name: ClassVar[str] = "cosine"
    settings_class: ClassVar[type] = CosineSettings
    summary: ClassVar[str] = "Cosine (a test method)"

    def __init__(self, config, cameras, frames) -> None:
        super().__init__(config, cameras, frames)
        self.batches = 0

    def state(self) -> dict[str, Any]:
        return {"cosine_batches": self.batches}

    def load_state(self, state: dict[str, Any]) -> None:
        self.batches = state["cosine_batches"]

    def loss(self, h, z, n, batch) -> torch.Tensor:
        self.batches += 1
        a, p = F.normalize(h[:n], dim=1), F.normalize(h[n : 2 * n], dim=1)
        spread = torch.cat([a, p]).mean(0).pow(2).sum()
        return self.settings.weight * ((1 - (a * p).sum(1)).mean() + spread)


@pytest.fixture
def cosine(monkeypatch):
    monkeypatch.setitem(METHODS, "cosine", Cosine)
    return Cosine


def _config(data: str, out, **changes) -> TrainConfig:
    settings: dict[str, Any] = dict(
        data=data, out=str(out), method="cosine", cameras=["front", "top"], batch_size=16,
        epochs=2, lr=1e-3, frame_stride=2, progress=False, tensorboard=False, precision="fp32",
    )  # fmt: skip
    settings.update(changes)
    return TrainConfig(**settings)


def test_a_method_registered_in_one_line_trains_checkpoints_and_resumes(
    tiny_demos, tmp_path, cosine
):
    straight = train(_config(tiny_demos, tmp_path / "straight"))
    assert [r["epoch"] for r in straight.history] == [0, 1, 2]
    assert all(r["loss"] > 0 for r in straight.history[1:])
    full = torch.load(tmp_path / "straight/last.pt", weights_only=False)
    assert full["config"]["method"] == "cosine" and full["cosine_batches"] > 0
    assert "head" not in full and "cmc" not in full  # only what the method keeps

    train(_config(tiny_demos, tmp_path / "resumed", epochs=1))
    half = torch.load(tmp_path / "resumed/last.pt", weights_only=False)
    train(_config(tiny_demos, tmp_path / "resumed"))
    resumed = torch.load(tmp_path / "resumed/last.pt", weights_only=False)
    assert 0 < half["cosine_batches"] < resumed["cosine_batches"] == full["cosine_batches"]
    for key, value in full["encoder"].items():
        torch.testing.assert_close(resumed["encoder"][key], value, rtol=0, atol=0, msg=key)


def test_a_registered_method_is_a_choice_with_its_settings_checked(cosine):
    assert "cosine" in command_parser("train").format_help()
    config = TrainConfig(data="-", method="cosine")
    assert config.settings == CosineSettings()
    assert config.flat()["cosine_weight"] == 1.0 and "cosine" not in config.record()
    with pytest.raises(InvalidInputError, match="method must be one of"):
        TrainConfig(data="-", method="cosin").validate()


def test_every_built_in_method_has_its_settings_as_a_config_field_and_flags():
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    help_text = command_parser("train").format_help()
    for name, method in METHODS.items():
        assert isinstance(fields[name].default_factory(), method.settings_class)  # type: ignore[misc]
        assert f"--method {name})" in help_text  # its flag group
        for f in dataclasses.fields(method.settings_class):
            assert "--" + f.metadata["flag"].replace("_", "-") in help_text
