"""The whole chain in one command: ``clfd reproduce --profile quick|paper [--out DIR]``.

1. generate the data set when absent (or take ``--data``),
2. train every method x encoder x seed on the seen cameras (resumable runs),
3. evaluate each run's best checkpoint: test-split alignment error and stage classification,
4. train DDPG + HER agents on each method's embeddings and an oracle (box position goal),
5. write ``report.md`` with the tables beside the paper's numbers, the plots, the configs,
   the software versions, the rendering adapter and the wall times (:mod:`clfd.report`).

:func:`reproduce` calls one function per stage in turn (:func:`make_data`,
:func:`train_encoders`, :func:`evaluate_encoders`, :func:`train_agents`, then the report's).

Every stage keeps its results in ``DIR`` (``runs/``, ``eval/``, ``rl/``), so a rerun resumes where a
kill stopped it and only redoes what is missing.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import pathlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from clfd import DataError, data, flags, report, rundir, suite
from clfd.config import METHODS, TrainConfig
from clfd.embed import load_checkpoint
from clfd.encoders import ProjectionHead, build_encoder
from clfd.evaluate import (
    StageSet,
    split_alignment_error,
    stage_baselines,
    stage_classification,
)
from clfd.report import PAPER_ALIGNMENT as PAPER_ALIGNMENT
from clfd.report import PAPER_STAGE as PAPER_STAGE
from clfd.report import claims_table, read_jsonl, run_name
from clfd.rl import RLConfig, plot_rewards, train_agent
from clfd.train import (
    Trainable,
    prepare_for_training,
    resolve_bf16,
    resolve_device,
    train,
)

__all__ = ["PROFILES", "DataConfig", "Profile", "StageConfig", "reproduce", "training_run"]


@dataclass(frozen=True)
class DataConfig:
    """The data set a profile generates (``clfd gen-demos``'s settings)."""

    demos: int
    """demonstrations"""
    splits: tuple[int, int, int]
    """train / val / test demos"""
    resolution: int
    """frame side in pixels"""


@dataclass(frozen=True)
class StageConfig:
    """The stage-classification evaluation (:func:`clfd.evaluate.stage_classification`)."""

    images: int = 4000
    """training images of the linear classifier"""
    test_images: int = 200
    """its test images"""
    epochs: int = 500
    """its full-batch epochs"""


@dataclass(frozen=True)
class Profile:
    """What ``clfd reproduce`` runs, composed as LeRobot's ``TrainPipelineConfig``: the data
    set, the training settings every encoder run shares (``train``; each run is it with its
    method, encoder, seed, image size and cameras put in by ``dataclasses.replace``), the
    stage-classification evaluation and the agents' settings (``rl``, likewise per agent), and
    which runs to make. ``quick``, ``standard`` and ``paper`` are in :data:`PROFILES`."""

    name: str
    data: DataConfig
    train: TrainConfig
    methods: tuple[str, ...]
    encoders: tuple[str, ...]
    seeds: tuple[int, ...]
    image_sizes: dict[str, int]  # encoder input side per encoder (0 = the data's resolution)
    seen_cameras: tuple[str, ...] = ("front", "top", "overhead")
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
    "paper": Profile(
        name="paper",
        data=DataConfig(demos=150, splits=(100, 25, 25), resolution=299),
        train=TrainConfig(epochs=1000, batch_size=32, lr=3e-4, frame_stride=1, eval_every=25),
        image_sizes={"resnet18": 224, "tcn": 299},
        methods=METHODS,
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
    bf16 = resolve_bf16(config, device)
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
            views = 3 if method == "tcn" else 2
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


# Bump when an evaluation row changes shape: cached rows of another format are recomputed.
EVAL_FORMAT = 3  # 3: stage cells carry by_demo and by_phase counts (#27)


Say = Callable[[str], None]
Run = tuple[str, str, int]  # method, encoder, seed


def reproduce(
    profile: Profile,
    out: str | os.PathLike[str],
    *,
    data_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> pathlib.Path:
    """Runs (or resumes) the chain and returns the path of ``report.md``. ``out`` is held
    while it runs (:func:`clfd.rundir.exclusive`): a second reproduction into it is refused."""
    with rundir.exclusive(out, "clfd reproduce"):
        return _reproduce(profile, pathlib.Path(out), data_dir=data_dir, progress=progress)


def _reproduce(
    profile: Profile,
    out: pathlib.Path,
    *,
    data_dir: str | os.PathLike[str] | None,
    progress: bool,
) -> pathlib.Path:
    rundir.write_json(out / "profile.json", dataclasses.asdict(profile))
    wall: dict[str, float] = {}
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda m: None)

    start = time.perf_counter()
    data_path = make_data(profile, out, data_dir, say=say, progress=progress)
    store = data.DemoStore(str(data_path))
    data.check_generator(store)
    seen = [c for c in profile.seen_cameras if c in store.cameras]
    if len(seen) < 2:
        seen = list(store.cameras[:3])
    unseen = [c for c in store.cameras if c not in seen]
    wall["data"] = time.perf_counter() - start

    start = time.perf_counter()
    runs = [(m, e, s) for e in profile.encoders for m in profile.methods for s in profile.seeds]
    train_encoders(profile, out, data_path, runs, seen, say=say, progress=progress)
    wall["training"] = time.perf_counter() - start

    start = time.perf_counter()
    results, stage_sets, baselines = evaluate_encoders(profile, out, store, runs, seen, say=say)
    wall["evaluation"] = time.perf_counter() - start

    start = time.perf_counter()
    rl_results = train_agents(profile, out, data_path, store, seen, say=say, progress=progress)
    wall["reinforcement learning"] = time.perf_counter() - start

    start = time.perf_counter()
    say("[5/5] report")
    figures = report.figures(profile, out, store, runs, seen)
    wall["report"] = time.perf_counter() - start
    path = report.write_report(
        profile,
        out,
        store,
        data_path,
        seen,
        unseen,
        runs,
        results,
        figures,
        wall,
        stage_sets,
        rl_results,
        baselines,
    )
    rl_rows = {
        label: [{k: v for k, v in r.items() if k != "rewards"} for r in agent_runs]
        for label, agent_runs in rl_results.items()
    }
    if profile.suite:  # the temporal suite, as its own section (clfd.suite)
        say("[5/5] temporal evaluation suite")
        suites = suite.evaluate_runs(out, store, runs, seen=seen, seeds=profile.seeds, say=say)
        suite.add_to_report(path, suite.report_section(suites))
    rundir.write_json(
        out / "results.json", {"runs": results, "stage_baselines": baselines, "rl": rl_rows}
    )
    return path


def make_data(
    profile: Profile,
    out: pathlib.Path,
    data_dir: str | os.PathLike[str] | None,
    *,
    say: Say,
    progress: bool,
) -> pathlib.Path:
    """Stage 1: the data set, ``data_dir`` when given, else generated (or resumed) in
    ``out/data``; returns its path."""
    data_path = pathlib.Path(data_dir) if data_dir else out / "data"
    if data_dir is None:
        settings = profile.data
        say(f"[1/5] data set: {settings.demos} demos at {settings.resolution} px -> {data_path}")
        generated = data.generate(
            data_path,
            demos=settings.demos,
            resolution=settings.resolution,
            splits=settings.splits,
            progress=progress,
        )
        if generated["given_up"]:
            raise RuntimeError(f"data generation gave up: {generated}")
    return data_path


def train_encoders(
    profile: Profile,
    out: pathlib.Path,
    data_path: pathlib.Path,
    runs: list[Run],
    seen: list[str],
    *,
    say: Say,
    progress: bool,
) -> None:
    """Stage 2: every run of ``runs`` trained (or resumed) on the ``seen`` cameras into
    ``out/runs/<run>``."""
    for k, (method, encoder, seed) in enumerate(runs):
        name = run_name(method, encoder, seed)
        say(f"[2/5] training {k + 1}/{len(runs)}: {name}")
        train(
            training_run(
                profile,
                method,
                encoder,
                seed,
                data_path=data_path,
                out=out / "runs" / name,
                cameras=seen,
                progress=progress,
            )
        )


def evaluate_encoders(
    profile: Profile,
    out: pathlib.Path,
    store: data.DemoStore,
    runs: list[Run],
    seen: list[str],
    *,
    say: Say,
) -> tuple[dict[str, dict[str, Any]], dict[int, StageSet], dict[int, dict[str, Any]]]:
    """Stage 3: each run's best checkpoint evaluated (test-split alignment error, stage
    classification where the demos have robot state), each row cached in
    ``out/eval/<run>.json``, and per seed the stage classification of the baselines
    (:func:`clfd.evaluate.stage_baselines`: untrained encoders, raw pixels, time only), cached
    in ``out/eval/baselines-s<seed>.json``; returns the rows by run name, the stage sets by
    seed and the baselines by seed."""
    has_stages = all(d["has_robot_state"] for d in store.demos())
    stage_sets: dict[int, StageSet] = {}
    if has_stages:  # one draw per seed: the seed follows every random choice of a run
        for seed in profile.seeds:
            stage_sets[seed] = StageSet.draw(
                store, images=profile.stage.images, test_images=profile.stage.test_images, seed=seed
            )
    results: dict[str, dict[str, Any]] = {}
    for method, encoder, seed in runs:
        name = run_name(method, encoder, seed)
        cached = out / "eval" / f"{name}.json"
        best = out / "runs" / name / "best.pt"
        if cached.exists() and cached.stat().st_mtime >= best.stat().st_mtime:
            row = rundir.read_cache(cached, EVAL_FORMAT)
            if row is not None:
                results[name] = row
                continue
        say(f"[3/5] evaluating {name}")
        model, config = load_checkpoint(best)
        history = read_jsonl(out / "runs" / name / "metrics.jsonl")
        trained = [r for r in history if r["epoch"] > 0]
        best_row = min(trained, key=lambda r: r["val_alignment_error"])
        test = split_alignment_error(model, config, store, seen)
        row = {
            "format": EVAL_FORMAT,
            "method": method,
            "encoder": encoder,
            "seed": seed,
            "best_epoch": best_row["epoch"],
            "last_epoch": trained[-1]["epoch"],
            "best_val_alignment_error": best_row["val_alignment_error"],
            "best_val_alignment_error_raw": best_row.get("val_alignment_error_raw"),
            "test_alignment_error": test["normalised"],
            "test_alignment_error_raw": test["raw"],
            "untrained_val_alignment_error": history[0]["val_alignment_error"],
            "train_wall_s": history[-1]["wall_s"],
            "images_per_s": float(np.mean([r["images_per_s"] for r in trained] or [0])),
        }
        if stage_sets:
            row["stage"] = stage_classification(
                model,
                config,
                store,
                stage_sets[seed],
                seen=seen,
                epochs=profile.stage.epochs,
                seed=seed,
            )
        cached.parent.mkdir(exist_ok=True)
        rundir.write_json(cached, row)
        results[name] = row
    baselines: dict[int, dict[str, Any]] = {}
    for seed in stage_sets:
        cached = out / "eval" / f"baselines-s{seed}.json"
        row = rundir.read_cache(cached, EVAL_FORMAT)
        if row is not None and isinstance(row.get("stage"), dict):
            baselines[seed] = row["stage"]
            continue
        say(f"[3/5] stage classification baselines, seed {seed}")
        first = {e: m for m, e, s in reversed(runs) if s == seed}  # one run per encoder
        configs = {
            e: load_checkpoint(out / "runs" / run_name(m, e, seed) / "best.pt")[1]
            for e, m in first.items()
        }
        baselines[seed] = stage_baselines(
            store, stage_sets[seed], configs, seen=seen, epochs=profile.stage.epochs, seed=seed
        )
        rundir.write_json(cached, {"format": EVAL_FORMAT, "stage": baselines[seed]})
    return results, stage_sets, baselines


def train_agents(
    profile: Profile,
    out: pathlib.Path,
    data_path: pathlib.Path,
    store: data.DemoStore,
    seen: list[str],
    *,
    say: Say,
    progress: bool,
) -> dict[str, list[dict[str, Any]]]:
    """Stage 4: DDPG + HER agents on each method's embeddings and the oracle, into
    ``out/rl/<run>`` (none without robot state or RL episodes); returns their results by
    method."""
    has_stages = all(d["has_robot_state"] for d in store.demos())
    rl_results: dict[str, list[dict[str, Any]]] = {}
    rl_encoder = profile.rl_encoder if profile.rl_encoder in profile.encoders else None
    if has_stages and profile.rl.episodes > 0:
        rl_methods = profile.rl_methods if profile.rl_methods is not None else profile.methods
        agents = [(m, rl_encoder or profile.encoders[0]) for m in rl_methods]
        agents.append(("oracle", ""))
        for label, encoder in agents:
            for seed in profile.rl_seeds if profile.rl_seeds is not None else profile.seeds:
                run = run_name(label, encoder, seed) if encoder else f"oracle-s{seed}"
                say(f"[4/5] DDPG + HER, {profile.rl.stage} stage: {run}")
                rl_results.setdefault(label, []).append(
                    train_agent(
                        dataclasses.replace(
                            profile.rl,
                            data=str(data_path),
                            encoder=str(out / "runs" / run / "best.pt") if encoder else "",
                            goal="embedding" if encoder else "box",
                            out=str(out / "rl" / run),
                            camera=seen[0],
                            seed=seed,
                            progress=progress,
                        )
                    )
                )
        plot_rewards(
            {k: v[0]["rewards"] for k, v in rl_results.items()},
            out / "rl-rewards.png",
            f"DDPG + HER, {profile.rl.stage} stage",
        )
    return rl_results


@dataclass
class ReproduceArgs:
    """``clfd reproduce``'s flags: a profile, and what of it to override (unset: the
    profile's)."""

    profile: str = field(default="quick", metadata={"choices": tuple(PROFILES)})
    """the profile: quick (a smoke test, ~13 min on 2 cores), standard (~3 h), paper (a GPU)"""
    out: str = ""
    """report directory (default: reports/PROFILE)"""
    data: str = ""
    """use this data set instead of generating one (default: generate it into OUT/data)"""
    seeds: list[str] | None = None
    """seeds of every run (default: the profile's)"""
    epochs: int | None = None
    """training epochs (default: the profile's)"""
    methods: list[str] | None = field(default=None, metadata={"choices": METHODS})
    """methods to train (default: the profile's)"""
    suite: bool | None = None
    """run the temporal evaluation suite on every run (default: the profile's; quick: no)"""
    progress: bool = True
    """progress bars and a line per stage"""
    estimate: bool = True
    """first print the timed estimate of the training time"""

    def validate(self) -> None:
        flags.check_choices(self)

    def profile_to_run(self) -> Profile:
        """The profile with the overrides given."""
        profile = PROFILES[self.profile]
        if self.seeds:
            profile = dataclasses.replace(profile, seeds=tuple(int(s) for s in self.seeds))
        if self.epochs:
            settings = dataclasses.replace(profile.train, epochs=self.epochs)
            profile = dataclasses.replace(profile, train=settings)
        if self.methods:
            profile = dataclasses.replace(profile, methods=tuple(self.methods))
        if self.suite is not None:
            profile = dataclasses.replace(profile, suite=self.suite)
        return profile


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="clfd reproduce", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    flags.add_arguments(parser, ReproduceArgs)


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


def run(args: argparse.Namespace) -> int:
    settings = ReproduceArgs(**flags.given(args, ReproduceArgs))
    settings.validate()
    profile = settings.profile_to_run()
    out = settings.out or f"reports/{profile.name}"
    with rundir.exclusive(out, "clfd reproduce"):
        return _run(settings, profile, out)


def _run(settings: ReproduceArgs, profile: Profile, out: str) -> int:
    started = time.perf_counter()
    if settings.epochs:  # asked for: no budget applies
        profile = dataclasses.replace(profile, training_budget_s=None)
    if settings.estimate or profile.training_budget_s is not None:
        estimate = estimate_training_seconds(profile)
        rates = ", ".join(
            f"{e} {r['train']:.0f} img/s training, {r['inference']:.0f} inference"
            for e, r in estimate["images_per_s"].items()
        )
        print(
            f"estimated training time of the {profile.name} profile on {estimate['device']}"
            f"{' (bf16)' if estimate['bf16'] else ''}: {estimate['seconds'] / 3600:.1f} h "
            f"({rates}; evaluation and RL come on top; runs already done are skipped)",
            file=sys.stderr,
            flush=True,
        )
        profile, note = fit_to_budget(profile, estimate["seconds"], pathlib.Path(out))
        if note:
            print(f"clfd reproduce: {note}", file=sys.stderr, flush=True)
    path = reproduce(profile, out, data_dir=settings.data or None, progress=settings.progress)
    print(f"\n{claims_table(path)}\n")
    print(f"report: {path} ({time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
