"""The command line runs end to end."""

import subprocess
import sys


def test_demo_generates_demos_and_prints_alignment_errors(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "clfd.cli", "demo", "--out", str(tmp_path / "demo")],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "6 demos (6 new)" in out, out
    errors = [
        float(line.split(":")[1].split()[0])
        for line in out.splitlines()
        if line.startswith("  view noise")
    ]
    assert len(errors) == 4
    assert errors[0] == 0.0 and errors[-1] > errors[1]
