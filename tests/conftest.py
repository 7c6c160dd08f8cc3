"""Helpers for tests that run real services as separate processes on loopback."""

import os
import subprocess
import sys
from contextlib import contextmanager

import pytest

from services import processes
from services.lifecycle import PARENT_ENV
from services.processes import ROOT, free_port, port_open, wait_for, zenoh_client  # noqa: F401

# every service a test starts itself (subprocess.run or Popen of services.cli) gets SIGTERM when
# this pytest process dies, even by SIGKILL (lifecycle.die_with_parent): a suite stopped part-way
# leaves no service running
os.environ[PARENT_ENV] = str(os.getpid())


def pytest_collection_modifyitems(items):
    """The compose stack's tests last (.ci/run builds their image while the others run)."""
    items.sort(key=lambda item: "compose" in item.path.parent.name)


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


@contextmanager
def service(*argv, log_path=None):
    """Run ``acch-servo ARGV`` as a separate process; SIGTERM it (then kill) at the end."""
    with processes.running(list(argv), log_path) as proc:
        yield proc


@contextmanager
def router(endpoint, tmp_path):
    with processes.router(endpoint, tmp_path / "router.log") as proc:
        yield proc


@pytest.fixture(scope="session")
def short_run(tmp_path_factory):
    """One short real training run (2 actors, 8 episodes, then the evaluation that ends every
    train, here over every tenth roll), shared by the tests that read it."""
    from services.processes import free_port
    out = tmp_path_factory.mktemp("train") / "run"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "train", "--actors", "2", "--episodes", "8", "--eval-rolls", "0:360:10",
                           "--out", str(out), "-l", f"tcp/127.0.0.1:{free_port()}", "--run-id", "t-train"],
                          cwd=ROOT, capture_output=True, text=True, timeout=1200)   # a loaded machine: 5x
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "checkpoint" in proc.stdout
    assert "eval: 36 rolls, mean grasp error" in proc.stdout and (out / "eval" / "eval.json").is_file()
    return out
