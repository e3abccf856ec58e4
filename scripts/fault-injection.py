"""Fault injection: kills at many moments, concurrent writers, a corpus of damaged files.

    .venv/bin/python scripts/fault-injection.py [--kills 12] [--damaged 200] [--out DIR]

Not part of `make test` (it takes several minutes). Each part prints what it did and the
counts; the script exits 1 if anything was lost or a damaged file went undetected.

1. generation: `clfd gen-demos` killed (SIGKILL) at random moments, then rerun; the result must
   be byte-identical to an uninterrupted run and pass `--check`.
2. concurrent writers: shards 0/2 and 1/2 and a duplicate full run on one directory at once;
   every demo present once, `--check` clean.
3. training: `clfd train` killed at random moments, then rerun to the end; `metrics.jsonl` must
   hold each epoch exactly once, `best.pt` must be the best logged trained epoch, no `.partial`.
4. reinforcement learning: `clfd rl` (the oracle) killed at random moments, then rerun: it
   must finish with every episode logged once.
5. a full disk: generation and training on a tiny tmpfs must say the disk is full, naming
   the file (root only).
6. damaged files: truncations and single-bit flips of a demo; `verify` must report every one,
   and the undamaged demos beside it must still read.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import torch
from clfd import data

CLI = [sys.executable, "-m", "clfd.cli"]
# One log time origin for every data set made here, so independent runs compare byte for byte.
os.environ.setdefault("SOURCE_DATE_EPOCH", "1797292800")
GEN = ["--demos", "4", "--res", "24", "--cameras", "front,top", "--jobs", "2", "--splits", "2/1/1"]


def run(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, check=False, **kw)


def killed_at(args: list[str], delay: float) -> None:
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def generation(root: pathlib.Path, kills: int, rng: random.Random) -> tuple[int, int]:
    reference = root / "gen-reference"
    started = time.perf_counter()
    assert run([*CLI, "gen-demos", "--out", str(reference), *GEN]).returncode == 0
    duration = time.perf_counter() - started
    survived = 0
    for k in range(kills):
        out = root / f"gen-killed-{k}"
        for _ in range(rng.randint(1, 3)):  # killed once to three times before finishing
            killed_at([*CLI, "gen-demos", "--out", str(out), *GEN], rng.uniform(0.5, duration))
        finished = run([*CLI, "gen-demos", "--out", str(out), *GEN])
        same = all(
            (out / p.name).read_bytes() == p.read_bytes() for p in reference.glob("demo_*.mcap")
        )
        if finished.returncode == 0 and same and not data.verify(out):
            survived += 1
        else:
            print(f"  LOST: {out} ({finished.stderr.strip()[-200:]})")
    print(f"generation: {survived} of {kills} killed runs resumed byte-identical")
    return survived, kills


def concurrent_writers(root: pathlib.Path) -> tuple[int, int]:
    out = root / "shared"
    writers = [
        subprocess.Popen(
            [*CLI, "gen-demos", "--out", str(out), *GEN, *extra], stderr=subprocess.PIPE
        )
        for extra in (["--shard", "0/2"], ["--shard", "1/2"], [])
    ]
    codes = [w.wait() for w in writers]
    problems = data.verify(out)
    demos = len(data.DemoStore(str(out))) if not problems else 0
    ok = codes == [0, 0, 0] and not problems and demos == 4
    print(f"concurrent writers: exit codes {codes}, {demos} of 4 demos, {len(problems)} problems")
    return int(ok), 1


def training(root: pathlib.Path, kills: int, rng: random.Random) -> tuple[int, int]:
    store = root / "gen-reference"
    args = ["--data", str(store), "--cameras", "front,top", "--batch-size", "8", "--epochs", "4",
            "--frame-stride", "2", "--no-progress"]  # fmt: skip
    consistent = 0
    for k in range(kills):
        out = root / f"train-killed-{k}"
        cmd = [*CLI, "train", *args, "--out", str(out)]
        for _ in range(rng.randint(1, 3)):
            killed_at(cmd, rng.uniform(2.0, 25.0))
        finished = run(cmd)
        rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        epochs = [r["epoch"] for r in rows]
        trained = [r for r in rows if r["epoch"] > 0]
        best_logged = min(trained, key=lambda r: r["val_alignment_error"])["epoch"]
        best = torch.load(out / "best.pt", weights_only=True)["epoch"]
        leftovers = list(out.glob("*.partial"))
        if finished.returncode == 0 and epochs == list(range(5)) and best == best_logged:
            consistent += not leftovers
        else:
            print(f"  INCONSISTENT: {out}: epochs {epochs}, best.pt {best}, logged {best_logged}")
    print(f"training: {consistent} of {kills} killed runs consistent after the rerun")
    return consistent, kills


def reinforcement_learning(root: pathlib.Path, kills: int, rng: random.Random) -> tuple[int, int]:
    store = root / "gen-reference"
    args = ["--data", str(store), "--goal", "box", "--episodes", "6", "--max-steps", "20",
            "--learning-starts", "10", "--batch-size", "16", "--checkpoint-every", "2",
            "--eval-episodes", "1", "--no-progress"]  # fmt: skip
    finished = 0
    for k in range(kills):
        out = root / f"rl-killed-{k}"
        cmd = [*CLI, "rl", *args, "--out", str(out)]
        for _ in range(rng.randint(1, 3)):
            killed_at(cmd, rng.uniform(2.0, 20.0))
        result = run(cmd)
        rows = (out / "episodes.csv").read_text().splitlines()[1:] if result.returncode == 0 else []
        if result.returncode == 0 and (out / "result.json").exists() and len(rows) == 6:
            finished += 1
        else:
            print(f"  NOT FINISHED: {out} ({result.stderr.strip()[-300:]})")
    print(f"reinforcement learning: {finished} of {kills} killed runs finished on rerun")
    return finished, kills


def full_disk(root: pathlib.Path) -> tuple[int, int]:
    """Generation, training, export and embedding on a tiny tmpfs (needs root to mount;
    skipped otherwise)."""
    if os.geteuid() != 0:
        print("full disk: skipped (mounting a small tmpfs needs root)")
        return 0, 0
    said = 0
    for size, cmd in (
        ("300k", [*CLI, "gen-demos", *GEN, "--res", "64", "--out"]),
        ("2m", [*CLI, "train", "--data", str(root / "gen-reference"), "--cameras", "front,top",
                "--epochs", "1", "--no-progress", "--out"]),
        ("64k", [*CLI, "export-lerobot", str(root / "gen-reference"), "--out"]),
        ("16k", [*CLI, "embed", "--checkpoint", str(root / "train-killed-0" / "best.pt"),
                 "--data", str(root / "gen-reference"), "--out"]),
    ):  # fmt: skip
        mount = root / f"full-{size}"
        mount.mkdir(exist_ok=True)
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)], check=True
        )
        try:
            result = run([*cmd, str(mount / "out")])
        finally:
            subprocess.run(["umount", str(mount)], check=False)
        ok = result.returncode == 2 and "the disk is full" in result.stderr
        said += ok and str(mount / "out") in result.stderr
        if not ok:
            print(f"  UNCLEAR: {cmd[3]}: {result.stderr.strip()[-300:]}")
    print(f"full disk: {said} of 4 commands said the disk is full and named the file")
    return said, 4


def damaged_files(root: pathlib.Path, count: int, rng: random.Random) -> tuple[int, int]:
    source = root / "gen-reference"
    detected = 0
    for k in range(count):
        out = root / "damaged"
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(source, out)
        victim = out / "demo_00001.mcap"
        raw = bytearray(victim.read_bytes())
        if k % 4 == 0:
            del raw[rng.randrange(len(raw)) :]  # truncated
        else:
            raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)  # one flipped bit
        victim.write_bytes(raw)
        problems = data.verify(out)
        found = [p for p, _ in problems if pathlib.Path(p).name == "demo_00001.mcap"]
        others_fine = len(problems) == len(found)
        detected += bool(found) and others_fine
        if not found:
            print(f"  UNDETECTED damage {k}")
    print(f"damaged files: {detected} of {count} detected, the other demos unaffected")
    return detected, count


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=12)
    parser.add_argument("--damaged", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="work directory (default: a temporary one)")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    root = pathlib.Path(args.out or tempfile.mkdtemp(prefix="clfd-faults-"))
    root.mkdir(parents=True, exist_ok=True)
    results = [
        generation(root, args.kills, rng),
        concurrent_writers(root),
        training(root, args.kills, rng),
        reinforcement_learning(root, args.kills, rng),
        full_disk(root),
        damaged_files(root, args.damaged, rng),
    ]
    good, total = sum(r[0] for r in results), sum(r[1] for r in results)
    print(f"\nall: {good} of {total} survived or detected; work directory {root}")
    return 0 if good == total else 1


if __name__ == "__main__":
    sys.exit(main())
