"""The command line runs end to end (`clfd demo` itself is the quick reproduction, which
test_reproduce.py runs on a tiny setting)."""

import json
import subprocess
import sys


def _clfd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clfd.cli", *args], capture_output=True, text=True, check=False
    )


def test_info_check_and_help(tiny_demos):
    info = _clfd("info")
    assert info.returncode == 0 and "metric kernels:" in info.stdout
    check = _clfd("gen-demos", "--out", tiny_demos, "--check")
    assert check.returncode == 0 and "0 problem(s)" in check.stdout
    help_text = _clfd("reproduce", "--help").stdout
    assert "quick" in help_text and "paper" in help_text and "--data" in help_text


def test_train_from_a_config_file_with_command_line_overrides(tiny_demos, tmp_path):
    config = tmp_path / "run.toml"
    config.write_text(f'data = "{tiny_demos}"\ncameras = ["front", "top"]\nepochs = 5\n')
    out = tmp_path / "run"
    result = _clfd("train", "--config", str(config), "--epochs", "1", "--batch-size", "16",
                   "--frame-stride", "3", "--out", str(out), "--no-progress")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "best val alignment error" in result.stdout
    saved = json.loads((out / "config.json").read_text())
    assert (
        saved["epochs"] == 1
        and saved["batch_size"] == 16
        and saved["cameras"]
        == [
            "front",
            "top",
        ]
    )
    bad = _clfd("train", "--data", tiny_demos, "--method", "simclr", "--no-progress")
    assert bad.returncode != 0 and "method must be one of clfd, tcn, cmc" in bad.stderr
