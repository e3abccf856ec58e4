"""Run directories a user can trust (#32): nothing read back from one runs code, and one
process writes it at a time."""

from __future__ import annotations

import contextlib
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from clfd import DataError, cli, rundir
from clfd.config import TrainConfig
from clfd.reproduce import PROFILES, fit_to_budget
from clfd.rl import RLConfig, load_agent, train_agent
from clfd.train import train


class RunsACommand:
    """Unpickles to a call of os.system: what a crafted file can hide."""

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def craft(path: pathlib.Path, marker: pathlib.Path) -> None:
    """Replaces ``path`` by a file of its kind whose loading would create ``marker``."""
    path.unlink(missing_ok=True)
    if path.suffix == ".pt":
        torch.save({"policy": RunsACommand(marker), "encoder": RunsACommand(marker)}, path)
    elif path.suffix == ".npz":
        np.savez(path, actions=np.array([RunsACommand(marker)], dtype=object))
    else:  # JSON and CSV files: a raw pickle in their place
        import pickle

        path.write_bytes(pickle.dumps(RunsACommand(marker)))


def one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"clfd {command}: error: "), err
    assert "Traceback" not in err[0]
    return err[0]


# ----------------------------------------------------------------------------------------------
# One writer per directory


def _hold_in_another_process(directory: pathlib.Path) -> subprocess.Popen:
    code = (
        "import sys, time; from clfd import rundir\n"
        "with rundir.exclusive(sys.argv[1], 'test holder'):\n"
        "    print('held', flush=True); time.sleep(600)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(directory)], stdout=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.readline().strip() == b"held"
    return proc


def test_a_second_writer_is_refused_naming_the_holder_and_a_killed_one_blocks_no_one(tmp_path):
    run = tmp_path / "run"
    holder = _hold_in_another_process(run)
    try:
        with pytest.raises(
            DataError, match=rf"being written by another process \(pid {holder.pid}"
        ):
            with rundir.exclusive(run, "second"):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with rundir.exclusive(run, "after the kill") as held:  # the kernel released the lock
        with rundir.exclusive(run, "the same process again"):  # re-entrant
            pass
        assert (held / rundir.LOCK_NAME).read_text().startswith(f"pid {os.getpid()}, after")
    assert (run / rundir.LOCK_NAME).exists()  # the directory already existed: it stays


def test_a_refused_command_leaves_no_directory_and_a_planted_lock_link_is_not_followed(tmp_path):
    with pytest.raises(ValueError, match="refused"):
        with rundir.exclusive(tmp_path / "new", "refused"):
            raise ValueError("refused")
    assert not (tmp_path / "new").exists()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (tmp_path / "planted").mkdir()
    (tmp_path / "planted" / rundir.LOCK_NAME).symlink_to(victim)
    with pytest.raises(DataError, match="symbolic link"):
        with rundir.exclusive(tmp_path / "planted", "x"):
            pass
    assert victim.read_text() == "keep me"


@contextlib.contextmanager
def _running(cmd: list[str], lock: pathlib.Path):
    """Starts ``cmd`` and waits until it holds ``lock``'s directory; kills it after."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        for _ in range(1200):
            if lock.exists() and lock.read_text().startswith(f"pid {proc.pid}"):
                break
            if proc.poll() is not None:
                pytest.fail(proc.stderr.read().decode())
            time.sleep(0.1)
        else:
            pytest.fail("the first command never took its lock")
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_two_trainings_on_one_run_directory(tiny_demos, tmp_path, capsys):
    # Both trained to the end, duplicating the work.
    out = tmp_path / "run"
    args = ["--data", tiny_demos, "--out", str(out), "--cameras", "front,top"]
    args += ["--batch-size", "16", "--epochs", "50", "--no-progress"]
    first = [sys.executable, "-m", "clfd.train", *args]
    with _running(first, out / rundir.LOCK_NAME) as proc:
        assert cli.main(["train", *args]) == 2
        line = one_error_line(capsys, "train")
        assert f"pid {proc.pid}, clfd train" in line, line


def test_two_reproductions_into_one_directory(tmp_path, capsys):
    # One died renaming best.pt.partial the other had renamed; the others trained the same runs.
    out = tmp_path / "report"
    first = [sys.executable, "-m", "clfd.cli", "reproduce", "--profile", "quick", "--out", str(out)]
    with _running(first, out / rundir.LOCK_NAME) as proc:
        assert cli.main(["reproduce", "--profile", "quick", "--out", str(out)]) == 2
        line = one_error_line(capsys, "reproduce")
        assert f"pid {proc.pid}, clfd reproduce" in line, line


# ----------------------------------------------------------------------------------------------
# clfd rl: checkpoints are tensors, and every file it reads back is refused if crafted

RL = dict(
    goal="box", episodes=2, max_steps=8, learning_starts=4, batch_size=8, checkpoint_every=1,
    eval_episodes=1, demo_episodes=2, demo_cloning=0.1, progress=False, tensorboard=False,
)  # fmt: skip


@pytest.fixture(scope="module")
def killed_rl_run(small_demos, tmp_path_factory) -> pathlib.Path:
    """A run killed during its evaluation, after its last checkpoint."""
    import clfd.rl

    out = tmp_path_factory.mktemp("rl") / "run"
    config = RLConfig(data=small_demos, out=str(out), **RL)
    original = clfd.rl.evaluate_policy

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    clfd.rl.evaluate_policy = killed
    try:
        with pytest.raises(KeyboardInterrupt):
            train_agent(config)
    finally:
        clfd.rl.evaluate_policy = original
    assert {"config.json", "episodes.csv", "checkpoint.pt", "demos.npz"} <= {
        p.name for p in out.iterdir()
    }
    return out


def _rl_args(small_demos, out: pathlib.Path) -> list[str]:
    return ["rl", "--data", small_demos, "--out", str(out), "--goal", "box", "--episodes", "2",
            "--max-steps", "8", "--learning-starts", "4", "--batch-size", "8",
            "--checkpoint-every", "1", "--eval-episodes", "1", "--demo-episodes", "2",
            "--demo-cloning", "0.1", "--no-progress", "--no-tensorboard"]  # fmt: skip


def test_an_rl_checkpoint_restores_networks_optimisers_and_replay_buffer(
    small_demos, killed_rl_run, tmp_path
):
    from clfd.rl import _agent_state, _build_model, _restore_agent, make_env

    saved = rundir.load_tensors(killed_rl_run / "checkpoint.pt")
    config = RLConfig(data=small_demos, out=str(killed_rl_run), **RL)
    env = make_env(config)
    rows = saved["replay"]["rewards"].shape[0]
    model = _build_model(config, env, env.max_steps, rows)
    _restore_agent(model, saved, killed_rl_run / "checkpoint.pt")

    def same(a, b, where="") -> None:
        if isinstance(a, dict):
            assert set(a) == set(b), where
            for k in a:
                same(a[k], b[k], f"{where}/{k}")
        elif isinstance(a, torch.Tensor):
            assert torch.equal(a, b), where
        else:
            assert a == b, where

    same({k: v for k, v in saved.items() if k not in ("episodes", "curve")}, _agent_state(model))
    assert saved["num_timesteps"] >= 16 and int(saved["replay"]["pos"]) > 0
    # The resumed run finishes from it: two more episodes, the first two rows kept.
    run = tmp_path / "resumed"
    shutil.copytree(killed_rl_run, run)
    before = (run / "episodes.csv").read_text().splitlines()
    result = train_agent(RLConfig(data=small_demos, out=str(run), **{**RL, "episodes": 4}))
    after = (run / "episodes.csv").read_text().splitlines()
    assert result["episodes"] == 4 and after[:3] == before[:3] and len(after) == 5
    # episodes.csv is a view of the checkpoint's rows: a kill between the two loses none.
    assert len(saved["episodes"]) == 2 and saved["episodes"][1]["episode"] == 1
    assert not (run / "checkpoint.pt").exists() and (run / "policy.pt").exists()
    agent = load_agent(run)  # the finished policy, rebuilt from tensors and config.json
    weights = rundir.load_tensors(run / "policy.pt")["policy"]
    assert all(torch.equal(v, agent.policy.state_dict()[k]) for k, v in weights.items())


@pytest.mark.parametrize("name", ["config.json", "checkpoint.pt", "demos.npz", "result.json"])
def test_a_crafted_rl_file_is_refused_in_one_line_without_running(
    small_demos, killed_rl_run, tmp_path, capsys, name
):
    # checkpoint.zip and replay.pkl were SB3's pickles: a crafted one ran its command on resume.
    run = tmp_path / "run"
    shutil.copytree(killed_rl_run, run)
    marker = tmp_path / "ran"
    craft(run / name, marker)
    assert cli.main(_rl_args(small_demos, run)) == 2
    line = one_error_line(capsys, "rl")
    assert name in line, line
    assert not marker.exists()


def test_a_crafted_policy_and_an_old_pickled_checkpoint_are_refused(
    small_demos, killed_rl_run, tmp_path, capsys
):
    run = tmp_path / "run"
    shutil.copytree(killed_rl_run, run)
    marker = tmp_path / "ran"
    craft(run / "policy.pt", marker)
    with pytest.raises(DataError, match="policy.pt holds objects other than tensors"):
        load_agent(run)
    (run / "replay.pkl").write_bytes(b"anything")  # a run of a clfd before #32
    assert cli.main(_rl_args(small_demos, run)) == 2
    assert "replay.pkl, an older clfd's checkpoint" in one_error_line(capsys, "rl")
    assert not marker.exists()


# ----------------------------------------------------------------------------------------------
# clfd train and clfd reproduce read back only plain data


@pytest.fixture(scope="module")
def trained_run(tiny_demos, tmp_path_factory) -> tuple[pathlib.Path, TrainConfig]:
    out = tmp_path_factory.mktemp("train") / "run"
    config = TrainConfig(
        data=tiny_demos, out=str(out), cameras=["front", "top"], batch_size=16, epochs=1,
        frame_stride=2, progress=False, tensorboard=False,
    )  # fmt: skip
    train(config)
    return out, config


@pytest.mark.parametrize("name", ["config.json", "metrics.jsonl", "last.pt"])
def test_a_crafted_training_file_is_refused_in_one_line_without_running(
    tiny_demos, trained_run, tmp_path, capsys, name
):
    source, _ = trained_run
    run = tmp_path / "run"
    shutil.copytree(source, run)
    marker = tmp_path / "ran"
    craft(run / name, marker)
    args = ["train", "--data", tiny_demos, "--out", str(run), "--cameras", "front,top"]
    args += ["--batch-size", "16", "--epochs", "2", "--frame-stride", "2", "--no-progress"]
    args += ["--no-tensorboard"]
    assert cli.main(args) == 2
    line = one_error_line(capsys, "train")
    assert name in line, line
    assert not marker.exists()


def test_reproduces_files_crafted_or_cut_are_refused_or_recomputed_without_running(
    trained_run, tmp_path
):
    from clfd.reproduce.report import read_jsonl

    marker = tmp_path / "ran"
    budget = tmp_path / "budget.json"
    craft(budget, marker)
    with pytest.raises(DataError, match="budget.json is not (JSON|UTF-8 text)"):
        fit_to_budget(PROFILES["quick"], 100.0, tmp_path)
    budget.write_text('{"epochs": "all", "estimate_s": 1, "budget_s": 1}')
    with pytest.raises(DataError, match="budget.json is not the budget"):
        fit_to_budget(PROFILES["quick"], 100.0, tmp_path)
    metrics = tmp_path / "metrics.jsonl"
    craft(metrics, marker)
    with pytest.raises(
        DataError, match="metrics.jsonl (has a line that is not a clfd log row|is not UTF-8 text)"
    ):
        read_jsonl(metrics)
    metrics.write_text('{"epoch": 0}\n[1, 2]\n')
    with pytest.raises(DataError, match="metrics.jsonl has a line that is not a clfd log row"):
        read_jsonl(metrics)
    cache = tmp_path / "eval.json"
    craft(cache, marker)  # a cache clfd cannot read is derived data: recomputed, not refused
    assert rundir.read_cache(cache, 3) is None
    cache.write_text('{"format": 3, "x": 1')  # cut by a kill
    assert rundir.read_cache(cache, 3) is None
    rundir.write_json(cache, {"format": 3, "x": 1})
    assert rundir.read_cache(cache, 3) == {"format": 3, "x": 1}
    assert not marker.exists()
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    with pytest.raises(DataError, match="not a regular file"):
        rundir.read_json(fifo)  # opened, it would hang


def test_links_planted_in_a_run_directory_are_never_written_through(
    small_demos, tiny_demos, tmp_path
):
    # Every temporary and final file was opened with open(..., "w"): a link named like one of
    # them in a directory someone sent you made the run overwrite the file it points to.
    def plant(run: pathlib.Path, names: list[str]) -> list[pathlib.Path]:
        run.mkdir()
        victims = []
        for name in names:
            victim = tmp_path / f"victim-{run.name}-{name}"
            victim.write_text("keep me")
            (run / name).symlink_to(victim)
            victims.append(victim)
        return victims

    victims = plant(tmp_path / "train", ["config.json.partial", "last.pt.partial",
                                        "best.pt.partial", "metrics.jsonl"])  # fmt: skip
    train(TrainConfig(data=tiny_demos, out=str(tmp_path / "train"), cameras=["front", "top"],
                      batch_size=16, epochs=1, frame_stride=2, progress=False,
                      tensorboard=False))  # fmt: skip
    victims += plant(tmp_path / "rl", ["episodes.csv.partial", "checkpoint.pt.partial",
                                      "demos.partial.npz", "policy.pt.partial"])  # fmt: skip
    train_agent(RLConfig(data=small_demos, out=str(tmp_path / "rl"), **RL))
    assert all(v.read_text() == "keep me" for v in victims)
    assert (tmp_path / "train/best.pt").is_file() and (tmp_path / "rl/policy.pt").is_file()
