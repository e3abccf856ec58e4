"""The report of a reproduction, ``report.md``: the claims table with its verdicts, the
tables beside the paper's numbers, the pictures, the statistics, the environment and the
configs, the temporal suite's section where it ran; rendered by :func:`write_report` from the
one object the stages fill, :class:`Reproduction`."""

from __future__ import annotations

import json
import os
import pathlib
import platform
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

import clfd
from clfd import PHASES, data, metrics, rundir, suite
from clfd.embed import Encoder
from clfd.evaluate import (
    STAGE_GROUPS,
    StageSet,
    camera_proportion,
    compare,
    demo_proportion,
    mean_interval,
    plot_alignment_curves,
    plot_embedding_projection,
    plot_nearest_neighbours,
    wilson_interval,
)

if TYPE_CHECKING:
    from clfd.reproduce.profiles import Profile

__all__ = ["Reproduction", "claims_table", "figures", "read_jsonl", "run_name", "write_report"]

# The paper's numbers (Tables 1 and 2), shown beside ours and labelled as the paper's.
PAPER_ALIGNMENT = {
    ("PickPlace", "resnet18"): {"tcn": 24.98, "cmc": 12.79, "clfd": 16.82},
    ("PickPlace", "tcn"): {"tcn": 15.35, "cmc": 4.45, "clfd": 1.90},
    ("Pouring", "resnet18"): {"tcn": 27.20, "cmc": 27.80, "clfd": 23.28},
    ("Pouring", "tcn"): {"tcn": 26.74, "cmc": 24.57, "clfd": 19.84},
}
PAPER_STAGE = {"seen": 100.0, "seen+unseen": 99.41, "unseen": 98.69}  # CLfD, TCN encoder


@dataclass
class Reproduction:
    """What the stages of a reproduction found (:mod:`clfd.reproduce.stages` fills it, stage
    by stage), all :func:`write_report` renders."""

    profile: Profile
    out: pathlib.Path
    data_path: pathlib.Path
    store: data.DemoStore
    seen: list[str]
    unseen: list[str]
    runs: list[tuple[str, str, int]]
    """(method, encoder, seed) of every training run"""
    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    """the evaluation row of each run, by run name"""
    stage_sets: dict[int, StageSet] = field(default_factory=dict)
    """the stage-classification draw of each seed (none without robot state)"""
    baselines: dict[int, dict[str, Any]] = field(default_factory=dict)
    """the stage-classification baselines of each seed"""
    suites: dict[str, list[dict[str, Any]]] | None = None
    """the temporal suite of each method/encoder's runs (None: the profile runs no suite)"""
    rl_results: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    """each agent's runs, by method (and ``oracle``)"""
    figures: dict[str, str] = field(default_factory=dict)
    """caption -> PNG file name in ``out``"""
    wall: dict[str, float] = field(default_factory=dict)
    """seconds each stage took in this invocation"""

    def results_json(self) -> dict[str, Any]:
        """``results.json``: the evaluation rows, the baselines and the agents' results."""
        rl_rows = {
            label: [{k: v for k, v in r.items() if k != "rewards"} for r in agent_runs]
            for label, agent_runs in self.rl_results.items()
        }
        return {"runs": self.results, "stage_baselines": self.baselines, "rl": rl_rows}


def run_name(method: str, encoder: str, seed: int) -> str:
    return f"{method}-{encoder}-s{seed}"


def read_jsonl(path: pathlib.Path) -> list[dict[str, Any]]:
    """A run's metrics.jsonl; a line that is not a JSON object is refused, naming the file."""
    rows = []
    for line in rundir.read_text(path).splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            row = None
        if not isinstance(row, dict):
            raise clfd.DataError(f"{path} has a line that is not a clfd log row: {line[:80]!r}")
        rows.append(row)
    return rows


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


def figures(
    profile: Profile, out: pathlib.Path, store: data.DemoStore, runs: list, seen: list[str]
) -> dict[str, str]:
    figures = {}
    for encoder in profile.encoders:
        histories = {
            m: [
                read_jsonl(out / "runs" / run_name(m, encoder, s) / "metrics.jsonl")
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
        trained = Encoder.load(out / "runs" / run_name(method, encoder, seed) / "best.pt")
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
    rows = [results[run_name(method, encoder, s)] for s in profile.seeds]
    keys = (
        "best_val_alignment_error",
        "test_alignment_error",
        "test_alignment_error_raw",
        "untrained_val_alignment_error",
    )
    return {k: mean_interval([r[k] for r in rows], bounds=(0.0, 100.0)) for k in keys}


def _summaries(rows: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """``out[classifier][group]``: :func:`demo_proportion` over the seeds' stage results."""
    return {k: {g: demo_proportion([r[k][g] for r in rows]) for g in rows[0][k]} for k in rows[0]}


def _stage_summary(
    profile: Profile, results: dict[str, dict[str, Any]], encoder: str, method: str
) -> dict[str, dict[str, dict[str, Any]]]:
    """``out[classifier][group]`` of a method's runs over seeds."""
    return _summaries([results[run_name(method, encoder, s)]["stage"] for s in profile.seeds])


BASELINE_LABELS = {
    "pixels": "raw pixels, 16x16",
    "time": "time only (ceiling)",
}


def _baseline_summaries(
    baselines: dict[int, dict[str, Any]],
) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """``out[label][classifier][group]`` of every baseline over seeds, untrained encoders
    first."""
    seeds = sorted(baselines)
    names = sorted(baselines[seeds[0]], key=lambda n: (not n.startswith("untrained"), n))
    return {
        BASELINE_LABELS.get(n, n.replace("-", " ")): _summaries([baselines[s][n] for s in seeds])
        for n in names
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
            f"| RL, {profile.rl.stage} stage: the CLfD-rewarded agent succeeds where TCN and "
            f"CMC do not | CLfD {_cell(clfd, ' %')} vs {', '.join(versus)}{oracle} | "
            f"{verdict} |"
        )
    return lines


def _phase_table(
    profile: Profile,
    results: dict[str, dict[str, Any]],
    baseline: dict[str, dict[str, dict[str, dict[str, Any]]]],
    group: str,
) -> list[str]:
    """Accuracy per demonstrator phase (``states()["phase"]``) of the MLP in ``group``,
    pooled over seeds: which moments of the task a classifier confuses."""
    rows = {
        f"{encoder} {method.upper()}": _stage_summary(profile, results, encoder, method)
        for encoder in profile.encoders
        for method in profile.methods
    } | {f"*{label}*": s for label, s in baseline.items()}
    present = {p for r in rows.values() if group in r["mlp"] for p in r["mlp"][group]["by_phase"]}
    phases = [p for p in (*PHASES, "unknown") if p in present]
    lines = [
        f"Per phase, MLP, *{group}* (percent correct and test images, pooled over seeds; the "
        "stage switches from pick to place during *lift*):",
        "",
        "| features | " + " | ".join(phases) + " |",
        "|---|" + "---|" * len(phases),
    ]
    for label, summary in rows.items():
        if group not in summary["mlp"]:
            continue
        by_phase = summary["mlp"][group]["by_phase"]
        cells = [
            f"{100 * by_phase[p][0] / by_phase[p][1]:.0f} ({by_phase[p][1]})"
            if by_phase.get(p, [0, 0])[1]
            else "-"
            for p in phases
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + [""]


def _invariance(
    profile: Profile,
    results: dict[str, dict[str, Any]],
    baselines: dict[int, dict[str, Any]],
    unseen: list[str],
) -> list[str]:
    """Does a method's embedding transfer to cameras it never saw? Test alignment error
    between a seen and an unseen camera beside seen<->seen, and the seen->unseen stage
    accuracy of each unseen camera."""
    pairs = ["seen<->seen", "seen<->unseen", *(f"seen<->{c}" for c in unseen)]
    lines = [
        "## Viewpoint invariance (beyond the paper)",
        "",
        "Test alignment error (percent, L2-normalised embeddings) between cameras of the same "
        "test demo, by kind of pair: *seen<->seen* is Table 1's; *seen<->unseen* matches "
        "frames of a camera the encoder never trained on against a seen one (both ways); "
        "*ratio*: seen<->unseen over seen<->seen, mean over seeds (1: as good as between seen "
        "cameras). 95 % t-intervals over seeds.",
        "",
        "| encoder | method | " + " | ".join(pairs) + " | ratio |",
        "|---|---|" + "---|" * (len(pairs) + 1),
    ]
    for encoder in profile.encoders:
        for method in profile.methods:
            rows = [
                results[run_name(method, encoder, s)]["test_alignment_error_groups"]
                for s in profile.seeds
            ]
            cells = [
                _cell(mean_interval([r[k] for r in rows], bounds=(0.0, 100.0)))
                if all(k in r for r in rows)
                else "-"
                for k in pairs
            ]
            ratio = mean_interval(
                [r["seen<->unseen"] / max(r["seen<->seen"], 1e-9) for r in rows], bounds=(0, 1e9)
            )
            lines.append(
                f"| {encoder} | {method.upper()} | " + " | ".join(cells) + f" | {_cell(ratio)} |"
            )
    if baselines:  # stage sets were drawn
        lines += [
            "",
            "Stage classification trained on the seen cameras and tested on each unseen camera "
            "(MLP, percent; intervals as in Table 2: a bootstrap over test demos widened to "
            "the t-interval over seeds). The wrist camera moves with the hand: its view is "
            "egocentric, unlike any fixed camera's.",
            "",
            "| features | " + " | ".join(unseen) + " |",
            "|---|" + "---|" * len(unseen),
        ]
        labelled = [
            (
                f"{encoder} {method.upper()}",
                [results[run_name(method, encoder, s)]["stage"] for s in profile.seeds],
            )
            for encoder in profile.encoders
            for method in profile.methods
        ]
        seeds = sorted(baselines)
        names = sorted(baselines[seeds[0]], key=lambda n: (not n.startswith("untrained"), n))
        labelled += [
            (f"*{BASELINE_LABELS.get(n, n.replace('-', ' '))}*", [baselines[s][n] for s in seeds])
            for n in names
        ]
        for label, stage_rows in labelled:
            cells = [r["mlp"].get("seen->unseen") for r in stage_rows]
            summaries = [camera_proportion(cells, c) if all(cells) else None for c in unseen]
            lines.append(
                f"| {label} | " + " | ".join(_cell(x) if x else "-" for x in summaries) + " |"
            )
    return lines + [""]


def _kept_away(manifest: dict[str, Any]) -> str:
    """What the data set's random cameras keep clear of, as the manifest records it."""
    drawn = (manifest.get("scene") or {}).get("random_cameras") or {}
    away = drawn.get("keep_away_from") or []
    if not away:
        return " (the random cameras may stand anywhere, near the unseen cameras too)"
    return (
        f" (no random camera within {drawn.get('min_angle_deg', 0):g} degrees of the viewing "
        f"direction of {', '.join(away)})"
    )


def write_report(reproduction: Reproduction) -> pathlib.Path:
    """Writes ``report.md`` into ``reproduction.out`` and returns its path."""
    profile, out, store = reproduction.profile, reproduction.out, reproduction.store
    seen, unseen, runs = reproduction.seen, reproduction.unseen, reproduction.runs
    results, stage_sets = reproduction.results, reproduction.stage_sets
    baselines, rl_results = reproduction.baselines, reproduction.rl_results
    figures = dict(reproduction.figures)
    manifest = data.manifest(store)
    source = manifest.get("source", "clfd-sim")
    dataset = "PickPlace" if source.startswith("clfd-sim") else source
    seeds = list(profile.seeds)
    lines = [f"# CLfD reproduction: `{profile.name}` profile", ""]
    lines += [f"> {note}" for note in profile.notes] + [""]
    drawn = data.random_cameras(store)
    trained_on = f"the seen cameras **{', '.join(seen)}**"
    if profile.train_on_random_cameras:
        trained_on += (
            f" and the {len(drawn)} random cameras of each demo (validated, and stages "
            "classified, on the fixed cameras only)"
        )
    lines += [
        f"Data: `{reproduction.data_path}`, {len(store)} demos ({manifest.get('source', '?')}), "
        f"{store.width}x{store.height} px, cameras {', '.join(data.fixed_cameras(store))}"
        + (f" and {len(drawn)} random ones" if drawn else "")
        + f". Encoders are trained on {trained_on}; unseen: {', '.join(unseen) or '-'}"
        + (_kept_away(manifest) if drawn else "")
        + ". "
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
        "Stage accuracies: a bootstrap over the test demos (2000 resamples of the demos, the "
        "same for every seed, pooled over seeds: every seed's test images come from the same "
        "few demos, so they are not independent draws), widened to the t-interval over seeds "
        "where n >= 2. RL success rates: the Wilson interval of the episodes pooled over "
        "seeds (each held-out episode is its own scene), widened the same way.",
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
        counts = ", ".join(
            f"{g} {sample[g]['images']} from {sample[g]['demos']} demos"
            for g in groups
            if g in sample
        )
        baseline = _baseline_summaries(baselines)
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
            f"{profile.stage.epochs} full-batch epochs. Seen: {', '.join(seen)}; unseen: "
            f"{', '.join(unseen)}. Test images per cell, pooled over seeds: {counts}. "
            "Beside the trained encoders, what they are measured against: the same "
            "architectures untrained (random init), the raw pixels averaged down to 16x16, and "
            "a ceiling that sees only how far through its demo a frame is.",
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
            for label, summaries in baseline.items():
                summary = summaries[classifier]
                cells = [_cell(summary[g]) if g in summary else "-" for g in groups]
                lines.append(f"| - | *{label}* | " + " | ".join(cells) + " |")
            lines.append("")
        lines += _phase_table(profile, results, baseline, "seen")
        if unseen:
            lines += _phase_table(profile, results, baseline, "seen->unseen")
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
    if unseen:
        lines += ["", *_invariance(profile, results, baselines if stage_sets else {}, unseen)]

    if rl_results:
        eval_episodes = profile.rl.eval_episodes
        first = next(iter(rl_results.values()))[0]
        agent_steps = first.get("max_steps", profile.rl.max_steps)
        action_text = (
            "joint-velocity actions (the paper's)"
            if profile.rl.actions == "joint"
            else "end-effector actions (gripper displacement, yaw and gripper, through the "
            "world's IK; the paper uses joint velocities)"
        )
        demo_text = (
            f"{profile.rl.demo_episodes} goal-demo episodes seeding the replay buffer"
            + (
                f" with a cloning loss of weight {profile.rl.demo_cloning}"
                if profile.rl.demo_cloning
                else ""
            )
            if profile.rl.demo_episodes
            else "no demonstrations (the paper's setting)"
        )
        scripted = profile.rl.scenes == "scripted"
        scene_text = (
            "Every training episode is a fresh scene (box and goal drawn from a new seed), its "
            "goal frame made by the scripted demonstrator there."
            if scripted
            else "Training episodes take the test demos' scenes and goal frames."
        )
        lines += [
            "",
            f"## Reinforcement learning ({profile.rl.stage} stage)",
            "",
            f"DDPG + HER (stable-baselines3, gamma 0.99), {profile.rl.episodes} episodes of "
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

    if reproduction.suites is not None:
        lines += ["", *suite.report_section(reproduction.suites)]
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
        r = results[run_name(method, encoder, seed)]
        lines.append(
            f"| {run_name(method, encoder, seed)} | {r['train_wall_s']:.0f} s | "
            f"{r['images_per_s']:.0f} | {r['untrained_val_alignment_error']:.2f} % | "
            f"{r['best_epoch']} / {r['last_epoch']} |"
        )
    lines += [
        "",
        "Wall time of this invocation (a resumed run only counts what it redid): "
        + ", ".join(f"{k} {v:.0f} s" for k, v in reproduction.wall.items())
        + ".",
    ]
    lines += ["", "## Environment", "", f"- rendering adapter: {_adapter()}"]
    lines += [f"- {k}: {v}" for k, v in _versions().items()]
    first = run_name(*runs[0])
    config = rundir.read_json(out / "runs" / first / "config.json")
    lines += [
        "",
        "## Configs",
        "",
        f"Profile (`profile.json`) and the config of `{first}` "
        "(every run's is in `runs/<run>/config.json`; they differ in method, encoder, "
        "seed, image size and the method's own settings):",
        "",
        "```json",
        json.dumps(config, indent=2),
        "```",
        "",
    ]
    path = out / "report.md"
    rundir.write_text(path, "\n".join(lines))
    return path


def claims_table(report_path: str | os.PathLike[str]) -> str:
    """The claims section of a finished report (printed at the end of a run)."""
    lines = pathlib.Path(report_path).read_text().splitlines()
    if "## Claims" not in lines:
        return "(no claims table: the data set is not the simulated pick-and-place task)"
    start = lines.index("## Claims")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return "\n".join(line for line in lines[start:end] if line.startswith("|"))
