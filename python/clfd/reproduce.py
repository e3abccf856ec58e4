"""The whole chain in one command: ``clfd reproduce --profile quick|paper [--out DIR]``.

1. generate the data set when absent (or take ``--data``),
2. train every method x encoder x seed on the seen cameras (resumable runs),
3. evaluate each run's best checkpoint: test-split alignment error and stage classification,
4. train DDPG + HER agents on each method's embeddings and an oracle (box position goal),
5. write ``report.md`` with the tables beside the paper's numbers, the plots, the configs,
   the software versions, the rendering adapter and the wall times.

Every stage keeps its results in ``DIR`` (``runs/``, ``eval/``, ``rl/``), so a rerun resumes where a
kill stopped it and only redoes what is missing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import platform
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

import clfd
from clfd import data, metrics, suite
from clfd.config import METHODS, TrainConfig
from clfd.embed import Encoder, load_checkpoint
from clfd.encoders import ProjectionHead, build_encoder
from clfd.evaluate import (
    STAGE_GROUPS,
    StageSet,
    compare,
    mean_interval,
    plot_alignment_curves,
    plot_embedding_projection,
    plot_nearest_neighbours,
    split_alignment_error,
    stage_classification,
    wilson_interval,
)
from clfd.rl import RLConfig, plot_rewards, train_agent
from clfd.train import (
    Trainable,
    prepare_for_training,
    resolve_bf16,
    resolve_device,
    train,
)

__all__ = ["PROFILES", "Profile", "reproduce"]

# The paper's numbers (Tables 1 and 2), shown beside ours and labelled as the paper's.
PAPER_ALIGNMENT = {
    ("PickPlace", "resnet18"): {"tcn": 24.98, "cmc": 12.79, "clfd": 16.82},
    ("PickPlace", "tcn"): {"tcn": 15.35, "cmc": 4.45, "clfd": 1.90},
    ("Pouring", "resnet18"): {"tcn": 27.20, "cmc": 27.80, "clfd": 23.28},
    ("Pouring", "tcn"): {"tcn": 26.74, "cmc": 24.57, "clfd": 19.84},
}
PAPER_STAGE = {"seen": 100.0, "seen+unseen": 99.41, "unseen": 98.69}  # CLfD, TCN encoder


@dataclass(frozen=True)
class Profile:
    """What ``clfd reproduce`` runs; ``quick``, ``standard`` and ``paper`` are in
    :data:`PROFILES`."""

    name: str
    demos: int
    splits: tuple[int, int, int]
    resolution: int
    image_sizes: dict[str, int]  # encoder input side per encoder (0 = the data's resolution)
    methods: tuple[str, ...]
    encoders: tuple[str, ...]
    seeds: tuple[int, ...]
    epochs: int
    batch_size: int
    lr: float
    frame_stride: int
    eval_every: int
    seen_cameras: tuple[str, ...] = ("front", "top", "overhead")
    stage_images: int = 4000
    stage_test_images: int = 200
    stage_epochs: int = 500
    rl_encoder: str = "tcn"  # the paper's RL figure uses the TCN encoder
    rl_stage: str = "pick"
    rl_episodes: int = 3000
    rl_max_steps: int = 0  # 0: 1.5x the longest demonstrated stage
    rl_eval_episodes: int = 100
    rl_actions: str = "end_effector"  # or "joint", the paper's joint velocities
    rl_demo_episodes: int = 0  # goal-demo episodes seeding the replay buffer (0: the paper's)
    rl_demo_cloning: float = 0.0
    # Training scenes: scripted (a fresh one per episode, judged on held-out seeds) or demos
    # (the test demos' scenes, judged on the validation demos').
    rl_scenes: str = "scripted"
    rl_seeds: tuple[int, ...] | None = None  # None: the profile's seeds
    rl_methods: tuple[str, ...] | None = None  # embedding agents (None: the profile's methods)
    suite: bool = True  # the temporal evaluation suite (clfd.suite) on every run
    notes: tuple[str, ...] = field(default_factory=tuple)


PROFILES = {
    "quick": Profile(
        name="quick",
        demos=10,
        splits=(6, 2, 2),
        resolution=64,
        image_sizes={"resnet18": 0, "tcn": 0},
        # The paper's three methods: TCC and the temporal suite would take make demo past its
        # 15 minutes (4 more training runs, 16 suite runs); `--methods` and `clfd suite` add them.
        methods=("clfd", "tcn", "cmc"),
        suite=False,
        encoders=("resnet18", "tcn"),
        seeds=(0, 1),
        epochs=4,
        batch_size=16,
        lr=1e-4,
        frame_stride=3,
        eval_every=1,
        stage_images=2000,
        stage_test_images=500,
        rl_episodes=10,
        rl_eval_episodes=10,
        rl_demo_episodes=40,
        rl_demo_cloning=1.0,
        rl_seeds=(0,),
        rl_methods=("clfd",),  # and the oracle; the claims row needs TCN and CMC agents too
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
        demos=20,
        splits=(12, 4, 4),
        resolution=64,
        image_sizes={"resnet18": 0, "tcn": 0},
        # The committed result (docs/results/standard) was made before TCC and the temporal
        # suite came: the profile keeps to it, so that its command reproduces that result.
        methods=("clfd", "tcn", "cmc"),
        suite=False,
        encoders=("resnet18", "tcn"),
        seeds=(0, 1, 2),
        epochs=20,
        batch_size=32,
        lr=3e-4,
        frame_stride=3,
        eval_every=1,
        stage_images=4000,
        stage_test_images=1000,
        rl_episodes=20,
        rl_eval_episodes=10,
        rl_demo_episodes=8,
        rl_demo_cloning=1.0,
        rl_scenes="demos",  # as its committed result was made, before scripted scenes came
        notes=(
            "standard profile: sized to answer the paper's questions on a 2-core CPU in about "
            "two hours (20 demos at 64 px, 12/4/4 split, 3 seeds, 20 epochs on every 3rd step "
            "at the paper's batch 32 and lr 3e-4); RL is 20 episodes per agent with 8 "
            "demo episodes and the behaviour-cloning loss (the paper has neither), judged on "
            "10 held-out episodes",
        ),
    ),
    "paper": Profile(
        name="paper",
        demos=150,
        splits=(100, 25, 25),
        resolution=299,
        image_sizes={"resnet18": 224, "tcn": 299},
        methods=METHODS,
        encoders=("resnet18", "tcn"),
        seeds=(0, 1, 2),
        epochs=1000,
        batch_size=32,
        lr=3e-4,
        frame_stride=1,
        eval_every=25,
        rl_actions="joint",
        notes=(
            "paper profile: the paper's settings (150 demos, 1000 epochs, batch 32, "
            "validation every 25 epochs); meant for a GPU",
        ),
    ),
}


# Steps per demo of the scripted demonstrator (168-200, mean 182, in a 20-demo set): what an
# estimate made before the data set exists assumes.
STEPS_PER_DEMO = 182


def estimate_training_seconds(profile: Profile, timed_steps: int = 2) -> dict[str, Any]:
    """The profile's training wall time, extrapolated from a few timed training steps and
    validation forwards per encoder on the device ``clfd train`` would use: what to expect
    before committing hours (the paper profile on a GPU, say). Evaluation and RL come on top."""
    config = TrainConfig(data="-", batch_size=profile.batch_size)
    device = resolve_device(config)
    bf16 = resolve_bf16(config, device)
    train_demos, val_demos, _ = profile.splits
    pairs_per_epoch = math.ceil(train_demos * STEPS_PER_DEMO / profile.frame_stride)
    val_images = val_demos * STEPS_PER_DEMO * len(profile.seen_cameras)
    evals = math.ceil(profile.epochs / profile.eval_every) + 1
    total, rates = 0.0, {}
    for encoder in profile.encoders:
        size = profile.image_sizes.get(encoder) or profile.resolution
        rate = _timed_rates(encoder, size, profile, device, bf16, timed_steps)
        rates[encoder] = rate
        for method in profile.methods:
            views = 3 if method == "tcn" else 2
            per_run = profile.epochs * pairs_per_epoch * views / rate["train"]
            per_run += evals * val_images / rate["inference"]
            total += per_run * len(profile.seeds)
    return {"seconds": total, "device": str(device), "bf16": bf16, "images_per_s": rates}


def _timed_rates(
    encoder: str, size: int, profile: Profile, device: torch.device, bf16: bool, steps: int
) -> dict[str, float]:
    """Training and inference images/s of ``encoder`` at ``size`` px, the profile's batch."""
    torch.manual_seed(0)
    model = Trainable(build_encoder(encoder), ProjectionHead())
    optimizer, channels_last = prepare_for_training(model, device, bf16, profile.lr)
    memory = torch.channels_last if channels_last else torch.contiguous_format
    x = torch.randn(2 * profile.batch_size, 3, size, size, device=device)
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


def _run_name(method: str, encoder: str, seed: int) -> str:
    return f"{method}-{encoder}-s{seed}"


def _read_jsonl(path: pathlib.Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


# Bump when an evaluation row changes shape: cached rows of another format are recomputed.
EVAL_FORMAT = 2


def _cell(summary: dict[str, Any], unit: str = "") -> str:
    """``mean [lo, hi]`` (95 % interval), or ``value (1 seed)`` where there is none."""
    if summary["ci95"] is None:
        return f"{summary['mean']:.2f}{unit} (1 seed)"
    lo, hi = summary["ci95"]
    return f"{summary['mean']:.2f}{unit} [{lo:.2f}, {hi:.2f}]"


def _proportion(correct: list[int], n: list[int]) -> dict[str, Any]:
    """Mean percentage over seeds with one 95 % interval for every proportion in the report
    (accuracies, success rates): the Wilson interval of the pooled counts, widened to the
    t-interval over seeds where there are two or more (so seed-to-seed spread counts too)."""
    rates = [100 * c / m for c, m in zip(correct, n, strict=True)]
    summary = mean_interval(rates, bounds=(0.0, 100.0))
    lo, hi = wilson_interval(sum(correct), sum(n))
    if summary["ci95"] is not None:
        lo, hi = min(lo, summary["ci95"][0]), max(hi, summary["ci95"][1])
    summary["ci95"] = [lo, hi]
    summary["images"] = sum(n)
    return summary


def _alignment_verdict(clfd: dict[str, Any], other: dict[str, Any]) -> str:
    if clfd["ci95"] is None or other["ci95"] is None:
        return "no verdict (1 seed, no interval)"
    return compare(clfd["ci95"], other["ci95"], lower_is_better=True)


def reproduce(
    profile: Profile,
    out: str | os.PathLike[str],
    *,
    data_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> pathlib.Path:
    """Runs (or resumes) the chain and returns the path of ``report.md``."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "profile.json").write_text(json.dumps(dataclasses.asdict(profile), indent=2))
    wall: dict[str, float] = {}
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda m: None)

    # 1. Data --------------------------------------------------------------------------------
    start = time.perf_counter()
    data_path = pathlib.Path(data_dir) if data_dir else out / "data"
    if data_dir is None:
        say(f"[1/5] data set: {profile.demos} demos at {profile.resolution} px -> {data_path}")
        report = data.generate(
            data_path,
            demos=profile.demos,
            resolution=profile.resolution,
            splits=profile.splits,
            progress=progress,
        )
        if report["given_up"]:
            raise RuntimeError(f"data generation gave up: {report}")
    store = data.DemoStore(str(data_path))
    seen = [c for c in profile.seen_cameras if c in store.cameras]
    if len(seen) < 2:
        seen = list(store.cameras[:3])
    unseen = [c for c in store.cameras if c not in seen]
    wall["data"] = time.perf_counter() - start

    # 2. Training ----------------------------------------------------------------------------
    start = time.perf_counter()
    runs = [(m, e, s) for e in profile.encoders for m in profile.methods for s in profile.seeds]
    for k, (method, encoder, seed) in enumerate(runs):
        name = _run_name(method, encoder, seed)
        say(f"[2/5] training {k + 1}/{len(runs)}: {name}")
        train(
            TrainConfig(
                method=method,
                encoder=encoder,
                data=str(data_path),
                out=str(out / "runs" / name),
                cameras=seen,
                image_size=profile.image_sizes.get(encoder, 0),
                batch_size=profile.batch_size,
                epochs=profile.epochs,
                lr=profile.lr,
                seed=seed,
                frame_stride=profile.frame_stride,
                eval_every=profile.eval_every,
                progress=progress,
            )
        )
    wall["training"] = time.perf_counter() - start

    # 3. Evaluation --------------------------------------------------------------------------
    start = time.perf_counter()
    has_stages = all(d["has_robot_state"] for d in store.demos())
    stage_sets: dict[int, StageSet] = {}
    if has_stages:  # one draw per seed: the seed follows every random choice of a run
        for seed in profile.seeds:
            stage_sets[seed] = StageSet.draw(
                store, images=profile.stage_images, test_images=profile.stage_test_images, seed=seed
            )
    results: dict[str, dict[str, Any]] = {}
    for method, encoder, seed in runs:
        name = _run_name(method, encoder, seed)
        cached = out / "eval" / f"{name}.json"
        best = out / "runs" / name / "best.pt"
        if cached.exists() and cached.stat().st_mtime >= best.stat().st_mtime:
            row = json.loads(cached.read_text())
            if row.get("format") == EVAL_FORMAT:
                results[name] = row
                continue
        say(f"[3/5] evaluating {name}")
        model, config = load_checkpoint(best)
        history = _read_jsonl(out / "runs" / name / "metrics.jsonl")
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
                epochs=profile.stage_epochs,
                seed=seed,
            )
        cached.parent.mkdir(exist_ok=True)
        cached.write_text(json.dumps(row, indent=2))
        results[name] = row
    wall["evaluation"] = time.perf_counter() - start

    # 4. Reinforcement learning ----------------------------------------------------------------
    start = time.perf_counter()
    rl_results: dict[str, list[dict[str, Any]]] = {}
    rl_encoder = profile.rl_encoder if profile.rl_encoder in profile.encoders else None
    if has_stages and profile.rl_episodes > 0:
        rl_methods = profile.rl_methods if profile.rl_methods is not None else profile.methods
        agents = [(m, rl_encoder or profile.encoders[0]) for m in rl_methods]
        agents.append(("oracle", ""))
        for label, encoder in agents:
            for seed in profile.rl_seeds if profile.rl_seeds is not None else profile.seeds:
                run = _run_name(label, encoder, seed) if encoder else f"oracle-s{seed}"
                say(f"[4/5] DDPG + HER, {profile.rl_stage} stage: {run}")
                rl_results.setdefault(label, []).append(
                    train_agent(
                        RLConfig(
                            data=str(data_path),
                            encoder=str(out / "runs" / run / "best.pt") if encoder else "",
                            goal="embedding" if encoder else "box",
                            stage=profile.rl_stage,
                            out=str(out / "rl" / run),
                            episodes=profile.rl_episodes,
                            max_steps=profile.rl_max_steps,
                            eval_episodes=profile.rl_eval_episodes,
                            actions=profile.rl_actions,
                            demo_episodes=profile.rl_demo_episodes,
                            demo_cloning=profile.rl_demo_cloning,
                            scenes=profile.rl_scenes,
                            camera=seen[0],
                            seed=seed,
                            progress=progress,
                        )
                    )
                )
        plot_rewards(
            {k: v[0]["rewards"] for k, v in rl_results.items()},
            out / "rl-rewards.png",
            f"DDPG + HER, {profile.rl_stage} stage",
        )
    wall["reinforcement learning"] = time.perf_counter() - start

    # 5. Report ------------------------------------------------------------------------------
    start = time.perf_counter()
    say("[5/5] report")
    figures = _figures(profile, out, store, runs, seen)
    wall["report"] = time.perf_counter() - start
    path = _write_report(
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
    )
    rl_rows = {
        label: [{k: v for k, v in r.items() if k != "rewards"} for r in agent_runs]
        for label, agent_runs in rl_results.items()
    }
    if profile.suite:  # the temporal suite, as its own section (clfd.suite)
        say("[5/5] temporal evaluation suite")
        suites = suite.evaluate_runs(out, store, runs, seen=seen, seeds=profile.seeds, say=say)
        suite.add_to_report(path, suite.report_section(suites))
    (out / "results.json").write_text(json.dumps({"runs": results, "rl": rl_rows}, indent=2))
    return path


def _figures(
    profile: Profile, out: pathlib.Path, store: data.DemoStore, runs: list, seen: list[str]
) -> dict[str, str]:
    figures = {}
    for encoder in profile.encoders:
        histories = {
            m: [
                _read_jsonl(out / "runs" / _run_name(m, encoder, s) / "metrics.jsonl")
                for s in profile.seeds
            ]
            for m in profile.methods
        }
        name = f"alignment-curves-{encoder}.png"
        plot_alignment_curves(histories, out / name, f"{encoder} encoder")
        figures[f"Validation alignment error over epochs ({encoder})"] = name
    test_demo = [i for i, d in enumerate(store.demos()) if d["split"] == "test"][0]
    embeddings = {}
    for method, encoder, seed in runs:
        if seed != profile.seeds[0]:
            continue
        trained = Encoder.load(out / "runs" / _run_name(method, encoder, seed) / "best.pt")
        views = trained.embed_demos(store, [test_demo], seen)[0]
        embeddings[f"{method} / {encoder}"] = views
    plot_embedding_projection(embeddings, seen, out / "embeddings-pca.png", "pca")
    figures["PCA of one test demo's embeddings (colour: time, marker: camera)"] = (
        "embeddings-pca.png"
    )
    try:
        import sklearn  # noqa: F401

        plot_embedding_projection(embeddings, seen, out / "embeddings-tsne.png", "tsne")
        figures["t-SNE of the same embeddings"] = "embeddings-tsne.png"
    except ImportError:
        pass
    best_clfd = f"clfd / {profile.encoders[0]}"
    if best_clfd in embeddings:
        views = embeddings[best_clfd]
        plot_nearest_neighbours(
            store,
            test_demo,
            (seen[0], views[0]),
            (seen[1], views[1]),
            out / "nearest-neighbours.png",
        )
        figures[
            f"Nearest neighbours across cameras ({best_clfd}, test demo; green: within "
            "5 % of the demo's length)"
        ] = "nearest-neighbours.png"
    return figures


def _versions() -> dict[str, str]:
    import torch

    return {
        "clfd": clfd.__version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "cpu threads": str(torch.get_num_threads()),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none",
        "metric kernels": metrics.instruction_set(),
    }


def _adapter() -> str:
    try:
        return str(clfd._native.render_throughput(16, 0.05)["adapter"])
    except Exception as e:  # a machine without any adapter can still report
        return f"unavailable ({e})"


def _alignment_summaries(
    profile: Profile, results: dict[str, dict[str, Any]], encoder: str, method: str
) -> dict[str, dict[str, Any]]:
    rows = [results[_run_name(method, encoder, s)] for s in profile.seeds]
    keys = (
        "best_val_alignment_error",
        "test_alignment_error",
        "test_alignment_error_raw",
        "untrained_val_alignment_error",
    )
    return {k: mean_interval([r[k] for r in rows], bounds=(0.0, 100.0)) for k in keys}


def _stage_summary(
    profile: Profile, results: dict[str, dict[str, Any]], encoder: str, method: str
) -> dict[str, dict[str, dict[str, Any]]]:
    """``out[classifier][group]``: :func:`_proportion` over seeds."""
    rows = [results[_run_name(method, encoder, s)]["stage"] for s in profile.seeds]
    return {
        k: {
            g: _proportion([r[k][g]["correct"] for r in rows], [r[k][g]["n"] for r in rows])
            for g in rows[0][k]
        }
        for k in rows[0]
    }


def _rl_summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    return _proportion(
        [round(r["eval_success_rate"] * r["eval_episodes"]) for r in runs],
        [r["eval_episodes"] for r in runs],
    )


def _threshold_verdict(summary: dict[str, Any], threshold: float) -> str:
    lo, hi = summary["ci95"]
    if lo >= threshold:
        return "holds"
    if hi < threshold:
        return "does not hold"
    return f"undecided (interval spans {threshold:.0f} %)"


def _claims(
    profile: Profile,
    results: dict[str, dict[str, Any]],
    stage_sets: dict[int, StageSet],
    rl_results: dict[str, list[dict[str, Any]]],
    unseen: list[str],
) -> list[str]:
    """The paper's claims beside our figures, each with a verdict that rests on intervals."""
    lines = [
        "## Claims",
        "",
        "Each of the paper's claims beside our figure and its 95 % interval. A verdict of "
        "*beats* or *holds* is given only where the intervals separate (or clear the stated "
        "threshold); *tie within noise* otherwise. Alignment: test-split error of the best "
        "validation checkpoint, t-interval over seeds. Proportions: see *Statistics* below.",
        "",
        "| claim (paper's figure) | ours | verdict |",
        "|---|---|---|",
    ]
    if "clfd" in profile.methods:
        for encoder in profile.encoders:
            ours = _alignment_summaries(profile, results, encoder, "clfd")["test_alignment_error"]
            paper = PAPER_ALIGNMENT[("PickPlace", encoder)]
            for other in (m for m in profile.methods if m != "clfd" and m in paper):
                theirs = _alignment_summaries(profile, results, encoder, other)
                theirs = theirs["test_alignment_error"]
                lines.append(
                    f"| alignment, {encoder} encoder: CLfD below {other.upper()} "
                    f"({paper['clfd']:.2f} vs {paper[other]:.2f} %) | "
                    f"{_cell(ours, ' %')} vs {_cell(theirs, ' %')} | "
                    f"{_alignment_verdict(ours, theirs)} |"
                )
    stage_encoder = "tcn" if "tcn" in profile.encoders else profile.encoders[0]
    if stage_sets and unseen and "clfd" in profile.methods:
        summary = _stage_summary(profile, results, stage_encoder, "clfd")["mlp"]
        for group, paper in (("unseen", PAPER_STAGE["unseen"]), ("seen->unseen", None)):
            label = (
                f"stage classification on unseen cameras, trained on unseen ({paper} %)"
                if paper
                else "stage classification trained on seen cameras, tested on unseen "
                "(viewpoint invariance; not in the paper)"
            )
            lines.append(
                f"| {label}, CLfD, {stage_encoder} encoder, MLP, holds at >= 90 % | "
                f"{_cell(summary[group], ' %')} | {_threshold_verdict(summary[group], 90)} |"
            )
    if "clfd" in rl_results and len(set(rl_results) - {"clfd", "oracle"}):
        clfd = _rl_summary(rl_results["clfd"])
        others = {m: _rl_summary(rl_results[m]) for m in rl_results if m not in ("clfd",)}
        versus = [f"{m.upper()} {_cell(s, ' %')}" for m, s in others.items() if m != "oracle"]
        beaten = [
            compare(clfd["ci95"], s["ci95"], lower_is_better=False)
            for m, s in others.items()
            if m != "oracle"
        ]
        if clfd["mean"] == 0:
            verdict = "does not hold (the CLfD agent never succeeded)"
        elif all(v == "beats" for v in beaten):
            verdict = "holds"
        elif any(v == "loses" for v in beaten):
            verdict = "does not hold"
        else:
            verdict = "tie within noise"
        oracle = f"; oracle {_cell(others['oracle'], ' %')}" if "oracle" in others else ""
        lines.append(
            f"| RL, {profile.rl_stage} stage: the CLfD-rewarded agent succeeds where TCN and "
            f"CMC do not | CLfD {_cell(clfd, ' %')} vs {', '.join(versus)}{oracle} | "
            f"{verdict} |"
        )
    return lines


def _write_report(
    profile: Profile,
    out: pathlib.Path,
    store: data.DemoStore,
    data_path: pathlib.Path,
    seen: list[str],
    unseen: list[str],
    runs: list,
    results: dict[str, dict[str, Any]],
    figures: dict[str, str],
    wall: dict[str, float],
    stage_sets: dict[int, StageSet],
    rl_results: dict[str, list[dict[str, Any]]],
) -> pathlib.Path:
    manifest = data.manifest(store)
    source = manifest.get("source", "clfd-sim")
    dataset = "PickPlace" if source.startswith("clfd-sim") else source
    seeds = list(profile.seeds)
    lines = [f"# CLfD reproduction: `{profile.name}` profile", ""]
    lines += [f"> {note}" for note in profile.notes] + [""]
    lines += [
        f"Data: `{data_path}`, {len(store)} demos ({manifest.get('source', '?')}), "
        f"{store.width}x{store.height} px, cameras {', '.join(store.cameras)}. Encoders are "
        f"trained on the seen cameras **{', '.join(seen)}**; unseen: {', '.join(unseen) or '-'}. "
        "Encoders start from random initialisation (no ImageNet weights on this machine; the "
        f"paper pre-trains on ImageNet). Seeds: {seeds} (n = {len(seeds)}).",
        "",
    ]
    if dataset == "PickPlace":
        lines += _claims(profile, results, stage_sets, rl_results, unseen) + [""]
    lines += [
        "## Statistics",
        "",
        "- Cells are `mean [95 % interval]` over seeds. Alignment errors: Student's t-interval "
        "of the mean over seeds (none with one seed: `(1 seed)`, and no verdict). "
        "Accuracies and success rates: the Wilson interval of the counts pooled over seeds, "
        "widened to the t-interval over seeds where n >= 2.",
        "- Every random choice of a run follows its seed: training, the stage-classification "
        "draw and classifiers, and the RL agent.",
        "- Alignment error is measured on L2-normalised embeddings (nearest neighbours by "
        "cosine similarity) for every method, the geometry all three losses train in; the "
        "raw-embedding error is the secondary column.",
        "- The best checkpoint is the trained epoch with the lowest validation error (the "
        "untrained epoch 0 never competes).",
        "",
        "## Alignment error (Table 1)",
        "",
        "Percent, lower is better. *val*: the lowest validation error over trained epochs (what "
        "the paper reports; optimistic, since it also picks the checkpoint); *test*: the "
        "test-split error of that checkpoint (what the verdicts use); *test raw*: the same on "
        "unnormalised embeddings. All over every ordered pair of seen cameras.",
        "",
        "| data set | encoder | method | untrained (val) | val | test | test raw |",
        "|---|---|---|---|---|---|---|",
    ]
    for encoder in profile.encoders:
        for method in profile.methods:
            s = _alignment_summaries(profile, results, encoder, method)
            lines.append(
                f"| {dataset} | {encoder} | {method.upper()} | "
                f"{_cell(s['untrained_val_alignment_error'])} | "
                f"{_cell(s['best_val_alignment_error'])} | {_cell(s['test_alignment_error'])} | "
                f"{_cell(s['test_alignment_error_raw'])} |"
            )
    unconverged = [
        f"{name} (epoch {r['best_epoch']})"
        for name, r in results.items()
        if r["best_epoch"] == r["last_epoch"]
    ]
    lines += [
        "",
        "**Not converged** (best epoch is the last one: more epochs would likely lower the "
        "error): " + (", ".join(unconverged) if unconverged else "none") + ".",
    ]
    if "cmc" in profile.methods:
        lines += [
            "",
            "CMC's memory banks start from one pass of the untrained encoder over every "
            "training (camera, step), not from random vectors as in the reference CMC (which "
            "trains for hundreds of epochs): at small budgets most random entries would never "
            "be written.",
        ]
    lines += [
        "",
        "The paper's Table 1 (ImageNet-pretrained, 1000 epochs; **paper's numbers**, not ours):",
        "",
        "| data set | encoder | TCN | CMC | CLfD |",
        "|---|---|---|---|---|",
    ]
    for (ds, enc), v in PAPER_ALIGNMENT.items():
        lines.append(f"| {ds} | {enc} | {v['tcn']:.2f} | {v['cmc']:.2f} | {v['clfd']:.2f} |")

    if stage_sets:
        first = stage_sets[seeds[0]]
        groups = [g for g in STAGE_GROUPS if unseen or g == "seen"]
        sample = _stage_summary(profile, results, profile.encoders[0], profile.methods[0])["mlp"]
        counts = ", ".join(f"{g} {sample[g]['images']}" for g in groups if g in sample)
        lines += [
            "",
            "## Stage classification (Table 2)",
            "",
            f"Pick/place accuracy in percent on frozen embeddings. Per seed: {len(first.train)} "
            f"training images (train and val demos) and {len(first.test)} test images (test "
            f"demos), balanced over the 2 stages and the {len(first.cameras)} cameras. As in "
            "the paper, one classifier per group of cameras, trained and tested within it "
            "(*seen*, *seen+unseen*, *unseen*); *seen->unseen* is trained on the seen cameras "
            "only and tested on the unseen ones: the test of viewpoint invariance. "
            f"{profile.stage_epochs} full-batch epochs. Seen: {', '.join(seen)}; unseen: "
            f"{', '.join(unseen)}. Test images per cell, pooled over seeds: {counts}.",
            "",
        ]
        for classifier, title in (
            ("mlp", "MLP (2 fully connected layers)"),
            ("linear", "linear probe"),
        ):
            lines += [
                f"{title}:",
                "",
                "| encoder | method | " + " | ".join(groups) + " |",
                "|---|---|" + "---|" * len(groups),
            ]
            for encoder in profile.encoders:
                for method in profile.methods:
                    summary = _stage_summary(profile, results, encoder, method)[classifier]
                    cells = [_cell(summary[g]) if g in summary else "-" for g in groups]
                    lines.append(f"| {encoder} | {method.upper()} | " + " | ".join(cells) + " |")
            lines.append("")
        lines += [
            "The paper's Table 2 (CLfD, TCN encoder; **paper's numbers**): "
            + ", ".join(f"{k} {v}" for k, v in PAPER_STAGE.items())
            + ".",
        ]
    else:
        lines += [
            "",
            "## Stage classification",
            "",
            "Skipped: the data set has no stage labels "
            "(demos without robot state, e.g. imported video).",
        ]

    if rl_results:
        eval_episodes = profile.rl_eval_episodes
        first = next(iter(rl_results.values()))[0]
        agent_steps = first.get("max_steps", profile.rl_max_steps)
        action_text = (
            "joint-velocity actions (the paper's)"
            if profile.rl_actions == "joint"
            else "end-effector actions (gripper displacement, yaw and gripper, through the "
            "world's IK; the paper uses joint velocities)"
        )
        demo_text = (
            f"{profile.rl_demo_episodes} goal-demo episodes seeding the replay buffer"
            + (
                f" with a cloning loss of weight {profile.rl_demo_cloning}"
                if profile.rl_demo_cloning
                else ""
            )
            if profile.rl_demo_episodes
            else "no demonstrations (the paper's setting)"
        )
        scripted = profile.rl_scenes == "scripted"
        scene_text = (
            "Every training episode is a fresh scene (box and goal drawn from a new seed), its "
            "goal frame made by the scripted demonstrator there."
            if scripted
            else "Training episodes take the test demos' scenes and goal frames."
        )
        lines += [
            "",
            f"## Reinforcement learning ({profile.rl_stage} stage)",
            "",
            f"DDPG + HER (stable-baselines3, gamma 0.99), {profile.rl_episodes} episodes of "
            f"{agent_steps} steps per agent and seed, {action_text}, {demo_text}, reward "
            f"-||f(s_t) - f(s_g)|| on the embeddings of camera {seen[0]}; the oracle's goal is "
            "the true box position. "
            "Success is the task's own test, the one that switches the world to the place "
            "stage (box held, 2 cm clear of the table) or, for place, the box at rest on the "
            f"goal. {scene_text} Evaluation: {eval_episodes} episodes per seed on held-out "
            f"{'scenes (seeds training never draws)' if scripted else 'validation demos'}, "
            "deterministic policy.",
            "",
            "| agent | seeds | evaluation success | success, last 100 training episodes | "
            "evaluation mean reward | env steps/s |",
            "|---|---|---|---|---|---|",
        ]
        for label, agent_runs in rl_results.items():
            train_success = mean_interval([100 * r["train_success_last_100"] for r in agent_runs])
            reward = mean_interval([r["eval_mean_reward"] for r in agent_runs])
            speed = np.mean([r["env_steps_per_s"] for r in agent_runs])
            lines.append(
                f"| {label} | {len(agent_runs)} | {_cell(_rl_summary(agent_runs), ' %')} | "
                f"{train_success['mean']:.0f} % | {_cell(reward)} | {speed:.0f} |"
            )
        lines += [
            "",
            "Rewards of different encoders live in different embedding spaces, so "
            "compare success rates across agents, and reward curves only within one."
            + (
                ""
                if set(rl_results) - {"clfd", "oracle"}
                else " This profile runs no TCN or CMC agent, so the claims table has no RL "
                "row (the standard profile and `python -m clfd.bench.rl` have them)."
            ),
        ]
        figures["Accumulated reward per episode (DDPG + HER, first seed)"] = "rl-rewards.png"

    lines += ["", "## Pictures", ""]
    for caption, name in figures.items():
        lines += [f"**{caption}**", "", f"![{caption}]({name})", ""]

    lines += [
        "## Runs",
        "",
        "| run | train wall time | training img/s | untrained val AE | best epoch / last |",
        "|---|---|---|---|---|",
    ]
    for method, encoder, seed in runs:
        r = results[_run_name(method, encoder, seed)]
        lines.append(
            f"| {_run_name(method, encoder, seed)} | {r['train_wall_s']:.0f} s | "
            f"{r['images_per_s']:.0f} | {r['untrained_val_alignment_error']:.2f} % | "
            f"{r['best_epoch']} / {r['last_epoch']} |"
        )
    lines += [
        "",
        "Wall time of this invocation (a resumed run only counts what it redid): "
        + ", ".join(f"{k} {v:.0f} s" for k, v in wall.items())
        + ".",
    ]
    lines += ["", "## Environment", "", f"- rendering adapter: {_adapter()}"]
    lines += [f"- {k}: {v}" for k, v in _versions().items()]
    first = _run_name(*runs[0])
    config = json.loads((out / "runs" / first / "config.json").read_text())
    lines += [
        "",
        "## Configs",
        "",
        f"Profile (`profile.json`) and the config of `{first}` "
        "(every run's is in `runs/<run>/config.json`; they differ in method, encoder, "
        "seed and image size):",
        "",
        "```json",
        json.dumps(config, indent=2),
        "```",
        "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def claims_table(report_path: str | os.PathLike[str]) -> str:
    """The claims section of a finished report (printed at the end of a run)."""
    lines = pathlib.Path(report_path).read_text().splitlines()
    if "## Claims" not in lines:
        return "(no claims table: the data set is not the simulated pick-and-place task)"
    start = lines.index("## Claims")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return "\n".join(line for line in lines[start:end] if line.startswith("|"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="clfd reproduce", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    parser.add_argument("--out", default=None, help="report directory (default reports/PROFILE)")
    parser.add_argument("--data", default=None, help="use this data set instead of generating")
    parser.add_argument("--seeds", default=None, help="comma-separated, overrides the profile")
    parser.add_argument("--epochs", type=int, default=None, help="overrides the profile")
    parser.add_argument(
        "--methods",
        default=None,
        help=f"comma-separated, of {','.join(METHODS)}; overrides the profile",
    )
    parser.add_argument(
        "--suite",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="run the temporal evaluation suite on every run (default: the profile's; quick: no)",
    )
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--no-estimate", action="store_true", help="skip the timed estimate of training time"
    )


def run(args: argparse.Namespace) -> int:
    profile = PROFILES[args.profile]
    if args.seeds:
        profile = dataclasses.replace(profile, seeds=tuple(int(s) for s in args.seeds.split(",")))
    if args.epochs:
        profile = dataclasses.replace(profile, epochs=args.epochs)
    if args.methods:
        methods = tuple(m.strip() for m in args.methods.split(","))
        unknown = sorted(set(methods) - set(METHODS))
        if unknown:
            raise clfd.InvalidInputError(
                f"--methods: unknown {unknown}; choose from {list(METHODS)}"
            )
        profile = dataclasses.replace(profile, methods=methods)
    if args.suite is not None:
        profile = dataclasses.replace(profile, suite=args.suite)
    out = args.out or f"reports/{profile.name}"
    started = time.perf_counter()
    if not args.no_estimate:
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
    path = reproduce(profile, out, data_dir=args.data, progress=not args.no_progress)
    print(f"\n{claims_table(path)}\n")
    print(f"report: {path} ({time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
