"""Evaluation and the one-command reproduction, end to end on a tiny setting."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from clfd import data
from clfd.evaluate import StageSet
from clfd.reproduce import PROFILES, reproduce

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
    profile = dataclasses.replace(
        PROFILES["quick"],
        epochs=1,
        batch_size=16,
        frame_stride=3,
        stage_images=60,
        stage_test_images=12,
        stage_epochs=50,
        image_sizes={"resnet18": 32, "tcn": 64},
        rl_episodes=2,
        rl_max_steps=10,
        rl_eval_episodes=1,
    )
    out = tmp_path / "report"
    path = reproduce(profile, out, data_dir=tiny_demos, progress=False)
    report = path.read_text()
    number = re.compile(r"^-?\d+\.\d+ ± \d+\.\d+$")
    alignment = _table_rows(report, "| data set | encoder | untrained")
    assert [r[1] for r in alignment] == ["resnet18", "tcn"]
    assert all(number.match(c) for r in alignment for c in r[2:]), alignment
    stage = _table_rows(report, "| encoder | method | MLP seen")
    assert len(stage) == 6 and all(number.match(c) for r in stage for c in r[2:]), stage
    assert "Seen: front, top; unseen: wrist" in report
    rl = _table_rows(report, "| agent | success")
    assert [r[0] for r in rl] == ["clfd", "tcn", "cmc", "oracle"]
    assert all(re.match(r"^-?\d+(\.\d+)?( %)?$", c) for r in rl for c in r[1:]), rl
    assert "paper's numbers" in report and "16.82" in report
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(pictures) >= 4
    for name in pictures:
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    assert "rendering adapter:" in report and "torch:" in report
    assert (out / "runs/clfd-resnet18-s0/best.pt").exists()

    # A rerun finds everything done: no training or evaluation is repeated.
    before = {p: p.stat().st_mtime for p in out.rglob("*.pt")}
    reproduce(profile, out, data_dir=tiny_demos, progress=False)
    assert before == {p: p.stat().st_mtime for p in out.rglob("*.pt")}
