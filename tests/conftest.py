"""Helpers for tests that run real services as separate processes on loopback."""

from contextlib import contextmanager

import pytest

from services import processes
from services.processes import ROOT, free_port, port_open, wait_for, zenoh_client  # noqa: F401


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
