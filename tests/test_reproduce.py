"""Evaluation and the one-command reproduction, end to end on a tiny setting."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import re

import numpy as np
import pytest
from clfd import InvalidInputError, data, suite
from clfd.data import DemoStore
from clfd.embed import load_checkpoint
from clfd.evaluate import (
    StageSet,
    classify,
    compare,
    demo_bootstrap,
    mean_interval,
    wilson_interval,
)
from clfd.methods import METHODS
from clfd.reproduce import (
    PROFILES,
    STEPS_PER_DEMO,
    DataConfig,
    ReproduceArgs,
    StageConfig,
    claims_table,
    estimate_training_seconds,
    reproduce,
)
from clfd.reproduce.stages import seen_cameras

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_stage_set_is_balanced_and_keeps_test_demos_apart(tiny_demos):
    store = data.DemoStore(tiny_demos)
    stages = StageSet.draw(store, images=120, test_images=24, seed=0)
    assert len(stages.train) == 96 and len(stages.test) == 24
    splits = [d["split"] for d in store.demos()]
    for rows, allowed, per_group in (
        (stages.train, {"train", "val"}, 16),
        (stages.test, {"test"}, 4),
    ):
        counts = np.zeros((len(store.cameras), 2), dtype=int)
        np.add.at(counts, (rows[:, 2], rows[:, 3]), 1)
        assert (counts == per_group).all(), counts
        assert {splits[d] for d in rows[:, 0]} <= allowed
        for demo, step, _, label in rows[:10]:
            assert store.states(int(demo))["stage"][step] == label
    with pytest.raises(ValueError, match="at least 6 training and 6 test"):
        StageSet.draw(store, images=10, test_images=4)


def test_stage_classifier_separates_separable_features_and_is_at_chance_on_shuffled_labels():
    rng = np.random.default_rng(0)
    labels = rng.integers(2, size=2000)
    features = rng.normal(size=(2000, 32)).astype(np.float32)
    features[:, :4] += 3.0 * (2 * labels[:, None] - 1)  # two clusters 6 sigma apart
    train, test = slice(0, 1000), slice(1000, None)
    for hidden in (64, None):
        predicted = classify(
            features[train], labels[train], features[test], hidden=hidden, epochs=200, seed=0
        )
        assert (predicted == labels[test]).mean() >= 0.99
        # Labels shuffled against the features (train and test): nothing left to learn.
        shuffled = rng.permutation(labels)
        predicted = classify(
            features[train], shuffled[train], features[test], hidden=hidden, epochs=200, seed=0
        )
        correct = int((predicted == shuffled[test]).sum())
        lo, hi = wilson_interval(correct, 1000)
        assert lo - 2 < 50 < hi + 2, (correct, lo, hi)  # chance, allowing for the draw


def test_the_demo_bootstrap_counts_demos_not_images():
    # Regression test for #27: 1000 test images from 4 demos, two all right and two all wrong,
    # are evidence of 4 draws, not 1000; the Wilson interval of the pooled images says 50 +- 3.
    by_demo = [{"0": [250, 250], "1": [250, 250], "2": [0, 250], "3": [0, 250]}]
    lo, hi = demo_bootstrap(by_demo)
    wilson = wilson_interval(500, 1000)
    assert lo <= 25 and hi >= 75 and wilson[1] - wilson[0] < 7, (lo, hi, wilson)
    # Agreement across demos gives a tight interval; two seeds pool their images per demo.
    same = {str(d): [240, 250] for d in range(4)}
    lo, hi = demo_bootstrap([same, same])
    assert lo == hi == 96.0


def test_intervals_and_verdicts():
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(40.4, abs=0.1) and hi == pytest.approx(59.6, abs=0.1)
    assert wilson_interval(0, 10)[0] == pytest.approx(0) and wilson_interval(10, 10)[
        1
    ] == pytest.approx(100)
    one = mean_interval([12.0])
    assert one["n"] == 1 and one["ci95"] is None and one["std"] is None
    three = mean_interval([10.0, 11.0, 12.0])
    assert three["ci95"] == pytest.approx([11 - 4.303 / np.sqrt(3), 11 + 4.303 / np.sqrt(3)])
    assert compare((1, 2), (3, 4), lower_is_better=True) == "beats"
    assert compare((1, 2), (3, 4), lower_is_better=False) == "loses"
    assert compare((1, 3.5), (3, 4), lower_is_better=True) == "tie within noise"


def _table_rows(report: str, header_start: str) -> list[list[str]]:
    lines = report.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_reproduce_runs_the_whole_chain_and_resumes(tiny_demos, tmp_path):
    quick = PROFILES["quick"]
    profile = dataclasses.replace(
        quick,
        methods=tuple(METHODS),  # quick leaves TCC and the suite out; the chain must carry them
        suite=True,
        train=dataclasses.replace(quick.train, epochs=1, batch_size=16, frame_stride=3),
        stage=StageConfig(images=60, test_images=12, epochs=50),
        image_sizes={"resnet18": 32, "tcn": 64},
        rl=dataclasses.replace(
            quick.rl, episodes=2, max_steps=10, eval_episodes=1, demo_episodes=2
        ),
        rl_methods=None,  # every method's agent, for the claims table's RL row
        seeds=(0, 1),
        seen_cameras=("front", "top"),  # of the tiny set's front, wrist, top
    )
    out = tmp_path / "report"
    path = reproduce(profile, out, data_dir=tiny_demos, progress=False)
    report = path.read_text()
    cell = re.compile(r"^-?\d+\.\d+( %)? \[-?\d+\.\d+, -?\d+\.\d+\]$")
    alignment = _table_rows(report, "| data set | encoder | method | untrained")
    assert [(r[1], r[2]) for r in alignment] == [
        (e, m) for e in ("resnet18", "tcn") for m in ("CLFD", "TCN", "CMC", "TCC")
    ]
    assert all(cell.match(c) for r in alignment for c in r[3:]), alignment
    stage = _table_rows(report, "| encoder | method | seen | seen+unseen | unseen | seen->unseen")
    assert len(stage) == 8 + 4 and all(cell.match(c) for r in stage for c in r[2:]), stage
    # Beside the trained encoders, the baselines (#27), in both classifiers' tables.
    assert [r[1] for r in stage[8:12]] == [
        "*untrained resnet18*", "*untrained tcn*", "*raw pixels, 16x16*", "*time only (ceiling)*"
    ]  # fmt: skip
    phases = _table_rows(report, "| features | approach")
    assert len(phases) == 8 + 4 and all(r[1] != "-" for r in phases), phases
    assert "Per phase, MLP, *seen->unseen*" in report
    assert sorted(p.name for p in (out / "eval").glob("baselines-*.json")) == [
        "baselines-s0.json", "baselines-s1.json"
    ]  # fmt: skip
    baseline = json.loads((out / "eval/baselines-s0.json").read_text())["stage"]
    assert sorted(baseline) == ["pixels", "time", "untrained-resnet18", "untrained-tcn"]
    for group in (baseline["time"]["mlp"]["seen"], baseline["pixels"]["linear"]["seen->unseen"]):
        for counts in ("by_demo", "by_phase"):  # every test image counted once
            assert sum(n for _, n in group[counts].values()) == group["n"], group
            assert sum(c for c, _ in group[counts].values()) == group["correct"], group
    assert "Seen: front, top; unseen: wrist" in report
    # Invariance measured directly (#28): seen<->unseen alignment, seen->unseen per camera.
    pairs = _table_rows(report, "| encoder | method | seen<->seen | seen<->unseen | seen<->wrist")
    assert len(pairs) == 8 and all(cell.match(c) for r in pairs for c in r[2:]), pairs
    per_camera = _table_rows(report, "| features | wrist |")
    assert len(per_camera) == 8 + 4 and all(cell.match(r[1]) for r in per_camera), per_camera
    transfer = json.loads((out / "eval/clfd-tcn-s0.json").read_text())["stage"]["mlp"]
    by_camera = transfer["seen->unseen"]["by_camera"]
    assert list(by_camera) == ["wrist"]
    assert sum(n for _, n in by_camera["wrist"].values()) == transfer["seen->unseen"]["n"]
    assert sorted(transfer["seen"]["by_camera"]) == ["front", "top"]
    rl = _table_rows(report, "| agent | seeds")
    assert [r[0] for r in rl] == ["clfd", "tcn", "cmc", "tcc", "oracle"]
    assert all(r[1] == "1" and cell.match(r[2]) for r in rl), rl  # quick: RL on one seed
    assert "held-out scenes (seeds training never draws)" in report
    claims = _table_rows(report, "| claim")
    # 2 encoders x the 2 baselines with paper figures (TCC has none), 2 stage rows, RL.
    assert len(claims) == 2 * 2 + 2 + 1, claims
    verdicts = ("beats", "loses", "tie within noise", "holds", "does not hold", "undecided")
    assert all(r[-1].startswith(verdicts) for r in claims), claims
    assert claims_table(path).count("\n") == len(claims) + 1
    assert "paper's numbers" in report and "16.82" in report
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(pictures) >= 4
    for name in pictures:
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    assert "rendering adapter:" in report and "torch:" in report
    assert (out / "runs/clfd-resnet18-s0/best.pt").exists()
    # The temporal suite's section (#20), before the pictures, a row per method and encoder.
    assert report.index("## Temporal evaluation suite") < report.index("## Pictures")
    labels = [f"{m}/{e}" for e in ("resnet18", "tcn") for m in ("clfd", "tcn", "cmc", "tcc")]
    for header in ("| method | seen 10 %", "| method | seen within", "| method | tau across"):
        rows = _table_rows(report, header)
        assert [r[0] for r in rows] == labels, (header, rows)
        assert all(cell.match(c) for r in rows for c in r[1:] if c != "-"), rows
    cached = sorted(p.name for p in (out / "eval").glob("suite-*.json"))
    assert len(cached) == 16, cached  # 8 runs x 2 seeds

    # A rerun finds everything done: no training or evaluation is repeated.
    before = {p: p.stat().st_mtime for p in [*out.rglob("*.pt"), *out.glob("eval/suite-*")]}
    reproduce(profile, out, data_dir=tiny_demos, progress=False)
    assert before == {p: p.stat().st_mtime for p in [*out.rglob("*.pt"), *out.glob("eval/suite-*")]}
    assert path.read_text().count("## Temporal evaluation suite") == 1


def test_seen_cameras_the_data_set_lacks_are_refused_naming_its_cameras(tiny_demos):
    # The seen cameras fell back to the store's first three (wrist, front, top), a second
    # definition that disagreed with the profile's (#30).
    store = DemoStore(tiny_demos)
    quick = PROFILES["quick"]
    with pytest.raises(InvalidInputError, match=r"has cameras front, wrist, top.*--seen"):
        seen_cameras(quick, store, pathlib.Path(tiny_demos))
    chosen = ReproduceArgs(seen=["front", "top"]).profile_to_run()
    assert seen_cameras(chosen, store, pathlib.Path(tiny_demos)) == ["front", "top"]
    with pytest.raises(InvalidInputError, match="two or more"):
        seen_cameras(dataclasses.replace(quick, seen_cameras=("top",)), store, tiny_demos)


def test_the_invariant_profile_trains_on_random_cameras_and_measures_on_the_fixed_ones(
    tmp_path, tiny_demos
):
    """#28's winning ingredient as a profile: its data set has random cameras, its encoders
    train on them beside the seen cameras, and validation, stage classification and the
    seen<->unseen figures see only the fixed cameras, so right and wrist stay unseen."""
    invariant = PROFILES["invariant"]
    assert invariant.train_on_random_cameras and invariant.data.random_cameras == 8
    profile = dataclasses.replace(
        invariant,
        data=DataConfig(demos=4, splits=(2, 1, 1), resolution=32, random_cameras=2),
        train=dataclasses.replace(invariant.train, epochs=1, frame_stride=6),
        methods=("clfd",),
        seeds=(0, 1),
        stage=StageConfig(images=100, test_images=20, epochs=30),
        rl=dataclasses.replace(invariant.rl, episodes=0),
    )
    out = tmp_path / "invariant"
    report = reproduce(profile, out, progress=False).read_text()
    config = json.loads((out / "runs/clfd-tcn-s0/config.json").read_text())
    assert config["cameras"] == ["front", "top", "overhead", "random0", "random1"]
    assert config["eval_cameras"] == ["front", "top", "overhead"]
    row = json.loads((out / "eval/clfd-tcn-s1.json").read_text())
    assert set(row["test_alignment_error_groups"]) == {
        "seen<->seen", "seen<->unseen", "seen<->wrist", "seen<->right"
    }  # fmt: skip
    by_camera = row["stage"]["mlp"]["seen->unseen"]["by_camera"]
    assert sorted(by_camera) == ["right", "wrist"]
    assert "and 2 random ones" in report and "unseen: wrist, right (no random camera" in report
    assert _table_rows(report, "| features | wrist | right |"), report
    # The temporal suite (`--suite`) likewise counts only the fixed cameras as unseen.
    model, config = load_checkpoint(out / "runs/clfd-tcn-s0/best.pt")
    store = DemoStore(str(out / "data"))
    measured = suite.run_suite(model, config, store, seen=config.eval_cameras, seeds=(0,),
                               classifier_epochs=5)  # fmt: skip
    assert measured["unseen"] == ["wrist", "right"]
    # A data set without random cameras cannot give this profile what it trains on.
    with pytest.raises(InvalidInputError, match="has none .*--random-cameras"):
        reproduce(profile, tmp_path / "refused", data_dir=tiny_demos, progress=False)


def test_training_time_estimate_follows_the_profile():
    quick = PROFILES["quick"]
    tiny = dataclasses.replace(
        quick,
        encoders=("tcn",),
        image_sizes={"tcn": 32},
        data=dataclasses.replace(quick.data, resolution=32),
        train=dataclasses.replace(quick.train, batch_size=4),
    )
    one = estimate_training_seconds(tiny, timed_steps=1)
    assert one["device"] == "cpu" and set(one["images_per_s"]) == {"tcn"}
    rates = one["images_per_s"]["tcn"]
    assert rates["train"] > 0 and rates["inference"] > 0
    # The extrapolation itself, from the measured rates: runs x epochs x images / rate.
    epochs = tiny.train.epochs
    pairs = -(-6 * STEPS_PER_DEMO // tiny.train.frame_stride)
    val = 2 * STEPS_PER_DEMO * 3 * (epochs + 1) / rates["inference"]
    expected = sum(
        len(tiny.seeds) * (epochs * pairs * (3 if m == "tcn" else 2) / rates["train"] + val)
        for m in tiny.methods
    )
    assert one["seconds"] == pytest.approx(expected)


def test_a_training_budget_cuts_epochs_once_and_a_resume_keeps_the_cut(tmp_path):
    # Regression test for #31: make demo took 36 minutes on a CPU without fast bf16.
    from clfd.reproduce import fit_to_budget

    quick = PROFILES["quick"]
    assert quick.training_budget_s is not None and quick.train.epochs == 4
    fitted, note = fit_to_budget(quick, 2 * quick.training_budget_s, tmp_path)
    assert fitted.train.epochs == 2 and note and "from 4 to 2" in note
    assert note in fitted.notes
    # A resume trains what the first run chose, whatever the new estimate says.
    again, _ = fit_to_budget(quick, 0.1, tmp_path)
    assert again.train.epochs == 2
    # Within budget, or without one, nothing changes; never below one epoch.
    same, none = fit_to_budget(quick, 1.0, tmp_path / "fast")
    assert same == quick and none is None
    assert fit_to_budget(quick, 1e9, tmp_path / "slow")[0].train.epochs == 1
    standard = PROFILES["standard"]
    assert fit_to_budget(standard, 1e9, tmp_path / "std") == (standard, None)
