"""The stages of the chain, one function each, called in turn by :func:`reproduce`:
:func:`make_data`, :func:`train_encoders`, :func:`evaluate_encoders`, :func:`train_agents`,
then the report (:mod:`clfd.reproduce.report`). Every stage keeps its results in the output
directory (``runs/``, ``eval/``, ``rl/``), so a rerun resumes where a kill stopped it and only
redoes what is missing."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from clfd import InvalidInputError, data, rundir, suite
from clfd.embed import Encoder, load_checkpoint
from clfd.evaluate import (
    StageSet,
    alignment_error_groups,
    alignment_errors,
    stage_baselines,
    stage_classification,
)
from clfd.reproduce.profiles import Profile, training_run
from clfd.reproduce.report import Reproduction, figures, read_jsonl, run_name, write_report
from clfd.rl import plot_rewards, train_agent
from clfd.sampling import FrameIndex
from clfd.train import train

# Bump when an evaluation row changes shape: cached rows of another format are recomputed.
# 3: stage cells carry by_demo and by_phase counts (#27); 4: by_camera, and the test
# alignment error by kind of camera pair (#28).
EVAL_FORMAT = 4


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
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda m: None)

    start = time.perf_counter()
    data_path = make_data(profile, out, data_dir, say=say, progress=progress)
    store = data.DemoStore(str(data_path))
    data.check_generator(store)
    seen = seen_cameras(profile, store, data_path)
    r = Reproduction(
        profile=profile,
        out=out,
        data_path=data_path,
        store=store,
        seen=seen,
        unseen=[c for c in data.fixed_cameras(store) if c not in seen],
        runs=[(m, e, s) for e in profile.encoders for m in profile.methods for s in profile.seeds],
    )
    r.wall["data"] = time.perf_counter() - start

    start = time.perf_counter()
    cameras = seen + (data.random_cameras(store) if profile.train_on_random_cameras else [])
    train_encoders(profile, out, data_path, r.runs, cameras, seen, say=say, progress=progress)
    r.wall["training"] = time.perf_counter() - start

    start = time.perf_counter()
    evaluate_encoders(r, say=say)
    r.wall["evaluation"] = time.perf_counter() - start

    start = time.perf_counter()
    r.rl_results = train_agents(profile, out, data_path, store, seen, say=say, progress=progress)
    r.wall["reinforcement learning"] = time.perf_counter() - start

    start = time.perf_counter()
    say("[5/5] report")
    r.figures = figures(profile, out, store, r.runs, seen)
    r.wall["report"] = time.perf_counter() - start
    path = write_report(r)
    rundir.write_json(out / "results.json", r.results_json())
    return path


def seen_cameras(profile: Profile, store: data.DemoStore, data_path: pathlib.Path) -> list[str]:
    """The profile's seen cameras (``--seen``), refused unless the data set has them all (and
    random cameras, where the profile trains on them)."""
    if profile.train_on_random_cameras and not data.random_cameras(store):
        raise InvalidInputError(
            f"the {profile.name} profile trains on random cameras too, but {data_path} has "
            f"none (cameras {', '.join(store.cameras)}): generate it with --random-cameras K"
        )
    missing = [c for c in profile.seen_cameras if c not in data.fixed_cameras(store)]
    if missing or len(profile.seen_cameras) < 2:
        raise InvalidInputError(
            f"{data_path} has cameras {', '.join(store.cameras)}; the seen cameras "
            f"{', '.join(profile.seen_cameras)} need to be two or more of them: name the cameras "
            f"to train on with --seen (e.g. --seen {','.join(store.cameras[:2])})"
        )
    return list(profile.seen_cameras)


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
            random_cameras=settings.random_cameras,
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
    cameras: list[str],
    seen: list[str],
    *,
    say: Say,
    progress: bool,
) -> None:
    """Stage 2: every run of ``runs`` trained (or resumed) on ``cameras`` into
    ``out/runs/<run>``, validated on the ``seen`` ones."""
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
                cameras=cameras,
                eval_cameras=seen,
                progress=progress,
            )
        )


def evaluate_encoders(r: Reproduction, *, say: Say) -> None:
    """Stage 3: each run's best checkpoint evaluated (test-split alignment error, stage
    classification where the demos have robot state), each row cached in
    ``out/eval/<run>.json``; per seed the stage classification of the baselines
    (:func:`clfd.evaluate.stage_baselines`: untrained encoders, raw pixels, time only), cached
    in ``out/eval/baselines-s<seed>.json``; and, where the profile asks, the temporal suite
    (:func:`clfd.suite.evaluate_runs`). Fills ``r``'s results, stage sets, baselines and
    suites."""
    profile, out, store, runs, seen = r.profile, r.out, r.store, r.runs, r.seen
    cameras = data.fixed_cameras(store)  # random cameras are for training only
    has_stages = all(d["has_robot_state"] for d in store.demos())
    stage_sets: dict[int, StageSet] = {}
    if has_stages:  # one draw per seed: the seed follows every random choice of a run
        for seed in profile.seeds:
            stage_sets[seed] = StageSet.draw(
                store,
                images=profile.stage.images,
                test_images=profile.stage.test_images,
                seed=seed,
                cameras=cameras,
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
        # Every camera of the test demos, once: the seen ones give the Table 1 figure, the
        # unseen ones the seen<->unseen error (#28).
        test_demos = FrameIndex(store, "test").demos
        views = Encoder(model, config).embed_demos(store, test_demos, cameras)
        picked = [cameras.index(c) for c in seen]
        test = alignment_errors([[v[c] for c in picked] for v in views])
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
            "test_alignment_error_groups": alignment_error_groups(views, cameras, seen),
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
    r.results, r.stage_sets, r.baselines = results, stage_sets, baselines
    if profile.suite:
        r.suites = suite.evaluate_runs(out, store, runs, seen=seen, seeds=profile.seeds, say=say)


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
