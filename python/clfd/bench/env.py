"""Environment steps per second: with rendering and encoding (eager and fused encoder, 1
and all torch threads), single and vectorised (the encoder in fp32, the path before precision
was a choice, and in ``auto``: bf16 on CPUs with AMX or AVX512-BF16), against stepping the
physics alone, all in this process, as ratios (the machine's load is printed with them); then
the single env again while another process keeps one core busy, to show whether it collapses
under load.

    python -m clfd.bench.env [--data DIR] [--encoder CHECKPOINT] [--envs 8] [--seconds 5]

Without ``--data`` a small data set is generated into ``data/bench-env``; without
``--encoder`` a TCN encoder (#29's target: 8 vectorised envs at >= 300 steps/s on 2 cores) is
trained for one short epoch on it (the speed does not depend on how well it is trained). Each
vectorised row runs twice: as the vector env steps now (the encoder fused and in
channels_last, each core stepping, rendering and encoding its share of the envs) and as it
did before (eager, contiguous, one thread-pool pass per stage and one encoder call on all
images), the baseline of those changes.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import time

import numpy as np
import torch

from clfd import _native, data
from clfd.config import TrainConfig
from clfd.env import PandaPickPlaceEnv, make_vector_env
from clfd.train import train

LAYOUTS = {"contiguous": torch.contiguous_format, "channels_last": torch.channels_last}


def _step_as_before(vec, actions: np.ndarray) -> list:
    """The vector env's step before each core got its share: one pool pass for all envs'
    physics, one for their rendering, then one encoder call on all their images."""
    envs = vec.envs
    list(vec._pool.map(lambda env, a: env._advance(a), envs, actions))
    frames = np.concatenate(list(vec._pool.map(lambda env: env._frame(), envs)))
    embeddings = envs[0].encoder(frames)
    return [env._outcome(*env._features(e)) for env, e in zip(envs, embeddings, strict=True)]


def _rate(step, seconds: float, per_call: int = 1) -> float:
    step()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        count += per_call
    return count / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/bench-env")
    parser.add_argument("--encoder", default=None)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--camera", default="front")
    args = parser.parse_args()
    path = pathlib.Path(args.data)
    if not (path / "manifest.json").exists():
        data.generate(path, demos=6, resolution=64, splits=(4, 1, 1))
    encoder = args.encoder
    if encoder is None:
        run = train(
            TrainConfig(
                data=str(path),
                out=str(path / "bench-encoder"),
                encoder="tcn",
                epochs=1,
                batch_size=16,
                frame_stride=10,
                progress=False,
            )
        )
        encoder = str(run.run_dir / "best.pt")
    store = data.DemoStore(str(path))
    urdf = data.panda_urdf()
    rng = np.random.default_rng(0)

    def actions_of(n: int, dim: int) -> np.ndarray:
        return rng.uniform(-1, 1, size=(n, dim)).astype(np.float32)

    sim = _native.Sim(robot_urdf=urdf, seed=0)
    # Random actions, as the env rows step: holding exactly still with the gripper not fully
    # open is 5x slower to simulate (about 180 against 1100 steps/s, measured), which made
    # this baseline the slowest row before.
    physics = _rate(lambda: sim.step(actions_of(1, 8)[0]), args.seconds)
    rows: list[tuple[str, float]] = [
        ("physics only (`Sim.step`, random joint velocities)", physics)
    ]
    for actions in ("joint", "end_effector"):
        oracle = PandaPickPlaceEnv(
            path, goal="box", actions=actions, max_steps=10**9, scenes="demos"
        )
        oracle.reset(seed=0)
        dim = oracle.action_dim
        rows.append(
            (
                f"env, oracle goal, {actions} actions (no rendering)",
                _rate(lambda e=oracle, d=dim: e.step(actions_of(1, d)[0]), args.seconds),
            )
        )
    threads = torch.get_num_threads()

    def single_env_rate(n: int, optimize: bool = True) -> float:
        torch.set_num_threads(n)
        single = PandaPickPlaceEnv(
            path,
            encoder=encoder,
            camera=args.camera,
            max_steps=10**9,
            scenes="demos",
            precision="fp32",
        )
        single.encoder.optimize = optimize
        single.reset(seed=0)
        return _rate(lambda: single.step(actions_of(1, 5)[0]), args.seconds)

    for optimize in (False, True):
        what = "fused" if optimize else "eager"
        for n in sorted({1, threads}):
            rows.append(
                (
                    f"env, render + encode ({what}, {n} torch threads), single",
                    single_env_rate(n, optimize),
                )
            )
    vector_rates: dict[tuple[str, int, str], float] = {}
    for precision in ("fp32", "auto"):
        for n in sorted({1, threads}):
            torch.set_num_threads(n)
            vec = make_vector_env(
                path,
                args.envs,
                encoder=encoder,
                camera=args.camera,
                max_steps=10**9,
                scenes="demos",
                precision=precision,
            )
            vec.reset(seed=0)
            shared = vec.envs[0].encoder
            arithmetic = "bf16" if shared.bf16 else "fp32"
            for path_now in (False, True):
                # Before: eager, contiguous, one pass per stage. Now: fused, channels_last,
                # each core its share (the fused copy is made on the first call after this).
                shared.optimize = path_now
                shared.model.to(
                    memory_format=LAYOUTS["channels_last" if path_now else "contiguous"]
                )
                step = vec.step if path_now else lambda a, e=vec: _step_as_before(e, a)
                rate = _rate(lambda s=step: s(actions_of(args.envs, 5)), args.seconds, args.envs)
                which = "now" if path_now else "before"
                vector_rates[precision, n, which] = rate
                what = (
                    f"{precision}: {arithmetic}, {n} torch threads, "
                    + ("fused, channels_last, a share per core" if path_now else
                       "eager, contiguous, one batch (before)")
                )  # fmt: skip
                rows.append((f"env, render + encode ({what}), {args.envs} vectorised", rate))
            vec.close()

    # A busy neighbour: one process spinning on one core, as another job would, at normal
    # priority even when this bench runs at real-time priority (chrt), which it would then
    # starve: these rows mean something only for a bench run at normal priority.
    def normal_priority() -> None:
        if hasattr(os, "sched_setscheduler"):  # Linux only
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    spinner = subprocess.Popen(
        [sys.executable, "-c", "while True: pass"], preexec_fn=normal_priority
    )
    try:
        for n in sorted({1, threads}):
            rows.append(
                (
                    f"env, render + encode (fused, {n} torch threads), single, "
                    "another process busy on one core",
                    single_env_rate(n),
                )
            )
    finally:
        spinner.kill()
        spinner.wait()
    torch.set_num_threads(threads)

    load = os.getloadavg()[0]
    print(
        f"\n## Environment steps/s ({store.width} px {args.camera} camera, {os.cpu_count()} "
        f"cores, load average {load:.1f} at the end)\n"
    )
    print("| what | steps/s | vs physics only |")
    print("|---|---|---|")
    for what, rate in rows:
        print(f"| {what} | {rate:.1f} | {rate / physics:.2f}x |")
    print()
    for n in sorted({1, threads}):
        now, before = vector_rates["auto", n, "now"], vector_rates["auto", n, "before"]
        ratio = now / vector_rates["fp32", n, "now"]
        print(
            f"{args.envs} vectorised envs, auto, {n} torch threads: {now:.0f} steps/s, "
            f"{now / before:.2f}x before; auto {ratio:.2f}x fp32"
        )


if __name__ == "__main__":
    main()
