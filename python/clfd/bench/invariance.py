"""Which ingredient buys viewpoint invariance? Encoders trained on {the paper's 3 fixed cameras,
+ augmentation, + random cameras, + both} x {CLfD, TCN, CMC} x seeds, on one data set, all at
the same budget, then measured where the paper's protocol does not look: a stage classifier
fitted on the seen cameras (front, top, overhead) and tested on each unseen one (right, and
the egocentric wrist), and the alignment error between a seen and an unseen camera of the same
test demo beside the error between seen cameras.

    python -m clfd.bench.invariance --out reports/invariance     # the study: ~2 h, 2 cores
    python -m clfd.bench.invariance --demos 12 --epochs 2 --seeds 1 --out /tmp/inv   # smoke

The data set (``--demos`` at ``--res`` px, the five fixed cameras plus ``--random-cameras``
drawn per demo, none within 20 degrees of the right camera's viewing direction: see
docs/data.md) is generated into ``<out>/data`` unless ``--data`` names one with those cameras.
Every run trains into ``<out>/runs/<setting>-<method>-s<seed>`` (resumed if killed, reused
when done) and validates on the seen fixed cameras only, so the unseen ones never choose a
checkpoint; its evaluation is cached in ``<out>/eval``. ``--reuse FILE`` takes the evaluated
runs of an earlier study's ``results.json`` (same budget and data set, checked) instead of
training them again, so a committed study can gain a setting without its runs at hand:

    python -m clfd.bench.invariance --out reports/invariance \
        --reuse docs/results/invariance/results.json       # trains only what FILE lacks

Writes ``report.md``,
``results.json`` and ``invariance.png`` to ``--out`` (the committed ones are copies in
docs/results/invariance/; docs/reproduce.md says how to run it as two processes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np

from clfd import data, rundir
from clfd.bench.metrics import cpu_clock_ghz
from clfd.config import TrainConfig
from clfd.embed import Encoder, load_checkpoint
from clfd.evaluate import (
    StageSet,
    alignment_error_groups,
    camera_proportion,
    compare,
    demo_proportion,
    mean_interval,
    stage_classification,
)
from clfd.reproduce.report import read_jsonl
from clfd.sampling import FrameIndex
from clfd.train import train

SEEN = ("front", "top", "overhead")
UNSEEN = ("right", "wrist")
# setting -> (augmentation, random training cameras)
SETTINGS = {
    "paper": (False, False),
    "augment": (True, False),
    "random": (False, True),
    "both": (True, True),
}
# The targets for the best setting (#28).
TARGETS = {"right": 90.0, "wrist": 75.0, "within": 95.0, "ratio": 1.5}
EVAL_FORMAT = 1
# Fewer test demos than this give no verdict on an accuracy.
MIN_TEST_DEMOS = 3


def _data(args: argparse.Namespace, out: pathlib.Path) -> data.DemoStore:
    path = pathlib.Path(args.data) if args.data else out / "data"
    if args.data is None:  # generates, or resumes a partial set (one of other settings: refused)
        test = max(1, args.demos // 6)
        data.generate(
            path,
            demos=args.demos,
            resolution=args.res,
            random_cameras=args.random_cameras,
            splits=(args.demos - 2 * test, test, test),
            progress=args.progress,
        )
    store = data.DemoStore(str(path))
    data.check_generator(store)
    missing = sorted(set(SEEN + UNSEEN) - set(store.cameras))
    if missing:
        raise SystemExit(f"{path} lacks the cameras {missing}: generate it with clfd gen-demos")
    drawn = (data.manifest(store).get("scene") or {}).get("random_cameras", {})
    if data.random_cameras(store) and (
        "right" not in drawn.get("keep_away_from", []) or drawn.get("min_angle_deg", 0) < 20
    ):
        raise SystemExit(
            f"{path}: its random cameras may look like the held-out right camera "
            f"(keep_away_from {drawn.get('keep_away_from')}, min_angle_deg "
            f"{drawn.get('min_angle_deg')}): the study needs right kept 20 degrees away"
        )
    return store


def _train(
    args: argparse.Namespace, store: data.DemoStore, out: pathlib.Path, name: str, seed: int
) -> pathlib.Path:
    setting, method = name.split("-")[:2]
    augment, random = SETTINGS[setting]
    cameras = list(SEEN) + (data.random_cameras(store) if random else [])
    result = train(
        TrainConfig(
            data=str(store.path),
            out=str(out / "runs" / name),
            method=method,
            encoder=args.encoder,
            cameras=cameras,
            eval_cameras=list(SEEN),
            epochs=args.epochs,
            batch_size=args.batch_size,
            frame_stride=args.frame_stride,
            augment=augment,
            seed=seed,
            progress=args.progress,
            tensorboard=False,
        )
    )
    return result.run_dir


def _evaluate(
    args: argparse.Namespace,
    store: data.DemoStore,
    run_dir: pathlib.Path,
    stages: StageSet,
    seed: int,
    cache: pathlib.Path,
) -> dict[str, Any]:
    """Test alignment error by kind of camera pair and the stage classification of one run,
    cached beside the others (recomputed when its checkpoint is newer)."""
    best = run_dir / "best.pt"
    settings = {
        "data": str(store.path),
        "stage_images": args.stage_images,
        "stage_test_images": args.stage_test_images,
        "stage_epochs": args.stage_epochs,
    }
    if cache.exists() and cache.stat().st_mtime >= best.stat().st_mtime:
        row = rundir.read_cache(cache, EVAL_FORMAT)
        if row is not None and row.get("settings") == settings:
            return row
    model, config = load_checkpoint(best)
    cameras = [*SEEN, *UNSEEN]
    views = Encoder(model, config).embed_demos(store, FrameIndex(store, "test").demos, cameras)
    row = {
        "format": EVAL_FORMAT,
        "settings": settings,
        "alignment": alignment_error_groups(views, cameras, SEEN),
        "stage": stage_classification(
            model, config, store, stages, seen=SEEN, epochs=args.stage_epochs, seed=seed
        )["mlp"],
    }
    cache.parent.mkdir(parents=True, exist_ok=True)
    rundir.write_json(cache, row)
    return row


# What must agree for an earlier study's runs to be reused (--reuse).
BUDGET_ARGS = (
    "demos", "res", "random_cameras", "encoder", "seeds", "epochs", "batch_size",
    "frame_stride", "stage_images", "stage_test_images", "stage_epochs",
)  # fmt: skip


def _reusable_runs(
    path: pathlib.Path, args: argparse.Namespace, stage_sets: dict[int, StageSet]
) -> tuple[dict[str, dict[str, list[dict[str, Any]]]], float]:
    """The evaluated runs of an earlier ``results.json`` and their training minutes, after
    checking that it ran at this budget and on this data set: each reused row's test rows per
    demo must be the ones this data set's stage set draws (demos regenerated differently, or
    another data set, draw others)."""
    prior = json.loads(path.read_text())
    differ = [k for k in BUDGET_ARGS if prior["args"].get(k) != getattr(args, k)]
    if differ:
        raise SystemExit(
            f"--reuse {path}: it ran with other settings ("
            + ", ".join(f"{k} {prior['args'].get(k)} here {getattr(args, k)}" for k in differ)
            + ")"
        )
    for seed, stages in stage_sets.items():
        demos, counts = np.unique(stages.test[:, 0], return_counts=True)
        drawn = {str(d): int(c) for d, c in zip(demos, counts, strict=True)}
        for setting, methods in prior["runs"].items():
            for method, rows in methods.items():
                got = {d: n for d, (_, n) in rows[seed]["stage"]["seen+unseen"]["by_demo"].items()}
                if got != drawn:
                    raise SystemExit(
                        f"--reuse {path}: {setting}-{method}-s{seed} was tested on other stage "
                        f"rows ({got}) than this data set draws ({drawn}): another data set"
                    )
    runs = sum(len(rows) for methods in prior["runs"].values() for rows in methods.values())
    return prior["runs"], prior["meta"]["train_min"] / max(runs, 1)


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """One setting and method over its seeds: within-seen and per-unseen-camera stage
    accuracy (bootstrap over test demos widened to the t-interval over seeds), alignment
    errors and their ratio (t-intervals over seeds)."""
    transfer = [r["stage"]["seen->unseen"] for r in rows]
    summary: dict[str, Any] = {"within": demo_proportion([r["stage"]["seen"] for r in rows])}
    for camera in UNSEEN:
        summary[camera] = camera_proportion(transfer, camera)
    for pair in ("seen<->seen", "seen<->unseen", *(f"seen<->{c}" for c in UNSEEN)):
        summary[pair] = mean_interval([r["alignment"][pair] for r in rows], bounds=(0.0, 100.0))
    summary["ratio"] = mean_interval(
        [r["alignment"]["seen<->unseen"] / max(r["alignment"]["seen<->seen"], 1e-9) for r in rows],
        bounds=(0.0, np.inf),
    )
    return summary


def _cell(s: dict[str, Any] | None) -> str:
    if s is None:
        return "-"
    if s["ci95"] is None:
        return f"{s['mean']:.1f} (1 seed)"
    return f"{s['mean']:.1f} [{s['ci95'][0]:.1f}, {s['ci95'][1]:.1f}]"


def _verdict(a: dict[str, Any], b: dict[str, Any], lower_is_better: bool = False) -> str:
    if a["ci95"] is None or b["ci95"] is None or min(a["n"], b["n"]) < 2:
        return "no verdict (1 seed)"  # a bootstrap over demos alone ignores training seeds
    demos = min(a.get("demos", MIN_TEST_DEMOS), b.get("demos", MIN_TEST_DEMOS))
    if demos < MIN_TEST_DEMOS:  # a bootstrap over one or two demos has no spread to speak of
        return f"no verdict ({demos} test demos)"
    return compare(a["ci95"], b["ci95"], lower_is_better=lower_is_better)


def _meets(s: dict[str, Any], key: str) -> str:
    """Whether a summary's interval clears the target: holds, does not hold, or undecided."""
    target, (lo, hi) = TARGETS[key], s[key]["ci95"] or (s[key]["mean"],) * 2
    if key == "ratio":
        lo, hi = -hi, -lo
        target = -target
    return "holds" if lo >= target else "does not hold" if hi < target else "undecided"


def report(
    summaries: dict[str, dict[str, dict[str, Any]]], args: argparse.Namespace, meta: dict[str, Any]
) -> str:
    methods = args.methods
    lines = [
        "# Which ingredient buys viewpoint invariance?",
        "",
        f"`python -m clfd.bench.invariance {' '.join(meta['argv'])}`: {meta['store']}. "
        f"Encoder `{args.encoder}`, {args.epochs} epochs, batch {args.batch_size}, frame stride "
        f"{args.frame_stride}, seeds {list(range(args.seeds))}, the same budget for every "
        "setting (an epoch draws one pair per training step whatever the number of cameras). "
        f"Seen (validation, classifier training): {', '.join(SEEN)}; unseen: "
        f"{', '.join(UNSEEN)}. Settings: *paper* trains on the seen cameras; *augment* adds "
        "random resized crops and colour jitter drawn per image; *random* adds the "
        f"{meta['random_cameras']} random cameras of each demo; *both* both. "
        f"{meta['cpu']}; the runs trained for {meta['train_min']:.0f} min in all (their "
        f"validation included); this invocation took {meta['wall_min']:.0f} min"
        + (
            f" ({meta['reused']['runs']} of the runs were evaluated earlier and reused from "
            f"`{meta['reused']['from']}`, on the same data set and budget)."
            if meta.get("reused")
            else "."
        ),
        "",
        "Stage accuracy (percent, MLP on frozen embeddings): *within*: trained and tested on "
        "the seen cameras (the paper's column); *right* and *wrist*: trained on the seen cameras, "
        "tested on that unseen camera. Intervals: a bootstrap over test demos widened to the "
        "t-interval over seeds. Alignment error (percent, lower is better) between cameras of "
        "a test demo, t-intervals over seeds; *ratio*: seen<->unseen over seen<->seen.",
        "",
        "| setting | method | within | right | wrist | AE seen<->seen | AE seen<->unseen | "
        "AE seen<->right | AE seen<->wrist | ratio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for setting in args.settings:
        for method in methods:
            s = summaries[setting][method]
            cells = ["within", *UNSEEN, "seen<->seen", "seen<->unseen"]
            cells += [f"seen<->{c}" for c in UNSEEN] + ["ratio"]
            lines.append(
                f"| {setting} | {method.upper()} | " + " | ".join(_cell(s[k]) for k in cells) + " |"
            )
    ingredient_rows = []
    # Each setting against the paper's, and both against random: what augmentation adds.
    pairs = [(s, "paper") for s in args.settings if s != "paper"] + [("both", "random")]
    for method in methods:
        for setting, reference in pairs:
            if setting not in summaries or reference not in summaries:
                continue
            s, base = summaries[setting][method], summaries[reference][method]
            ingredient_rows.append(
                f"| {method.upper()} | {setting} vs {reference} | "
                + " | ".join(_verdict(s[c], base[c]) for c in UNSEEN)
                + f" | {_verdict(s['seen<->unseen'], base['seen<->unseen'], True)} |"
            )
    loss_rows = []
    for setting in args.settings if "clfd" in methods else ():
        ours = summaries[setting]["clfd"]
        for other in (m for m in methods if m != "clfd"):
            theirs = summaries[setting][other]
            loss_rows.append(
                f"| {setting} | CLfD vs {other.upper()} | "
                + " | ".join(_verdict(ours[c], theirs[c]) for c in UNSEEN)
                + f" | {_verdict(ours['seen<->unseen'], theirs['seen<->unseen'], True)} |"
            )
    if ingredient_rows or loss_rows:  # a study of one setting and method has nothing to compare
        lines += [
            "",
            "## Verdicts",
            "",
            "Only where the 95 % intervals separate (a conservative test: the arms share each "
            "seed's test demos and stage set, which unpaired intervals ignore); *tie within "
            "noise* otherwise. CMC keeps a memory bank per training camera: with the random "
            "cameras each entry is refreshed less often (3 + the random cameras instead of 3), a "
            "handicap of its own in *random* and *both*.",
        ]
    if ingredient_rows:
        lines += [
            "",
            "Each ingredient against the paper's setting, and *both* against *random* (what "
            "augmentation adds to the random cameras), same method (seen->unseen accuracy on "
            "right and wrist, and the seen<->unseen alignment error):",
            "",
            "| method | setting | right | wrist | AE seen<->unseen |",
            "|---|---|---|---|---|",
            *ingredient_rows,
        ]
    if loss_rows:
        lines += [
            "",
            "CLfD's loss against TCN's and CMC's at equal ingredients:",
            "",
            "| setting | comparison | right | wrist | AE seen<->unseen |",
            "|---|---|---|---|---|",
            *loss_rows,
        ]
    best_setting, best_method = max(
        ((s, m) for s in args.settings for m in methods),
        key=lambda sm: summaries[sm[0]][sm[1]]["right"]["mean"],
    )
    best = summaries[best_setting][best_method]
    lines += [
        "",
        f"Targets (#28) for the best setting by right-camera accuracy, *{best_setting}* with "
        f"{best_method.upper()} (chosen on these test figures, so the check is optimistic): "
        f"right >= {TARGETS['right']:.0f} %: {_meets(best, 'right')}; "
        f"wrist >= {TARGETS['wrist']:.0f} %: {_meets(best, 'wrist')}; within >= "
        f"{TARGETS['within']:.0f} %: {_meets(best, 'within')}; alignment ratio <= "
        f"{TARGETS['ratio']}: {_meets(best, 'ratio')}.",
        "",
        "![seen->unseen stage accuracy per setting and method](invariance.png)",
        "",
    ]
    return "\n".join(lines)


def plot(summaries: dict[str, dict[str, dict[str, Any]]], args: argparse.Namespace, path) -> None:
    """Seen->unseen accuracy per setting (groups) and method (bars), one panel per unseen
    camera, with the 95 % intervals and chance."""
    from clfd.plots import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, len(UNSEEN), figsize=(11, 4), dpi=110, sharey=True)
    width = 0.8 / len(args.methods)
    x = np.arange(len(args.settings))
    for ax, camera in zip(axes, UNSEEN, strict=True):
        for k, method in enumerate(args.methods):
            cells = [summaries[s][method][camera] for s in args.settings]
            means = np.array([c["mean"] for c in cells])
            lo = np.array([c["ci95"][0] if c["ci95"] else c["mean"] for c in cells])
            hi = np.array([c["ci95"][1] if c["ci95"] else c["mean"] for c in cells])
            ax.bar(x + (k - (len(args.methods) - 1) / 2) * width, means, width,
                   yerr=[means - lo, hi - means], capsize=3, label=method.upper())  # fmt: skip
        ax.axhline(50, color="grey", ls="--", lw=1, label="chance")
        ax.set_xticks(x, args.settings)
        ax.set_ylim(0, 100)
        ax.set_title(f"trained on {', '.join(SEEN)}; tested on {camera}", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("stage accuracy, %")
    axes[0].legend(fontsize=8)
    fig.suptitle("Seen->unseen stage classification (MLP on frozen embeddings)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="reports/invariance")
    parser.add_argument("--data", default=None, help="an existing data set (default: <out>/data)")
    parser.add_argument("--demos", type=int, default=36)
    parser.add_argument("--res", type=int, default=64)
    parser.add_argument("--random-cameras", type=int, default=8)
    parser.add_argument("--settings", default=",".join(SETTINGS))
    parser.add_argument("--methods", default="clfd,tcn,cmc")
    parser.add_argument("--encoder", default="tcn", choices=["tcn", "resnet18"])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--frame-stride", type=int, default=3)
    parser.add_argument("--stage-images", type=int, default=2000)
    parser.add_argument("--stage-test-images", type=int, default=500)
    parser.add_argument("--stage-epochs", type=int, default=500)
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=False)
    parser.add_argument(
        "--reuse", default=None, help="an earlier study's results.json whose runs are reused"
    )
    args = parser.parse_args(argv)
    args.settings = args.settings.split(",")
    args.methods = args.methods.split(",")
    unknown = sorted(set(args.settings) - set(SETTINGS))
    if unknown:
        parser.error(f"unknown settings {unknown}: choose from {', '.join(SETTINGS)}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    store = _data(args, out)
    if any(SETTINGS[s][1] for s in args.settings) and not data.random_cameras(store):
        parser.error(f"{store.path} has no random cameras (generate it with --random-cameras)")
    stage_sets = {
        seed: StageSet.draw(
            store,
            images=args.stage_images,
            test_images=args.stage_test_images,
            seed=seed,
            cameras=[*SEEN, *UNSEEN],
        )
        for seed in range(args.seeds)
    }
    rows: dict[str, dict[str, list[dict[str, Any]]]] = {}
    train_s, reused = 0.0, 0
    prior, prior_run_min = (
        _reusable_runs(pathlib.Path(args.reuse), args, stage_sets) if args.reuse else ({}, 0.0)
    )
    for setting in args.settings:
        for method in args.methods:
            if method in prior.get(setting, {}):
                print(f"[invariance] {setting}-{method}: reused from {args.reuse}", flush=True)
                rows.setdefault(setting, {})[method] = prior[setting][method]
                reused += args.seeds
                train_s += 60 * prior_run_min * args.seeds
                continue
            for seed in range(args.seeds):
                name = f"{setting}-{method}-s{seed}"
                print(f"[invariance] {name}", flush=True)
                run_dir = _train(args, store, out, name, seed)
                train_s += read_jsonl(run_dir / "metrics.jsonl")[-1]["wall_s"]
                row = _evaluate(
                    args, store, run_dir, stage_sets[seed], seed, out / "eval" / f"{name}.json"
                )
                rows.setdefault(setting, {}).setdefault(method, []).append(row)
    summaries = {s: {m: summarise(rows[s][m]) for m in args.methods} for s in args.settings}
    meta = {
        "argv": sys.argv[1:] if argv is None else argv,
        "store": f"{len(store)} demos at {store.width} px, cameras {', '.join(store.cameras)}",
        "random_cameras": len(data.random_cameras(store)),
        "cpu": cpu_clock_ghz()[1],
        "wall_min": (time.perf_counter() - started) / 60,
        "train_min": train_s / 60,
        "reused": {"from": args.reuse, "runs": reused} if reused else None,
    }
    plot(summaries, args, out / "invariance.png")
    (out / "report.md").write_text(report(summaries, args, meta))
    results = {"args": vars(args), "meta": meta, "summaries": summaries, "runs": rows}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print((out / "report.md").read_text())
    return results


if __name__ == "__main__":
    main()
