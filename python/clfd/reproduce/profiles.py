"""What ``clfd reproduce`` runs: a :class:`Profile` (data set, training, evaluation and agents'
settings, and which runs) and :data:`PROFILES` (quick, standard, invariant, paper), and how a
profile is sized to the machine it runs on: the timed estimate of its training
(:func:`estimate_training_seconds`) and the epochs its budget allows (:func:`fit_to_budget`)."""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from clfd import DataError, rundir
from clfd.config import TrainConfig
from clfd.embed import resolve_bf16
from clfd.encoders import ProjectionHead, build_encoder
from clfd.evaluate import CLASSIFIER_EPOCHS
from clfd.methods import METHODS
from clfd.rl import RLConfig
from clfd.train import Trainable, prepare_for_training, resolve_device


@dataclass(frozen=True)
class DataConfig:
    """The data set a profile generates (``clfd gen-demos``'s settings)."""

    demos: int
    """demonstrations"""
    splits: tuple[int, int, int]
    """train / val / test demos"""
    resolution: int
    """frame side in pixels"""
    random_cameras: int = 0
    """cameras drawn per demo beside the fixed five (``clfd gen-demos --random-cameras``)"""


@dataclass(frozen=True)
class StageConfig:
    """The stage-classification evaluation (:func:`clfd.evaluate.stage_classification`)."""

    images: int = 4000
    """training images of the linear classifier"""
    test_images: int = 200
    """its test images"""
    epochs: int = CLASSIFIER_EPOCHS
    """its full-batch epochs"""


@dataclass(frozen=True)
class Profile:
    """What ``clfd reproduce`` runs, composed as LeRobot's ``TrainPipelineConfig``: the data
    set, the training settings every encoder run shares (``train``; each run is it with its
    method, encoder, seed, image size and cameras put in by ``dataclasses.replace``), the
    stage-classification evaluation and the agents' settings (``rl``, likewise per agent), and
    which runs to make. ``quick``, ``standard``, ``invariant`` and ``paper`` are in
    :data:`PROFILES`."""

    name: str
    data: DataConfig
    train: TrainConfig
    methods: tuple[str, ...]
    encoders: tuple[str, ...]
    seeds: tuple[int, ...]
    image_sizes: dict[str, int]  # encoder input side per encoder (0 = the data's resolution)
    seen_cameras: tuple[str, ...] = ("front", "top", "overhead")
    # Also train on the data set's random cameras (#28); validation, stage classification
    # and every figure stay on the fixed cameras, so the unseen ones stay unseen.
    train_on_random_cameras: bool = False
    stage: StageConfig = field(default_factory=StageConfig)
    rl: RLConfig = field(default_factory=RLConfig)
    rl_encoder: str = "tcn"  # the paper's RL figure uses the TCN encoder
    rl_seeds: tuple[int, ...] | None = None  # None: the profile's seeds
    rl_methods: tuple[str, ...] | None = None  # embedding agents (None: the profile's methods)
    suite: bool = True  # the temporal evaluation suite (clfd.suite) on every run
    notes: tuple[str, ...] = field(default_factory=tuple)
    # Training seconds the profile may take on the machine it runs on: where the timed
    # estimate says more, `clfd reproduce` trains fewer epochs (at least 1) and says so.
    training_budget_s: float | None = None


PROFILES = {
    "quick": Profile(
        name="quick",
        data=DataConfig(demos=10, splits=(6, 2, 2), resolution=64),
        train=TrainConfig(epochs=4, batch_size=16, lr=1e-4, frame_stride=3, eval_every=1),
        image_sizes={"resnet18": 0, "tcn": 0},
        # The paper's three methods: TCC and the temporal suite would take make demo past its
        # 15 minutes (4 more training runs, 16 suite runs); `--methods` and `clfd suite` add them.
        methods=("clfd", "tcn", "cmc"),
        suite=False,
        encoders=("resnet18", "tcn"),
        seeds=(0, 1),
        stage=StageConfig(images=2000, test_images=500),
        rl=RLConfig(episodes=10, eval_episodes=10, demo_episodes=40, demo_cloning=1.0),
        rl_seeds=(0,),
        rl_methods=("clfd",),  # and the oracle; the claims row needs TCN and CMC agents too
        # make demo's 15 minutes on the slowest CPU seen: data, evaluation and RL take the rest.
        training_budget_s=6 * 60,
        notes=(
            "quick profile: a smoke-sized run of the whole chain on a 2-core CPU (10 demos at "
            "64 px, 4 short epochs on every 3rd step, 2 seeds; RL: the CLfD and oracle agents, "
            "one seed, 10 episodes on fresh scripted scenes after 40 demo episodes with the "
            "cloning loss, judged on 10 held-out scenes); its numbers "
            "show the chain works and the early trend, not the paper's converged values: with "
            "2 seeds the intervals are wide (t quantile 12.7) and most verdicts are ties",
        ),
    ),
    "standard": Profile(
        name="standard",
        data=DataConfig(demos=20, splits=(12, 4, 4), resolution=64),
        train=TrainConfig(epochs=20, batch_size=32, lr=3e-4, frame_stride=3, eval_every=1),
        image_sizes={"resnet18": 0, "tcn": 0},
        # The committed result (docs/results/standard) was made before TCC and the temporal
        # suite came: the profile keeps to it, so that its command reproduces that result.
        methods=("clfd", "tcn", "cmc"),
        suite=False,
        encoders=("resnet18", "tcn"),
        seeds=(0, 1, 2),
        stage=StageConfig(images=4000, test_images=1000),
        rl=RLConfig(
            episodes=20,
            eval_episodes=10,
            demo_episodes=8,
            demo_cloning=1.0,
            scenes="demos",  # as its committed result was made, before scripted scenes came
        ),
        notes=(
            "standard profile: sized to answer the paper's questions on a 2-core CPU in about "
            "three hours (training: 2.5 h on a Zen 3 in fp32; 20 demos at 64 px, 12/4/4 "
            "split, 3 seeds, 20 epochs on every 3rd step "
            "at the paper's batch 32 and lr 3e-4); RL is 20 episodes per agent with 8 "
            "demo episodes and the behaviour-cloning loss (the paper has neither), judged on "
            "10 held-out episodes",
        ),
    ),
    "invariant": Profile(
        name="invariant",
        # The invariance study's data set and budget (python -m clfd.bench.invariance), with
        # its winning ingredient: 8 random cameras per demo to train on (#28).
        data=DataConfig(demos=36, splits=(24, 6, 6), resolution=64, random_cameras=8),
        train=TrainConfig(epochs=10, batch_size=16, lr=3e-4, frame_stride=3, eval_every=1),
        train_on_random_cameras=True,
        image_sizes={"tcn": 0},
        methods=("clfd", "tcn", "cmc"),
        suite=False,
        encoders=("tcn",),
        seeds=(0, 1, 2),
        stage=StageConfig(images=2000, test_images=500),
        rl=RLConfig(episodes=20, eval_episodes=10, demo_episodes=8, demo_cloning=1.0),
        notes=(
            "invariant profile: the viewpoint-invariance study's winning setting as a whole "
            "reproduction (docs/results/invariance): 36 demos at 64 px, 24/6/6, each with 8 "
            "random cameras beside the fixed five (none within 20 degrees of the right "
            "camera's viewing direction); encoders trained on front, top, overhead and the "
            "random cameras, validated on front, top and overhead, so right and wrist stay "
            "unseen; TCN encoder, 10 epochs, batch 16, 3 seeds",
        ),
    ),
    "paper": Profile(
        name="paper",
        data=DataConfig(demos=150, splits=(100, 25, 25), resolution=299),
        train=TrainConfig(epochs=1000, batch_size=32, lr=3e-4, frame_stride=1, eval_every=25),
        image_sizes={"resnet18": 224, "tcn": 299},
        methods=tuple(METHODS),
        encoders=("resnet18", "tcn"),
        seeds=(0, 1, 2),
        rl=RLConfig(actions="joint"),
        notes=(
            "paper profile: the paper's settings (150 demos, 1000 epochs, batch 32, "
            "validation every 25 epochs); meant for a GPU",
        ),
    ),
}


def training_run(
    profile: Profile,
    method: str,
    encoder: str,
    seed: int,
    *,
    data_path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    cameras: list[str],
    eval_cameras: list[str],
    progress: bool,
) -> TrainConfig:
    """The config of one encoder run: the profile's shared training settings with the run's
    own."""
    return dataclasses.replace(
        profile.train,
        method=method,
        encoder=encoder,
        seed=seed,
        data=str(data_path),
        out=str(out),
        cameras=list(cameras),
        eval_cameras=list(eval_cameras),
        image_size=profile.image_sizes.get(encoder, 0),
        progress=progress,
    )


# Steps per demo of the scripted demonstrator (168-200, mean 182, in a 20-demo set): what an
# estimate made before the data set exists assumes.
STEPS_PER_DEMO = 182


def estimate_training_seconds(profile: Profile, timed_steps: int = 2) -> dict[str, Any]:
    """The profile's training wall time, extrapolated from a few timed training steps and
    validation forwards per encoder on the device ``clfd train`` would use: what to expect
    before committing hours (the paper profile on a GPU, say). Evaluation and RL come on top."""
    config = profile.train
    device = resolve_device(config)
    bf16 = resolve_bf16(config.precision, device)
    train_demos, val_demos, _ = profile.data.splits
    pairs_per_epoch = math.ceil(train_demos * STEPS_PER_DEMO / config.frame_stride)
    val_images = val_demos * STEPS_PER_DEMO * len(profile.seen_cameras)
    evals = math.ceil(config.epochs / config.eval_every) + 1
    total, rates = 0.0, {}
    for encoder in profile.encoders:
        size = profile.image_sizes.get(encoder) or profile.data.resolution
        rate = _timed_rates(encoder, size, profile, device, bf16, timed_steps)
        rates[encoder] = rate
        for method in profile.methods:
            views = METHODS[method].views
            per_run = config.epochs * pairs_per_epoch * views / rate["train"]
            per_run += evals * val_images / rate["inference"]
            total += per_run * len(profile.seeds)
    return {"seconds": total, "device": str(device), "bf16": bf16, "images_per_s": rates}


def _timed_rates(
    encoder: str, size: int, profile: Profile, device: torch.device, bf16: bool, steps: int
) -> dict[str, float]:
    """Training and inference images/s of ``encoder`` at ``size`` px, the profile's batch."""
    torch.manual_seed(0)
    model = Trainable(build_encoder(encoder), ProjectionHead())
    optimizer, channels_last = prepare_for_training(model, device, bf16, profile.train.lr)
    memory = torch.channels_last if channels_last else torch.contiguous_format
    x = torch.randn(2 * profile.train.batch_size, 3, size, size, device=device)
    x = x.contiguous(memory_format=memory)

    def train_step() -> None:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            _, z = model(x)
        assert z is not None
        loss = z.float().square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def forward() -> None:
        with torch.inference_mode(), torch.autocast(device.type, torch.bfloat16, bf16):
            model.encoder(x)

    rate = {}
    for name, fn in (("train", train_step), ("inference", forward)):
        fn()  # warm-up
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(steps):
            fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        rate[name] = steps * x.shape[0] / (time.perf_counter() - start)
    return rate


def fit_to_budget(
    profile: Profile, estimate_s: float, out: pathlib.Path
) -> tuple[Profile, str | None]:
    """The profile with as many epochs as its ``training_budget_s`` allows by the timed
    estimate (at least 1), and a sentence saying so; unchanged (and None) without a budget or
    within it. The choice is kept in ``out/budget.json``, so that a resumed run trains the
    epochs the first one chose."""
    budget = profile.training_budget_s
    if budget is None:
        return profile, None
    record = out / "budget.json"
    if record.exists():
        chosen = rundir.read_json(record)
        if (
            not all(
                isinstance(chosen.get(k), (int, float))
                for k in ("epochs", "estimate_s", "budget_s")
            )
            or not isinstance(chosen["epochs"], int)
            or chosen["epochs"] < 1
        ):
            raise DataError(
                f"{record} is not the budget clfd reproduce writes (epochs, estimate_s, "
                "budget_s); delete it to estimate again"
            )
    else:
        epochs = profile.train.epochs
        fitted = max(1, min(epochs, math.floor(epochs * budget / max(estimate_s, 1e-9))))
        chosen = {"epochs": fitted, "estimate_s": estimate_s, "budget_s": budget}
        out.mkdir(parents=True, exist_ok=True)
        rundir.write_json(record, chosen)
    if chosen["epochs"] == profile.train.epochs:
        return profile, None
    note = (
        f"epochs cut from {profile.train.epochs} to {chosen['epochs']} on this machine: the "
        f"timed estimate of the training was {chosen['estimate_s'] / 60:.1f} min against the "
        f"profile's budget of {chosen['budget_s'] / 60:.0f} min (kept in {record})"
    )
    train = dataclasses.replace(profile.train, epochs=chosen["epochs"])
    return dataclasses.replace(profile, train=train, notes=(*profile.notes, note)), note
