"""The viewpoint-invariance study (#28): every setting trains on the cameras it names, the
unseen cameras never choose a checkpoint, and the report measures transfer per unseen camera."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from clfd.bench import invariance
from PIL import Image


def test_the_study_trains_each_setting_on_its_cameras_and_reports_transfer(tmp_path):
    out = tmp_path / "invariance"
    argv = ["--out", str(out), "--demos", "6", "--random-cameras", "2",
            "--settings", "paper,both", "--methods", "clfd,tcn", "--seeds", "2",
            "--epochs", "1", "--stage-images", "120", "--stage-test-images", "40",
            "--stage-epochs", "30"]  # fmt: skip
    results = invariance.main(argv)
    paper = json.loads((out / "runs/paper-clfd-s0/config.json").read_text())
    both = json.loads((out / "runs/both-tcn-s1/config.json").read_text())
    assert paper["cameras"] == ["front", "top", "overhead"] and not paper["augment"]
    assert both["cameras"] == ["front", "top", "overhead", "random0", "random1"]
    assert both["augment"] and both["seed"] == 1
    assert paper["eval_cameras"] == both["eval_cameras"] == ["front", "top", "overhead"]

    row = json.loads((out / "eval/both-clfd-s0.json").read_text())
    assert set(row["alignment"]) == {"seen<->seen", "seen<->unseen", "seen<->right", "seen<->wrist"}
    transfer = row["stage"]["seen->unseen"]
    assert sorted(transfer["by_camera"]) == ["right", "wrist"]
    assert sum(n for c in transfer["by_camera"].values() for _, n in c.values()) == transfer["n"]

    report = (out / "report.md").read_text()
    cell = re.compile(r"^\d+\.\d \[\d+\.\d, \d+\.\d\]$")
    first = re.compile(r"\| (paper|both) \| (CLFD|TCN) \|")
    rows = [line.split(" | ") for line in report.splitlines() if first.match(line)]
    assert [(r[0], r[1]) for r in rows] == [
        ("| paper", "CLFD"), ("| paper", "TCN"), ("| both", "CLFD"), ("| both", "TCN")
    ]  # fmt: skip
    assert all(cell.match(c.strip(" |")) for r in rows for c in r[2:]), rows
    # One test demo: an interval with no spread, so no verdict on an accuracy.
    assert "| CLFD | both vs paper | no verdict (1 test demos) |" in report
    assert set(results["summaries"]["both"]["clfd"]) >= {"within", "right", "wrist", "ratio"}
    picture = np.asarray(Image.open(out / "invariance.png").convert("L"))
    assert picture.std() > 10, "the plot is blank"

    # A rerun trains and evaluates nothing again.
    before = {p: p.stat().st_mtime for p in [*out.rglob("best.pt"), *out.glob("eval/*.json")]}
    invariance.main(argv)
    after = {p: p.stat().st_mtime for p in [*out.rglob("best.pt"), *out.glob("eval/*.json")]}
    assert before == after and len(before) == 16

    # A study elsewhere reuses these evaluated runs instead of training them (--reuse), after
    # checking budget and data set; the only difference is where the rows came from.
    again = tmp_path / "again"
    reuse = ["--out", str(again), "--data", str(out / "data"), "--reuse", str(out / "results.json")]
    reused = invariance.main(argv[2:] + reuse)
    assert not (again / "runs").exists() and not (again / "eval").exists()
    assert reused["summaries"] == results["summaries"]
    assert "8 of the runs were evaluated earlier and reused" in (again / "report.md").read_text()
    with pytest.raises(SystemExit, match="other settings .*epochs 1 here 2"):
        invariance.main(argv[2:] + reuse + ["--epochs", "2"])
    # Rows tested on other stage rows than this data set draws: another data set.
    prior = json.loads((out / "results.json").read_text())
    by_demo = prior["runs"]["both"]["tcn"][1]["stage"]["seen+unseen"]["by_demo"]
    by_demo[next(iter(by_demo))][1] += 1
    (tmp_path / "other.json").write_text(json.dumps(prior))
    with pytest.raises(SystemExit, match="both-tcn-s1 was tested on other stage rows"):
        invariance.main([*argv[2:], *reuse[:-1], str(tmp_path / "other.json")])
