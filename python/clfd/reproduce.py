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
import os
import pathlib
import platform
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import clfd
from clfd import data, metrics
from clfd.evaluate import (
    StageSet,
    plot_alignment_curves,
    plot_embedding_projection,
    plot_nearest_neighbours,
    preprocess_for,
    split_alignment_error,
    stage_classification,
)
from clfd.rl import RLConfig, plot_rewards, train_agent
from clfd.train import METHODS, TrainConfig, embed_frames, load_checkpoint, train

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
    """What ``clfd reproduce`` runs; ``quick`` and ``paper`` are in :data:`PROFILES`."""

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
    rl_max_steps: int = 50
    rl_eval_episodes: int = 100
    notes: tuple[str, ...] = field(default_factory=tuple)


PROFILES = {
    "quick": Profile(
        name="quick",
        demos=10,
        splits=(6, 2, 2),
        resolution=64,
        image_sizes={"resnet18": 0, "tcn": 0},
        methods=METHODS,
        encoders=("resnet18", "tcn"),
        seeds=(0,),
        epochs=4,
        batch_size=16,
        lr=1e-4,
        frame_stride=3,
        eval_every=1,
        stage_images=1000,
        stage_test_images=100,
        rl_episodes=20,
        rl_eval_episodes=10,
        notes=(
            "quick profile: a smoke-sized run of the whole chain on a 2-core CPU (10 demos at "
            "64 px, 4 short epochs on every 3rd step, 1 seed); its numbers show the chain "
            "works and the early trend, not the paper's converged values",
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
        notes=(
            "paper profile: the paper's settings (150 demos, 1000 epochs, batch 32, "
            "validation every 25 epochs); meant for a GPU",
        ),
    ),
}


def _run_name(method: str, encoder: str, seed: int) -> str:
    return f"{method}-{encoder}-s{seed}"


def _read_jsonl(path: pathlib.Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def _mean_std(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values)) if len(values) > 1 else 0.0


def _cell(values: list[float]) -> str:
    mean, std = _mean_std(values)
    return f"{mean:.2f} ± {std:.2f}"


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
    stages = None
    if has_stages:
        stages = StageSet.draw(
            store, images=profile.stage_images, test_images=profile.stage_test_images, seed=0
        )
    results: dict[str, dict[str, Any]] = {}
    for method, encoder, seed in runs:
        name = _run_name(method, encoder, seed)
        cached = out / "eval" / f"{name}.json"
        best = out / "runs" / name / "best.pt"
        if cached.exists() and cached.stat().st_mtime >= best.stat().st_mtime:
            results[name] = json.loads(cached.read_text())
            continue
        say(f"[3/5] evaluating {name}")
        model, config = load_checkpoint(best)
        history = _read_jsonl(out / "runs" / name / "metrics.jsonl")
        row: dict[str, Any] = {
            "method": method,
            "encoder": encoder,
            "seed": seed,
            "best_val_alignment_error": min(r["val_alignment_error"] for r in history),
            "test_alignment_error": split_alignment_error(model, config, store, seen),
            "untrained_val_alignment_error": history[0]["val_alignment_error"],
            "train_wall_s": history[-1]["wall_s"],
            "images_per_s": float(np.mean([r["images_per_s"] for r in history[1:]] or [0])),
        }
        if stages is not None:
            row["stage"] = stage_classification(
                model, config, store, stages, seen=seen, epochs=profile.stage_epochs, seed=seed
            )
        cached.parent.mkdir(exist_ok=True)
        cached.write_text(json.dumps(row, indent=2))
        results[name] = row
    wall["evaluation"] = time.perf_counter() - start

    # 4. Reinforcement learning ----------------------------------------------------------------
    start = time.perf_counter()
    rl_results: dict[str, dict[str, Any]] = {}
    rl_encoder = profile.rl_encoder if profile.rl_encoder in profile.encoders else None
    if has_stages and profile.rl_episodes > 0:
        agents = [
            (m, _run_name(m, rl_encoder or profile.encoders[0], profile.seeds[0]))
            for m in profile.methods
        ] + [("oracle", "")]
        for label, run in agents:
            say(f"[4/5] DDPG + HER, {profile.rl_stage} stage: {label} {run}")
            rl_results[label] = train_agent(
                RLConfig(
                    data=str(data_path),
                    encoder=str(out / "runs" / run / "best.pt") if run else "",
                    goal="embedding" if run else "box",
                    stage=profile.rl_stage,
                    out=str(out / "rl" / (run or "oracle")),
                    episodes=profile.rl_episodes,
                    max_steps=profile.rl_max_steps,
                    eval_episodes=profile.rl_eval_episodes,
                    camera=seen[0],
                    progress=progress,
                )
            )
        plot_rewards(
            {k: v["rewards"] for k, v in rl_results.items()},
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
        stages,
        rl_results,
    )
    (out / "results.json").write_text(json.dumps(results, indent=2))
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
        model, config = load_checkpoint(out / "runs" / _run_name(method, encoder, seed) / "best.pt")
        views = embed_frames(model, store, preprocess_for(config, store), [test_demo], seen)[0]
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
    stages: StageSet | None,
    rl_results: dict[str, dict[str, Any]],
) -> pathlib.Path:
    manifest = data.manifest(store)
    source = manifest.get("source", "clfd-sim")
    dataset = "PickPlace" if source.startswith("clfd-sim") else source
    lines = [f"# CLfD reproduction: `{profile.name}` profile", ""]
    lines += [f"> {note}" for note in profile.notes] + [""]
    lines += [
        f"Data: `{data_path}`, {len(store)} demos ({manifest.get('source', '?')}), "
        f"{store.width}x{store.height} px, cameras {', '.join(store.cameras)}. Encoders are "
        f"trained on the seen cameras **{', '.join(seen)}**; unseen: {', '.join(unseen) or '-'}. "
        "Encoders start from random initialisation (no ImageNet weights on this machine; the "
        "paper pre-trains on ImageNet).",
        "",
        "## Alignment error (Table 1)",
        "",
        f"Percent, lower is better; mean ± std over seeds {list(profile.seeds)}. *val* is the "
        "lowest validation error seen during training (what the paper reports), *test* the "
        "test-split error of that checkpoint; both over every ordered pair of seen cameras.",
        "",
        "| data set | encoder | untrained (val) | "
        + " | ".join(f"{m.upper()} val | {m.upper()} test" for m in profile.methods)
        + " |",
        "|---|---|---|" + "---|---|" * len(profile.methods),
    ]
    verdicts = []
    for encoder in profile.encoders:
        cells, best = [], {}
        untrained = [
            results[_run_name(m, encoder, s)]["untrained_val_alignment_error"]
            for m in profile.methods
            for s in profile.seeds
        ]
        for method in profile.methods:
            rows = [results[_run_name(method, encoder, s)] for s in profile.seeds]
            val = [r["best_val_alignment_error"] for r in rows]
            test = [r["test_alignment_error"] for r in rows]
            best[method] = _mean_std(val)[0]
            cells += [_cell(val), _cell(test)]
        lines.append(f"| {dataset} | {encoder} | {_cell(untrained)} | " + " | ".join(cells) + " |")
        if "clfd" in best:
            others = {m: v for m, v in best.items() if m != "clfd"}
            beaten = [m.upper() for m, v in others.items() if best["clfd"] < v]
            lost = [m.upper() for m, v in others.items() if best["clfd"] >= v]
            verdicts.append(
                f"- {encoder}: CLfD {best['clfd']:.2f} % "
                + (f"beats {', '.join(beaten)}" if beaten else "")
                + ("; " if beaten and lost else "")
                + (
                    f"does **not** beat {', '.join(lost)} "
                    f"({', '.join(f'{m.upper()} {others[m.lower()]:.2f} %' for m in lost)})"
                    if lost
                    else ""
                )
            )
    lines += ["", "Verdict on our numbers (lowest validation error, mean over seeds):", ""]
    lines += verdicts
    lines += [
        "",
        "The paper's Table 1 (ImageNet-pretrained, 1000 epochs; **paper's numbers**, not ours):",
        "",
        "| data set | encoder | TCN | CMC | CLfD |",
        "|---|---|---|---|---|",
    ]
    for (ds, enc), v in PAPER_ALIGNMENT.items():
        lines.append(f"| {ds} | {enc} | {v['tcn']:.2f} | {v['cmc']:.2f} | {v['clfd']:.2f} |")

    if stages is not None:
        lines += [
            "",
            "## Stage classification (Table 2)",
            "",
            f"Accuracy in percent on {len(stages.test)} test images (test demos) after training "
            f"on {len(stages.train)} images (train and val demos), both balanced over pick/place "
            f"and the {len(stages.cameras)} cameras; classifiers trained on frozen embeddings of "
            f"all cameras for {profile.stage_epochs} epochs. Seen: {', '.join(seen)}; unseen: "
            f"{', '.join(unseen)}. Mean ± std over seeds.",
            "",
            "| encoder | method | MLP seen | MLP seen+unseen | MLP unseen | linear seen | "
            "linear seen+unseen | linear unseen |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for encoder in profile.encoders:
            for method in profile.methods:
                rows = [results[_run_name(method, encoder, s)]["stage"] for s in profile.seeds]
                cells = [
                    _cell([r[k][g] for r in rows]) if unseen or g == "seen" else "-"
                    for k in ("mlp", "linear")
                    for g in ("seen", "seen+unseen", "unseen")
                ]
                lines.append(f"| {encoder} | {method.upper()} | " + " | ".join(cells) + " |")
        lines += [
            "",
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
        lines += [
            "",
            f"## Reinforcement learning ({profile.rl_stage} stage)",
            "",
            f"DDPG + HER (stable-baselines3, gamma 0.99), {profile.rl_episodes} episodes of "
            f"{profile.rl_max_steps} steps, reward -||f(s_t) - f(s_g)|| on the embeddings of "
            f"camera {seen[0]}; the oracle's goal is the true box position. Success is the "
            f"task's own test (box lifted and held); evaluation: {profile.rl_eval_episodes} "
            "episodes on held-out validation demos, deterministic policy.",
            "",
            "| agent | success, last 100 training episodes | evaluation success | evaluation "
            "mean reward | env steps/s |",
            "|---|---|---|---|---|",
        ]
        for label, r in rl_results.items():
            lines.append(
                f"| {label} | {100 * r['train_success_last_100']:.0f} % | "
                f"{100 * r['eval_success_rate']:.0f} % | {r['eval_mean_reward']:.2f} | "
                f"{r['env_steps_per_s']:.0f} |"
            )
        lines += [
            "",
            "Rewards of different encoders live in different embedding spaces, so "
            "compare success rates across agents, and reward curves only within one.",
        ]
        figures["Accumulated reward per episode (DDPG + HER)"] = "rl-rewards.png"

    lines += ["", "## Pictures", ""]
    for caption, name in figures.items():
        lines += [f"**{caption}**", "", f"![{caption}]({name})", ""]

    lines += [
        "## Runs",
        "",
        "| run | train wall time | training img/s | untrained val AE |",
        "|---|---|---|---|",
    ]
    for method, encoder, seed in runs:
        r = results[_run_name(method, encoder, seed)]
        lines.append(
            f"| {_run_name(method, encoder, seed)} | {r['train_wall_s']:.0f} s | "
            f"{r['images_per_s']:.0f} | {r['untrained_val_alignment_error']:.2f} % |"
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


def alignment_table(results_path: str | os.PathLike[str]) -> str:
    """The alignment table of a finished reproduction (for printing at the end of a run)."""
    results = json.loads(pathlib.Path(results_path).read_text())
    rows: dict[tuple[str, str], list[float]] = {}
    for r in results.values():
        rows.setdefault((r["encoder"], r["method"]), []).append(r["best_val_alignment_error"])
    out = ["encoder   method  best val AE %  (mean over seeds)"]
    for (encoder, method), values in sorted(rows.items()):
        out.append(f"{encoder:<9} {method:<7} {np.mean(values):6.2f}")
    return "\n".join(out)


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
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    profile = PROFILES[args.profile]
    if args.seeds:
        profile = dataclasses.replace(profile, seeds=tuple(int(s) for s in args.seeds.split(",")))
    if args.epochs:
        profile = dataclasses.replace(profile, epochs=args.epochs)
    out = args.out or f"reports/{profile.name}"
    started = time.perf_counter()
    path = reproduce(profile, out, data_dir=args.data, progress=not args.no_progress)
    print(f"\n{alignment_table(path.parent / 'results.json')}\n")
    print(f"report: {path} ({time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
