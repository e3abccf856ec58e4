"""`python -m clfd.bench.rl`: the agents' table, curves and plots, serial or in parallel."""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil

import pytest
from clfd.bench import rl as bench_rl

TINY = [
    "--agents", "oracle", "--stages", "pick", "--settings", "demos", "--seeds", "2",
    "--episodes", "2", "--demo-episodes", "2", "--eval-episodes", "2", "--curve-every", "1",
    "--curve-scenes", "2",
]  # fmt: skip


def _rows(out: pathlib.Path) -> dict:
    return json.loads((out / "results.json").read_text())["stages"]["pick"]


def test_agents_trained_in_parallel_processes_give_the_serial_runs_results(
    small_demos: str, tmp_path: pathlib.Path
) -> None:
    """`--jobs 2` trains the seeds in two spawned processes at once: each run's held-out
    result, curve and episode log are those of the same run trained one after another
    (`--jobs 1`), and the table pools them the same way."""
    parallel, serial = tmp_path / "parallel", tmp_path / "serial"
    bench_rl.main(["--data", small_demos, "--out", str(parallel), "--jobs", "2", *TINY])
    bench_rl.main(["--data", small_demos, "--out", str(serial), *TINY])
    for seed in (0, 1):
        run = f"pick/demos/oracle-s{seed}"
        one, other = (json.loads((o / run / "result.json").read_text()) for o in (parallel, serial))
        assert one["heldout_curve"] == other["heldout_curve"], seed
        assert one["eval_success_rate"] == other["eval_success_rate"], seed
        assert (parallel / run / "episodes.csv").read_text() == (
            serial / run / "episodes.csv"
        ).read_text()
    row = _rows(parallel)["demos/oracle"]
    assert row["eval_episodes"] == 4 and len(row["per_seed"]) == 2
    timed = {"env_steps_per_s"}
    assert {k: v for k, v in row.items() if k not in timed} == {
        k: v for k, v in _rows(serial)["demos/oracle"].items() if k not in timed
    }
    assert (parallel / "success-pick.png").stat().st_size > 0


def test_a_stage_run_on_its_own_adds_to_the_other_stages_table(
    small_demos: str, tmp_path: pathlib.Path
) -> None:
    """`--stages pick`, then `--stages place` into the same --out: one results.json with both
    tables (the second used to overwrite the first); other settings replace it, saying so."""
    one_seed = [*TINY, "--seeds", "1"]
    bench_rl.main(["--data", small_demos, "--out", str(tmp_path), *one_seed])
    pick = _rows(tmp_path)
    place = [*one_seed, "--stages", "place"]
    bench_rl.main(["--data", small_demos, "--out", str(tmp_path), *place])
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results["stages"]) == {"pick", "place"} and results["stages"]["pick"] == pick
    assert results["args"]["stages"] == "pick,place"
    shutil.rmtree(tmp_path / "place")  # its runs would refuse the other noise
    bench_rl.main(["--data", small_demos, "--out", str(tmp_path), *place, "--action-noise", "0.1"])
    assert set(json.loads((tmp_path / "results.json").read_text())["stages"]) == {"place"}


def test_bench_refuses_no_jobs(small_demos: str, tmp_path: pathlib.Path) -> None:
    with pytest.raises(SystemExit):
        bench_rl.main(["--data", small_demos, "--out", str(tmp_path), "--jobs", "0", *TINY])


def test_select_writes_its_own_table_with_the_selected_policies_beside_the_final_ones(
    small_demos: str, tmp_path: pathlib.Path
) -> None:
    """`--select` is another protocol (the curve on validation scenes): its runs and table
    keep apart from the plain bench's, and each row carries the selected policies' figures."""
    bench_rl.main(
        ["--data", small_demos, "--out", str(tmp_path), *TINY, "--seeds", "1", "--select"]
    )
    assert not (tmp_path / "results.json").exists()
    row = json.loads((tmp_path / "results-select.json").read_text())["stages"]["pick"][
        "demos/oracle"
    ]
    run = json.loads((tmp_path / "pick/demos/oracle-select-s0/result.json").read_text())
    assert row["selected_per_seed"] == [run["selected"]["eval_success_rate"]]
    assert row["selected_episode"] == [run["selected"]["episode"]]
    assert 0 <= row["selected_interval"][0] <= row["selected_eval_success"]
    assert (tmp_path / "pick/demos/oracle-select-s0/policy-selected.pt").exists()


def test_a_stage_run_on_its_own_keeps_the_other_stages_mean_goal_contrast(
    tmp_path: pathlib.Path,
) -> None:
    """XIRL's goal contrast is per stage: `--stages place` after `--stages pick` keeps pick's."""
    path = tmp_path / "results.json"
    args = {"stages": "pick", "agents": "clfd", "goal_embedding": "mean"}
    earlier = {"args": args, "box_probe_r2": {}, "stages": {"pick": {}},
               "mean_goal_contrast": {"clfd": {"pick": 0.5}}}  # fmt: skip
    path.write_text(json.dumps(earlier))
    results = {"args": {**args, "stages": "place"}, "box_probe_r2": {}, "stages": {"place": {}},
               "mean_goal_contrast": {"clfd": {"place": 0.9}}}  # fmt: skip
    bench_rl._keep_other_stages(path, results)
    assert results["mean_goal_contrast"] == {"clfd": {"pick": 0.5, "place": 0.9}}
    assert results["args"]["stages"] == "pick,place"


def test_sac_runs_and_says_they_have_no_cloning_loss(
    small_demos: str, tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The demos setting's cloning loss is DDPG's: SAC's runs had none while the table's header
    said "cloning 1.0"."""
    bench_rl.main(
        ["--data", small_demos, "--out", str(tmp_path), *TINY, "--seeds", "1", "--algorithm", "sac"]
    )
    run = json.loads((tmp_path / "pick/demos/oracle-sac-s0/result.json").read_text())
    assert run["algorithm"] == "sac" and run["demo_cloning"] == 0.0
    assert "no cloning loss" in capsys.readouterr().out


def test_the_plots_title_names_the_form_of_the_embedding_reward() -> None:
    """The state-xirl plots of sessions 19-21 could not say which reward their runs had: the
    title names the paper's form, XIRL's, and any mix of the two options."""

    def form(goal: str, distance: str) -> str:
        args = argparse.Namespace(goal_embedding=goal, distance=distance)
        return bench_rl.embedding_reward(args)

    assert form("demo", "raw") == "the paper's embedding reward"
    assert form("mean", "normalised") == "XIRL's embedding reward"
    assert form("demo", "normalised") == "embedding reward: demo goal, normalised distance"
    assert form("mean", "raw") == "embedding reward: mean goal, raw distance"
