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


def test_each_run_is_held_to_its_tasks_targets():
    """The precise default's runs are held to the precise targets (the paper task's would pass a
    roll 3 deg off, or a pose 2 cm off), under the lights to the precise conditions'."""
    sys.path.insert(0, str(ROOT / "bench"))
    from repeatability import verdicts

    floor = {"mean_error_deg": 0.6, "p95_error_deg": 1.4, "max_error_deg": 2.4, "p95_position_mm": 7.0,
             "max_position_mm": 10.0, "converged": {"1deg_10mm": 0.84}}
    good = {"task": "precise", "mean_error_deg": 0.4, "p95_error_deg": 0.9, "max_error_deg": 1.4, "reached_top_rate": 1.0,
            "p95_position_mm": 4.6, "max_position_mm": 7.0, "converged": {"1deg_10mm": 0.98}, "floor": floor}
    assert verdicts({"360 rolls": good, "held-out": good, "light warm": good}) == []
    off = {**good, "max_error_deg": 3.0, "max_position_mm": 20.0}
    assert verdicts({"360 rolls": off}) == ["360 rolls max 3.00 > 2.88 deg", "360 rolls position max 20.00 > 13.00 mm"]
    assert verdicts({"light cool": {**good, "mean_error_deg": 0.9, "p95_position_mm": 11.0}}) == [
        "light cool mean 0.90 > 0.8 deg", "light cool position p95 11.00 > 10.50 mm"]
    paper = {"task": "paper", "mean_error_deg": 1.6, "p95_error_deg": 3.7, "max_error_deg": 6.3, "reached_top_rate": 1.0}
    assert verdicts({"360 rolls": paper, "light 0.35x": {**paper, "mean_error_deg": 2.4}}) == []
