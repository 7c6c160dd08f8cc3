"""bench/repeatability.py's bookkeeping: a run that fails is reported with why, the others go
on, and the summary counts both (the full benchmark trains five times: not in CI)."""

import subprocess
import sys

from conftest import ROOT


def test_failed_runs_are_reported_and_counted(tmp_path):
    proc = subprocess.run([sys.executable, "bench/repeatability.py", "--runs", "2", "--out", str(tmp_path / "r"),
                           "--train-arg=--steps=0"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("seed 0: FAILED: train exited with code 2") and "--steps must be >= 1" in lines[0]
    assert lines[1].startswith("seed 1: FAILED")
    assert "0/2 runs met every target, 2 failed (seeds 0, 1)" in lines[-1]
    assert (tmp_path / "r" / "repeatability.json").is_file() and (tmp_path / "r" / "repeatability.md").is_file()


def test_bad_flags_are_one_sentence(tmp_path):
    for argv, message in ((["--runs", "0"], "--runs must lie in 1..100"), (["--workers", "0"], "--workers")):
        proc = subprocess.run([sys.executable, "bench/repeatability.py", *argv, "--out", str(tmp_path / "r")],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
