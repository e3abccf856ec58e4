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

Last, the ceiling of the vector env on this machine: each stage of one env step timed alone on
one core (physics with inverse kinematics, rendering one image, encoding a core's share of the
images, with the encoder's multiply-adds and the rate its convolutions reach, and the rest of a
step in Python), and the steps/s that the machine's cores would give if those stages of all
envs overlapped perfectly. A target above the ceiling needs a cheaper encoder or faster
arithmetic (bf16), not a better schedule.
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


def _multiply_adds(model: torch.nn.Module, x: torch.Tensor) -> int:
    """Multiply-adds of one forward pass of ``model`` on ``x`` in its convolutions and linear
    layers (all but a few per cent of a convolutional encoder's arithmetic)."""
    total = 0

    def count(module: torch.nn.Module, _inputs: tuple, out: torch.Tensor) -> None:
        nonlocal total
        if isinstance(module, torch.nn.Conv2d):
            per_output = module.in_channels // module.groups * int(np.prod(module.kernel_size))
        else:
            per_output = module.in_features
        total += out.numel() * per_output

    hooks = [
        m.register_forward_hook(count)
        for m in model.modules()
        if isinstance(m, torch.nn.Conv2d | torch.nn.Linear)
    ]
    try:
        with torch.inference_mode():
            model(x)
    finally:
        for hook in hooks:
            hook.remove()
    return total


def ceiling(path: pathlib.Path, encoder: str, camera: str, envs: int, seconds: float) -> dict:
    """Each stage of a vector env's step timed alone on one core (seconds an env step; the
    rest: what a whole single-env step takes beyond physics, rendering and encoding), the
    encoder's multiply-adds an image, and the steps/s of ``envs`` envs if the machine's cores
    overlapped those stages perfectly."""
    torch.set_num_threads(1)
    env = PandaPickPlaceEnv(
        path, encoder=encoder, camera=camera, max_steps=10**9, scenes="demos", precision="auto"
    )
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    cores = os.cpu_count() or 1
    share = -(-envs // cores)  # the images one core encodes per vector step

    def action() -> np.ndarray:
        return rng.uniform(-1, 1, 5).astype(np.float32)

    physics = 1 / _rate(lambda: env._advance(action()), seconds)
    render = 1 / _rate(env._frame, seconds)
    frame = env._frame()
    one_image = 1 / _rate(lambda: env.encoder(frame), seconds)
    frames = np.concatenate([frame] * share)
    encode = 1 / _rate(lambda: env.encoder(frames), seconds) / share
    # The rest of a step (checks, observation, reward, info) is Python under the GIL.
    step = 1 / _rate(lambda: env.step(action()), seconds)
    rest = max(step - physics - render - one_image, 0.0)
    x = env.encoder._preprocess_for(frames.shape[2])(frames[:1])
    macs = _multiply_adds(env.encoder._fused_network(), x)
    return {
        "cores": cores,
        "share": share,
        "bf16": env.encoder.bf16,
        "physics": physics,
        "render": render,
        "encode": encode,
        "rest": rest,
        "multiply_adds": macs,
        "steps_per_s": cores / (physics + render + encode + rest),
    }


def _describe_ceiling(c: dict, envs: int) -> str:
    return (
        f"Ceiling of {envs} vectorised envs on {c['cores']} cores (each stage timed alone on one "
        f"core; {'bf16' if c['bf16'] else 'fp32'} encoder): physics with inverse kinematics "
        f"{c['physics'] * 1e3:.2f} ms, rendering {c['render'] * 1e3:.2f} ms, encoding "
        f"{c['encode'] * 1e3:.2f} ms an env step ({c['multiply_adds'] / 1e6:.0f} M "
        f"multiply-adds an image in batches of {c['share']}: "
        f"{2 * c['multiply_adds'] / c['encode'] / 1e9:.0f} GFLOP/s on one core) and "
        f"{c['rest'] * 1e3:.2f} ms of the rest (checks, observation, reward), so at most "
        f"{c['steps_per_s']:.0f} steps/s if the stages of all envs overlapped perfectly"
    )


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
    limit = ceiling(path, encoder, args.camera, args.envs, args.seconds)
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
    now = vector_rates["auto", 1, "now"]
    reached = now / limit["steps_per_s"]
    print(f"\n{_describe_ceiling(limit, args.envs)}: the vector env reaches {reached:.0%} of it.")


if __name__ == "__main__":
    main()
