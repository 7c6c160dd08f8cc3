"""compose.yaml: checked as a file everywhere, and run for real where a Docker engine answers.

The stack test builds the image (on ``$BASE_IMAGE``, default the local Debian base that
``docker/base-image.sh`` makes, since no registry is reachable here), starts router, learner,
monitor and two ``sim_actor`` replicas for a short training, and checks the checkpoint, that
the monitor saw episodes from both replicas, and that ``down`` leaves no container behind.
Without an engine it is skipped, unless ``ACCH_REQUIRE_DOCKER=1`` (``.ci/run`` sets it).
"""

import json
import os
import re
import shutil
import subprocess
import time
import uuid

import pytest
import yaml

from services.learner import checkpoint
from services.processes import ROOT, free_port

COMPOSE_FILE = ROOT / "compose.yaml"
SERVICES = {"router", "learner", "sim_actor", "monitor"}


def compose_command() -> list[str] | None:
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def engine_answers() -> bool:
    return bool(shutil.which("docker")) and subprocess.run(["docker", "info"], capture_output=True,
                                                           timeout=30).returncode == 0


def test_compose_file_is_well_formed():
    text = COMPOSE_FILE.read_text()
    spec = yaml.safe_load(text)
    assert "version" not in spec, "the Compose Specification has no version key"
    assert set(spec["services"]) == SERVICES
    for name, service in spec["services"].items():
        assert service["network_mode"] == "host", name
        assert service["image"] and service["build"]["network"] == "host", name
        assert any(v.endswith(":/runs") for v in service["volumes"]), name
        assert "container_name" not in service, f"{name}: a fixed name would stop --scale"
    # every setting has its default in the one x-settings block, and services use no others
    settings = spec["x-settings"]
    for key, value in settings.items():
        assert re.fullmatch(rf"\$\{{{key}:-[^}}]*\}}", value) or not value.startswith("$"), (key, value)
    used = set(re.findall(r"\$\$\{?(ACCH_[A-Z_]+)", text))
    assert used <= set(settings), used - set(settings)
    assert "--actor-index auto" in spec["services"]["sim_actor"]["command"][0]


@pytest.mark.skipif(compose_command() is None, reason="neither docker compose nor docker-compose is installed")
def test_compose_config_accepts_the_file(tmp_path):
    proc = subprocess.run([*compose_command(), "-f", str(COMPOSE_FILE), "config", "-q"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


@pytest.fixture(scope="module")
def docker_ready():
    if not engine_answers() or compose_command() is None:
        if os.environ.get("ACCH_REQUIRE_DOCKER") == "1":
            pytest.fail("ACCH_REQUIRE_DOCKER=1 but no Docker engine and compose answer")
        pytest.skip("no Docker engine answers (docker info); .ci/run starts one")
    base = os.environ.get("BASE_IMAGE", "acch-servo-base:bookworm")
    if subprocess.run(["docker", "image", "inspect", base], capture_output=True).returncode != 0:
        subprocess.run(["bash", str(ROOT / "docker" / "base-image.sh"), base], check=True, timeout=900)
    return base


@pytest.mark.timeout(900)
def test_compose_stack_trains_and_leaves_nothing_behind(docker_ready, tmp_path):
    compose = compose_command()
    project = f"acchtest{uuid.uuid4().hex[:6]}"
    port = free_port()
    runs = tmp_path / "runs"
    runs.mkdir()
    env = {**os.environ, "BASE_IMAGE": docker_ready, "ACCH_IMAGE": "acch-servo:test",
           "ACCH_RUNS": str(runs), "ACCH_RUN_ID": "ctest", "ACCH_ACTOR_EPISODES": "15",
           "ACCH_CHECKPOINT_EVERY": "5", "ACCH_ROUTER": f"tcp/127.0.0.1:{port}",
           "ACCH_ROUTER_LISTEN": f"tcp/127.0.0.1:{port}"}
    run = lambda *argv, **kw: subprocess.run([*compose, "-p", project, "-f", str(COMPOSE_FILE), *argv],  # noqa: E731
                                             cwd=ROOT, env=env, capture_output=True, text=True, **kw)
    build = run("build", timeout=900)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    out = runs / "ctest"
    try:
        up = run("up", "-d", "--scale", "sim_actor=2", timeout=300)
        assert up.returncode == 0, up.stderr
        status = None
        deadline = time.time() + 300
        while time.time() < deadline:
            lines = (out / "status.jsonl").read_text().splitlines() if (out / "status.jsonl").is_file() else []
            status = json.loads(lines[-1]) if lines else None
            if status and status["episodes"] >= 30:
                break
            time.sleep(2)
        logs = run("logs", "--no-color", timeout=120).stdout
        assert status is not None and status["episodes"] >= 30, logs[-4000:]
        # the monitor saw episodes from every replica, and the replicas split the rolls
        per_actor = status["per_actor"]
        assert len(per_actor) == 2 and all(a["episodes"] == 15 for a in per_actor.values()), per_actor
        assert logs.count("now actor") >= 2 and "of 2, 180 object rolls" in logs
        # secured: the run's secrets made once, every service logged in and signing with them
        assert (out / "secrets" / "trust.json").is_file() and "no --secrets" not in logs, logs[-4000:]
        assert not status["rejected"], status["rejected"]
    finally:
        down = run("down", "--remove-orphans", timeout=300)
    assert down.returncode == 0, down.stderr
    left = subprocess.run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"],
                          capture_output=True, text=True)
    assert left.stdout.strip() == "", "containers left behind after down"
    # the learner's checkpoint (its last on SIGTERM) holds the applied transitions
    arrays, meta = checkpoint.load(out / "checkpoint.msgpack")
    assert meta["counters"]["transitions_applied"] > 0 and arrays["q"].shape[0] > 0
    assert set(meta["counters"]["applied_per_actor"]) == set(per_actor)
