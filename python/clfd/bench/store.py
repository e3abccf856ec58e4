"""Benchmark of the demo store: generation speed, bytes per frame, read throughput.

    python -m clfd.bench.store [--demos 6] [--res 128] [--out DIR]
    python -m clfd.bench.store --compare DIR DIR ...   # read speed of existing data sets

Generates a data set with raw RGB images (zstd chunks) and one with PNG images, reports
demos/s and five-view frames/s of generation and bytes per frame of each, then reads random
single frames and random training-sized batches (256 frames) through ``DemoStore``, against
a plain numpy ``.npy`` memory map of the same frames read the same way, and prints the ratios.
``--compare`` reads existing data sets instead (e.g. one chunk size against another), in
alternating rounds so that a shared machine's load falls on each alike, and prints bytes per
frame and the median frames/s of each.
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile
import time

import numpy as np

from clfd import data


def frames_per_second(read, total: int, budget_s: float = 3.0) -> float:
    read()  # warm-up (page cache, chunk cache)
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < budget_s:
        done += read()
    return done / (time.perf_counter() - start) if done else total / budget_s


def compare(dirs: list[str], rounds: int = 5, budget_s: float = 2.0) -> None:
    """Bytes per frame and read speed (random single frames, random batches of 256) of each
    data set in ``dirs``, measured in ``rounds`` alternating rounds; prints the medians."""
    stores = [data.DemoStore(d) for d in dirs]
    indexes = [
        [(d, s, c) for d, demo in enumerate(st.demos()) for s in range(demo["steps"])
         for c in st.cameras]
        for st in stores
    ]  # fmt: skip
    rng = np.random.default_rng(0)

    def single(store, index) -> int:
        for i in rng.integers(len(index), size=200):
            store.read_frame(*index[i])
        return 200

    def batch(store, index) -> int:
        d, s, c = zip(*(index[i] for i in rng.integers(len(index), size=256)), strict=True)
        store.read_batch(list(d), list(s), list(c))
        return 256

    rates: dict[tuple[int, str], list[float]] = {}
    for _ in range(rounds):
        for k, index in enumerate(indexes):
            for name, read in (("single", single), ("batch", batch)):
                fresh = data.DemoStore(dirs[k])  # a cold chunk cache each round
                rate = frames_per_second(lambda: read(fresh, index), 200, budget_s)  # noqa: B023
                rates.setdefault((k, name), []).append(rate)
    for k, d in enumerate(dirs):
        size = sum(p.stat().st_size for p in pathlib.Path(d).glob("demo_*.mcap"))
        per_demo = size / len(stores[k])
        print(
            f"{d}: {size / len(indexes[k]):.0f} bytes/frame, {per_demo / 1e3:.0f} kB/demo, "
            f"single frames {np.median(rates[(k, 'single')]):,.0f}/s, "
            f"batches of 256 {np.median(rates[(k, 'batch')]):,.0f} frames/s "
            f"(medians of {rounds} rounds)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=6)
    parser.add_argument("--res", type=int, default=128)
    parser.add_argument("--out", default=None, help="where to generate (default: a temp dir)")
    parser.add_argument("--compare", nargs="+", metavar="DIR", help="time existing data sets")
    args = parser.parse_args()
    if args.compare:
        compare(args.compare)
        return
    root = pathlib.Path(args.out or tempfile.mkdtemp(prefix="clfd-bench-store-"))

    sizes = {}
    for png in (False, True):
        out = root / ("png" if png else "raw")
        report = data.generate(out, demos=args.demos, resolution=args.res, png=png, progress=False)
        store = data.DemoStore(out)
        frames = sum(d["steps"] for d in store.demos()) * len(store.cameras)
        size = sum(p.stat().st_size for p in out.glob("demo_*.mcap"))
        sizes[png] = size / frames
        if report["written"]:
            kind, seconds = ("png" if png else "raw"), report["seconds"]
            print(
                f"generation ({kind}): {report['written'] / seconds:.2f}"
                f" demos/s, {report['frames'] / seconds:.0f} frames/s "
                f"({report['frames'] / report['seconds'] / len(store.cameras):.0f} five-view "
                "observations/s)"
            )
    raw_bytes = args.res * args.res * 3
    print(
        f"bytes per {args.res}x{args.res} frame: raw+zstd {sizes[False]:.0f} "
        f"({raw_bytes / sizes[False]:.1f}x smaller than raw), png {sizes[True]:.0f} "
        f"({raw_bytes / sizes[True]:.1f}x)"
    )

    store = data.DemoStore(root / "raw")
    index = [
        (d, s, c)
        for d, demo in enumerate(store.demos())
        for s in range(demo["steps"])
        for c in store.cameras
    ]
    print(f"reading {len(index)} frames of {len(store)} demos")
    baseline = root / "frames.npy"
    stacked = store.read_batch(*map(list, zip(*index, strict=True)))
    np.save(baseline, stacked)
    memmap = np.load(baseline, mmap_mode="r")
    rng = np.random.default_rng(0)

    def store_single() -> int:
        for i in rng.integers(len(index), size=200):
            d, s, c = index[i]
            store.read_frame(d, s, c)
        return 200

    def npy_single() -> int:
        for i in rng.integers(len(index), size=200):
            np.array(memmap[i])
        return 200

    def store_batch() -> int:
        picks = rng.integers(len(index), size=256)
        d, s, c = zip(*(index[i] for i in picks), strict=True)
        store.read_batch(list(d), list(s), list(c))
        return 256

    def npy_batch() -> int:
        memmap[np.sort(rng.integers(len(index), size=256))]
        return 256

    for name, ours, base in [
        ("random single frames", store_single, npy_single),
        ("random batches of 256", store_batch, npy_batch),
    ]:
        a, b = frames_per_second(ours, 200), frames_per_second(base, 200)
        print(
            f"{name}: DemoStore {a:,.0f} frames/s, npy memmap {b:,.0f} frames/s (ratio {a / b:.2f})"
        )


if __name__ == "__main__":
    main()
