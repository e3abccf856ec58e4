"""Does reinforcement learning learn? DDPG + HER agents on the pick stage, then the place stage:
the oracle (true box position) and agents rewarded by CLfD, TCN and CMC embeddings (TCN encoder
backbone, as the paper's RL figure), several seeds each, the same budget for all, with and
without demonstrations (``--settings paper,demos``); success on held-out scenes with 95 %
Wilson intervals, held-out success of the deterministic policy against env steps (every
``--curve-every`` episodes, mean and band over seeds) beside the training episodes' success
(PNG), and a probe of how well each encoder's embeddings locate the box (what an
embedding-rewarded agent must find).

    python -m clfd.bench.rl --jobs 2                      # everything: hours on 2 cores
    python -m clfd.bench.rl --agents oracle --settings demos --eval-episodes 30   # the README's
    python -m clfd.bench.rl --agents oracle --settings paper,demos --seeds 3

Without ``--data`` a data set is generated into ``data/bench-rl`` (30 demos, 64 px,
front/top/overhead); the encoders are trained on it (``--encoder-epochs``) unless given as
``--encoder clfd=PATH`` (repeatable). Agents train on scripted scenes (a fresh one every
episode) and are judged on held-out seeds (``--scenes demos``: the data set's test and
validation demos instead). Every run keeps its directory under ``--out``, so a rerun resumes
and reuses finished agents (a smaller ``--seeds`` reuses the first seeds); ``--jobs N`` trains N
agents at once, each in its own process on one torch thread (the same results as one after
another: the runs are seeded and independent). Prints a Markdown
table and writes ``results.json`` (``results-sac.json`` for SAC; a stage run on its own adds
to the other stages' table) and ``success-<stage>.png`` to ``--out``. ``--select`` also keeps
each agent's policy at its held-out curve's best point, the curve then measured on validation
scenes apart from the test scenes, and reports that policy's test success beside the final
one's (its runs and files take a ``-select`` suffix: another protocol). The README's "What
learns" section has the figures and what was tried.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import json
import multiprocessing
import pathlib
import time
from typing import Any

import numpy as np

from clfd import data
from clfd.evaluate import wilson_interval
from clfd.rl import RLConfig, train_agent

METHODS = ("clfd", "tcn", "cmc")


def _encoders(args: argparse.Namespace, data_path: pathlib.Path, out: pathlib.Path) -> dict:
    """Checkpoint per embedding method: given, or trained here with a TCN backbone."""
    from clfd.config import TrainConfig
    from clfd.train import train

    given = dict(item.split("=", 1) for item in args.encoder)
    checkpoints = {}
    for method in [a for a in args.agents if a in METHODS]:
        if method in given:
            checkpoints[method] = given[method]
            continue
        run = train(
            TrainConfig(
                data=str(data_path),
                out=str(out / "encoders" / method),
                method=method,
                encoder="tcn",
                cameras=["front", "top", "overhead"],
                epochs=args.encoder_epochs,
                batch_size=16,
                frame_stride=3,
                progress=args.progress,
            )
        )
        checkpoints[method] = str(run.run_dir / "best.pt")
    return checkpoints


def box_probe(checkpoint: str, data_path: pathlib.Path, camera: str, untrained: bool = False):
    """How well the box's position can be read off an encoder's embeddings, the one thing an
    embedding-rewarded agent must find to pick it: R^2 of a ridge regression from the
    embedding of every approach-phase frame (box at rest, the arm moving) of the training
    demos to the box's x, y, scored on the other demos' frames (1: exact, 0: no better than
    the mean position). ``untrained``: the same architecture at its random initialisation
    (seed 0), the baseline that training should beat."""
    import torch

    from clfd.embed import Encoder
    from clfd.encoders import build_encoder

    store = data.DemoStore(str(data_path))
    encoder = Encoder.load(checkpoint, "cpu")
    if untrained:
        torch.manual_seed(0)
        model = build_encoder(encoder.config.encoder, embedding_dim=encoder.embedding_dim)
        encoder = Encoder(model.eval(), encoder.config)
    demos = [d for d, info in enumerate(store.demos()) if info["has_robot_state"]]
    views = encoder.embed_demos(store, demos, [camera])
    features, targets, train = [], [], []
    for d, per_camera in zip(demos, views, strict=True):
        states = store.states(d)
        approach = states["phase"] == 0
        features.append(per_camera[0][approach])
        targets.append(states["box_position"][approach, :2])
        train.append(np.full(approach.sum(), store.demos()[d]["split"] == "train"))
    x, y, fit = np.concatenate(features), np.concatenate(targets), np.concatenate(train)
    mean, scale = x[fit].mean(0), x[fit].std(0) + 1e-6
    x = np.hstack([(x - mean) / scale, np.ones((len(x), 1))])
    ridge = 1e-2 * len(x[fit]) * np.eye(x.shape[1])
    weights = np.linalg.solve(x[fit].T @ x[fit] + ridge, x[fit].T @ y[fit])
    residual = ((x[~fit] @ weights - y[~fit]) ** 2).sum()
    return float(1.0 - residual / ((y[~fit] - y[fit].mean(0)) ** 2).sum())


def mean_goal_contrasts(
    checkpoints: dict[str, str], data_path: pathlib.Path, stages: list[str], args
) -> dict[str, dict[str, float]]:
    """Per method and stage, how well XIRL's one goal tells a held-out demo's stage end from
    its start (:meth:`clfd.env.PandaPickPlaceEnv.mean_goal_contrast`: 1, the goal's reward
    does not say where the stage ends), in the goal space the runs reward in."""
    from clfd.env import PandaPickPlaceEnv

    contrasts: dict[str, dict[str, float]] = {}
    for method, checkpoint in checkpoints.items():
        for stage in stages:
            env = PandaPickPlaceEnv(
                str(data_path),
                encoder=checkpoint,
                stage=stage,
                camera=args.camera,
                goal_embedding="mean",
                distance=args.distance,
                precision=args.precision,
            )
            contrasts.setdefault(method, {})[stage] = env.mean_goal_contrast()
            env.close()
    return contrasts


def _curve(run_dir: pathlib.Path, window: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """(cumulative env steps, running success rate over the last ``window`` episodes)."""
    with open(run_dir / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    steps = np.cumsum([int(r["steps"]) for r in rows])
    success = np.array([int(r["success"]) for r in rows], float)
    running = np.array([success[max(0, i - window + 1) : i + 1].mean() for i in range(len(rows))])
    return steps, running


def _plot(
    heldout: dict[str, list[list[dict[str, Any]]]],
    training: dict[str, list[tuple[np.ndarray, np.ndarray]]],
    path: pathlib.Path,
    title: str,
    curve_scenes: str,
) -> None:
    """Two panels: held-out success of the deterministic policy on ``curve_scenes`` against
    env steps (mean over seeds, band from the lowest to the highest seed), and the training
    episodes' running success (with exploration noise: what the agent experienced, not what
    it can do)."""
    from clfd.plots import pyplot

    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), dpi=110, sharey=True)
    for k, (label, runs) in enumerate(heldout.items()):
        points = min((len(run) for run in runs), default=0)
        if points == 0:
            continue
        steps = np.array([p["env_steps"] for p in runs[0][:points]])
        success = np.array([[p["success_rate"] for p in run[:points]] for run in runs])
        left.plot(steps, success.mean(0), color=f"C{k}", marker="o", ms=3, label=label)
        left.fill_between(steps, success.min(0), success.max(0), color=f"C{k}", alpha=0.2)
    for k, (label, runs) in enumerate(training.items()):
        for j, (steps, success) in enumerate(runs):
            right.plot(steps, success, color=f"C{k}", alpha=0.8, label=label if j == 0 else None)
    left.set_ylim(-0.02, 1.02)
    for ax, name in ((left, f"held-out success (deterministic policy, {curve_scenes})"),
                     (right, "training success (last 50 episodes, with noise)")):  # fmt: skip
        ax.set_xlabel("env steps")
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


SETTINGS = ("paper", "demos")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/bench-rl")
    parser.add_argument("--demos", type=int, default=30, help="demos to generate (no --data)")
    parser.add_argument("--out", default="runs/bench-rl")
    parser.add_argument("--agents", default="oracle,clfd,tcn,cmc")
    parser.add_argument("--stages", default="pick,place")
    parser.add_argument(
        "--settings",
        default="paper,demos",
        help="paper: no demonstrations in the agent; demos: --demo-episodes of them in its "
        "replay buffer and the cloning loss (Nair et al.)",
    )
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=60, help="per agent, seed and stage")
    parser.add_argument("--eval-episodes", type=int, default=50, help="held-out scenes")
    parser.add_argument(
        "--curve-every", type=int, default=None,
        help="episodes between held-out evaluations of the curve (default: episodes / 6)",
    )  # fmt: skip
    parser.add_argument("--curve-scenes", type=int, default=20, help="held-out scenes per point")
    parser.add_argument(
        "--select", action="store_true",
        help="also evaluate each agent's policy at its curve's best point (the curve then on "
        "validation scenes, apart from the test scenes)",
    )  # fmt: skip
    parser.add_argument("--scenes", default="scripted", choices=["scripted", "demos"])
    parser.add_argument("--actions", default="end_effector", choices=["end_effector", "joint"])
    parser.add_argument(
        "--observation", default="goal", choices=["goal", "embedding", "state"],
        help="what every agent sees: goal (its own: the embedding, or the oracle's features), "
        "embedding, or state (the same for all: only the reward differs)",
    )  # fmt: skip
    parser.add_argument("--demo-episodes", type=int, default=100)
    parser.add_argument("--demo-cloning", type=float, default=1.0)
    parser.add_argument(
        "--action-noise", type=float, default=RLConfig.action_noise, help="exploration noise"
    )
    parser.add_argument("--goal-embedding", default="demo", choices=["demo", "mean"],
                        help="demo (the paper's) or mean (XIRL's) embedding goal")  # fmt: skip
    parser.add_argument("--distance", default="raw", choices=["raw", "normalised"])
    parser.add_argument("--algorithm", default="ddpg", choices=["ddpg", "sac"])
    parser.add_argument("--encoder", action="append", default=[], help="METHOD=CHECKPOINT")
    parser.add_argument("--encoder-epochs", type=int, default=10)
    parser.add_argument("--camera", default="front")
    parser.add_argument(
        "--precision", default="auto", choices=["auto", "fp32", "bf16"],
        help="the env's encoder (auto: bf16 where the CPU has it); the #27 rerun ran fp32",
    )  # fmt: skip
    parser.add_argument(
        "--jobs", type=int, default=1,
        help="agents trained at once, one process and one torch thread each (one per core)",
    )  # fmt: skip
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=False)
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    args.agents = args.agents.split(",")
    suffix = ("" if args.algorithm == "ddpg" else f"-{args.algorithm}") + (
        "-select" if args.select else ""
    )
    if args.curve_every is None:
        args.curve_every = max(1, args.episodes // 6)
    unknown = sorted(set(args.agents) - {"oracle", *METHODS})
    if unknown:
        parser.error(f"unknown agents {unknown}: choose from oracle, {', '.join(METHODS)}")
    settings = args.settings.split(",")
    if set(settings) - set(SETTINGS):
        parser.error(f"--settings: choose from {', '.join(SETTINGS)}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data_path = pathlib.Path(args.data)
    started = time.perf_counter()
    if not (data_path / "manifest.json").exists():
        # The encoders train on it; scripted scenes need no more. With --scenes demos the
        # validation demos are the held-out evaluation scenes, the test demos the training goals.
        val = test = max(1, args.demos // 6)
        data.generate(
            data_path,
            demos=args.demos,
            resolution=64,
            cameras=["front", "top", "overhead"],
            splits=(args.demos - val - test, val, test),
            progress=args.progress,
        )
    checkpoints = _encoders(args, data_path, out)
    probes = {m: box_probe(c, data_path, args.camera) for m, c in checkpoints.items()}
    if checkpoints:
        first = next(iter(checkpoints.values()))
        probes["untrained"] = box_probe(first, data_path, args.camera, untrained=True)

    results: dict[str, Any] = {"args": vars(args), "box_probe_r2": probes, "stages": {}}
    if args.goal_embedding == "mean":
        results["mean_goal_contrast"] = mean_goal_contrasts(
            checkpoints, data_path, args.stages.split(","), args
        )
    runs = {}  # (stage, setting, agent) -> the seeds' configs
    for stage in args.stages.split(","):
        for setting in settings:
            demo_episodes = args.demo_episodes if setting == "demos" else 0
            for agent in args.agents:
                runs[stage, setting, agent] = [
                    RLConfig(
                        data=str(data_path),
                        encoder=checkpoints.get(agent, ""),
                        goal="box" if agent == "oracle" else "embedding",
                        stage=stage,
                        scenes=args.scenes,
                        # DDPG's runs keep their names of before SAC came (reused on rerun).
                        out=str(out / stage / setting / f"{agent}{suffix}-s{seed}"),
                        algorithm=args.algorithm,
                        camera=args.camera,
                        precision=args.precision,
                        actions=args.actions,
                        observation=args.observation,
                        goal_embedding=args.goal_embedding,
                        distance=args.distance,
                        episodes=args.episodes,
                        eval_episodes=args.eval_episodes,
                        curve_every=args.curve_every,
                        curve_scenes=args.curve_scenes,
                        select=args.select,
                        demo_episodes=demo_episodes,
                        demo_cloning=demo_cloning(args) if demo_episodes else 0.0,
                        action_noise=args.action_noise,
                        seed=seed,
                        progress=args.progress and args.jobs == 1,
                    )
                    for seed in range(args.seeds)
                ]
    finished = train_agents([c for seeds in runs.values() for c in seeds], args.jobs)
    rewarded = any(agent != "oracle" for agent in args.agents)
    reward_form = embedding_reward(args) if rewarded else ""
    for stage in args.stages.split(","):
        rows, curves, heldout = {}, {}, {}
        for (run_stage, setting, agent), configs in runs.items():
            if run_stage != stage:
                continue
            seeds = [finished[c.out] for c in configs]
            for config, result in zip(configs, seeds, strict=True):
                curves.setdefault(f"{agent}, {setting}", []).append(_curve(config.run_dir()))
                heldout.setdefault(f"{agent}, {setting}", []).append(
                    result.get("heldout_curve", [])
                )
            rows[f"{setting}/{agent}"] = _row(setting, agent, seeds)
        seen = (
            "each agent its own"
            if args.observation == "goal"
            else f"every agent the {args.observation}"
        )
        name = f"{args.algorithm.upper()} + HER, {stage} stage, {seen} observation"
        if reward_form:
            name += f", {reward_form}"
        scenes = "validation scenes" if args.select else "first test scenes"
        _plot(heldout, curves, out / f"success-{stage}{suffix}.png", name, scenes)
        results["stages"][stage] = rows
    results["wall_s"] = time.perf_counter() - started
    _keep_other_stages(out / f"results{suffix}.json", results)
    (out / f"results{suffix}.json").write_text(json.dumps(results, indent=2))

    cloning = demo_cloning(args)
    print(
        f"\n## {args.algorithm.upper()} + HER: {args.episodes} episodes x {args.seeds} seeds "
        "per agent, "
        f"{args.actions} actions, {args.scenes} scenes, demos setting: {args.demo_episodes} demo "
        f"episodes, {f'cloning {cloning}' if cloning else 'no cloning loss'}; "
        f"action noise {args.action_noise}; "
        + (f"{reward_form}; " if reward_form else "")
        + f"wall {results['wall_s'] / 60:.1f} min\n"
    )
    header = "| stage | setting | agent | held-out success (95 % CI) | per seed |"
    print(header + " training, last 100 | env steps/s |")
    print("|---|---|---|---|---|---|---|")
    for stage, rows in results["stages"].items():
        for row in rows.values():
            low, high = row["interval"]
            print(
                f"| {stage} | {row['setting']} | {row['agent']} | "
                f"{100 * row['eval_success']:.0f} % [{100 * low:.0f}, {100 * high:.0f}] of "
                f"{row['eval_episodes']} | "
                f"{', '.join(f'{100 * s:.0f}' for s in row['per_seed'])} | "
                f"{', '.join(f'{100 * s:.0f}' for s in row['train_success_last_100'])} | "
                f"{row['env_steps_per_s']:.0f} |"
            )
    if args.select:
        print("\nThe policy at each curve's best point (chosen on validation scenes), on the test")
        print("scenes:\n\n| stage | setting | agent | held-out success (95 % CI) | per seed |"
              " at episode |\n|---|---|---|---|---|---|")  # fmt: skip
        for stage, rows in results["stages"].items():
            for row in rows.values():
                if "selected_eval_success" not in row:
                    continue
                low, high = row["selected_interval"]
                print(
                    f"| {stage} | {row['setting']} | {row['agent']} | "
                    f"{100 * row['selected_eval_success']:.0f} % [{100 * low:.0f}, "
                    f"{100 * high:.0f}] of {row['eval_episodes']} | "
                    f"{', '.join(f'{100 * s:.0f}' for s in row['selected_per_seed'])} | "
                    f"{', '.join(str(e) for e in row['selected_episode'])} |"
                )
    print(
        "\nBox position (x, y) read off the embeddings of approach frames, R^2 of a ridge "
        "probe on held-out demos: " + ", ".join(f"{m.upper()} {r:.2f}" for m, r in probes.items())
    )
    for method, stages in results.get("mean_goal_contrast", {}).items():
        print(
            f"XIRL's mean goal, {method.upper()}: d(held-out stage end, goal) / d(start, goal) "
            + ", ".join(f"{stage} {c:.2f}" for stage, c in stages.items())
            + " (1: the goal does not tell them apart)"
        )
    return results


def embedding_reward(args: argparse.Namespace) -> str:
    """Which form of the embedding reward the runs have, for the plots' titles and the table's
    header (the oracle's reward is the true distance either way)."""
    if args.goal_embedding == "demo" and args.distance == "raw":
        return "the paper's embedding reward"
    if args.goal_embedding == "mean" and args.distance == "normalised":
        return "XIRL's embedding reward"
    return f"embedding reward: {args.goal_embedding} goal, {args.distance} distance"


def demo_cloning(args: argparse.Namespace) -> float:
    """The demos setting's cloning-loss weight: DDPG's (Nair et al.); SAC has no cloning loss."""
    return args.demo_cloning if args.algorithm == "ddpg" else 0.0


# Arguments that may differ between invocations writing one results file, a stage each.
PER_INVOCATION = {"stages", "agents", "jobs", "progress", "encoder"}


def _keep_other_stages(path: pathlib.Path, results: dict[str, Any]) -> None:
    """Adds to ``results`` the stages of an earlier ``path`` that this invocation did not run,
    when it was made with the same protocol (``--stages pick`` then ``--stages place`` make
    one table); a stage run again replaces its earlier table and plot."""
    if not path.exists():
        return
    earlier = json.loads(path.read_text())
    differ = sorted(
        k
        for k in set(earlier.get("args", {})) | set(results["args"])
        if k not in PER_INVOCATION and earlier.get("args", {}).get(k) != results["args"].get(k)
    )
    if differ:
        print(f"{path}: replacing a table made with other settings ({', '.join(differ)} differ)")
        return
    stages = {**earlier.get("stages", {}), **results["stages"]}
    results["stages"] = stages
    results["box_probe_r2"] = {**earlier.get("box_probe_r2", {}), **results["box_probe_r2"]}
    if "mean_goal_contrast" in results:
        earlier_contrast = earlier.get("mean_goal_contrast", {})
        results["mean_goal_contrast"] = {
            m: {**earlier_contrast.get(m, {}), **results["mean_goal_contrast"].get(m, {})}
            for m in dict.fromkeys([*earlier_contrast, *results["mean_goal_contrast"]])
        }
    results["args"] = {**results["args"], "stages": ",".join(stages)}


def train_agents(configs: list[RLConfig], jobs: int) -> dict[str, dict[str, Any]]:
    """Trains (or finds finished) every run of ``configs``, ``jobs`` at a time, each in a
    fresh process (spawned: the renderer and torch's threads do not survive a fork);
    returns each run's result by its ``out``. A run that fails stops the rest once the
    running ones end; every finished run keeps its directory, so a rerun picks them up."""
    results = {}
    context = multiprocessing.get_context("spawn")
    # A fresh process per run, --jobs 1 included: a run's memory goes back with its process.
    # One process once kept several GB per finished run (17 GB resident in the third run of a
    # serial bench), which paged a 24 GB machine to a crawl: most likely the encoder's outputs,
    # views of torch tensors, pinning freed memory (copies now: clfd.embed.Encoder.__call__).
    pool = concurrent.futures.ProcessPoolExecutor(jobs, mp_context=context, max_tasks_per_child=1)
    with pool:
        futures = {pool.submit(train_agent, c): c for c in configs}
        for done, future in enumerate(concurrent.futures.as_completed(futures), 1):
            config = futures[future]
            try:
                results[config.out] = result = future.result()
            except BaseException:
                for other in futures:
                    other.cancel()
                raise
            print(
                f"[{done}/{len(configs)}] {config.out}: held-out success "
                f"{100 * result['eval_success_rate']:.0f} % of {result['eval_episodes']}",
                flush=True,
            )
    return results


def _pooled(rates: list[float], episodes: list[int]) -> tuple[float, list[float]]:
    """Success pooled over seeds x scenes, and the Wilson interval of the pooled count."""
    successes = sum(round(rate * n) for rate, n in zip(rates, episodes, strict=True))
    n = sum(episodes)
    low, high = (max(0.0, v / 100) for v in wilson_interval(successes, n))  # fractions
    return successes / max(n, 1), [low, high]


def _row(setting: str, agent: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Held-out success of one agent over its seeds: pooled over seeds x scenes, with the
    Wilson interval of the pooled count (the per-seed rates beside it show the spread); with
    --select the same of the policies its curves selected."""
    episodes = [r["eval_episodes"] for r in runs]
    success, interval = _pooled([r["eval_success_rate"] for r in runs], episodes)
    selected = {}
    if all(r.get("selected") for r in runs):
        chosen = [r["selected"] for r in runs]
        rate, low_high = _pooled([c["eval_success_rate"] for c in chosen], episodes)
        selected = {
            "selected_eval_success": rate,
            "selected_interval": low_high,
            "selected_per_seed": [c["eval_success_rate"] for c in chosen],
            "selected_episode": [c["episode"] for c in chosen],
            "selected_curve_success": [c["success_rate"] for c in chosen],
        }
    return {
        "setting": setting,
        "agent": agent,
        "eval_success": success,
        "interval": interval,
        "eval_episodes": sum(episodes),
        "per_seed": [r["eval_success_rate"] for r in runs],
        "train_success_last_100": [r["train_success_last_100"] for r in runs],
        "env_steps": int(np.mean([r["env_steps"] for r in runs])),
        "env_steps_per_s": float(np.mean([r["env_steps_per_s"] for r in runs])),
        **selected,
    }


if __name__ == "__main__":
    main()
