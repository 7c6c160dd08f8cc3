"""The README and the docs: the site builds strictly, the README is a front door, and every
code block a user would copy runs (with small budgets) as it is written."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, free_port, port_open, service, wait_for, zenoh_client

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
RUN = "seed-1"     # the run the README's tour names


def blocks(lang: str):
    """(page, block text) of every ``lang`` block of the README and the docs."""
    for page in PAGES:
        for match in FENCE.finditer(page.read_text()):
            if match.group(1) == lang:
                yield page, match.group(2)


def commands():
    """Every command line of the shell blocks, as (page, line), comments and line breaks gone."""
    for page, text in blocks("bash"):
        for line in text.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith("#"):
                yield page, line


def mkdocs(*argv, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "mkdocs", *argv], cwd=cwd, capture_output=True, text=True,
                          timeout=180, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})


def test_the_docs_build_strictly_and_a_broken_link_fails(tmp_path):
    built = mkdocs("build", "--strict", "--site-dir", str(tmp_path / "site"))
    assert built.returncode == 0, built.stdout + built.stderr
    for page in ("index.html", "api/index.html", "real-camera/index.html", "reliability/index.html"):
        assert (tmp_path / "site" / page).is_file(), page
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    assert all(name in api for name in ("AcchServoEnv", "Codebook", "TransitionBatch", "GoalCheck"))
    copy = tmp_path / "copy"
    shutil.copytree(ROOT / "docs", copy / "docs")
    shutil.copy(ROOT / "mkdocs.yml", copy)
    (copy / "docs" / "scaling.md").write_text((copy / "docs" / "scaling.md").read_text() + "\n[gone](no-such-page.md)\n")
    broken = mkdocs("build", "--strict", "--site-dir", str(tmp_path / "site2"), cwd=copy)
    assert broken.returncode != 0 and "no-such-page.md" in broken.stdout + broken.stderr


def test_the_readme_is_a_front_door_and_nothing_names_the_tracker():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    for link in re.findall(r"\]\((docs/[^)#]+)", readme):
        assert (ROOT / link).is_file(), link
    nav = (ROOT / "mkdocs.yml").read_text()
    for page in (ROOT / "docs").glob("*.md"):
        assert page.name in nav, f"docs/{page.name} is not in mkdocs.yml's nav"
    for page in PAGES:
        found = re.findall(r"\bissues?\s*#?\d+", page.read_text(), re.I)
        assert not found, f"{page.name} names the tracker: {found}"
    # the two commands are what .ci/run runs: setup, then the tests
    first, second = [line.split("  #")[0].strip() for line in next(blocks("bash"))[1].splitlines()]
    ci = (ROOT / ".ci" / "run").read_text()
    assert first.startswith("bash scripts/setup.sh") and "bash scripts/setup.sh" in ci
    assert second == ".venv/bin/python -m pytest" and second in ci


def test_the_output_shown_is_what_train_prints():
    """The README's train output: its first line and its last are the shape train really prints."""
    shown = next(text for page, text in blocks("") if page.name == "README.md" and text.startswith("train: run"))
    first = shown.splitlines()[0]
    assert re.fullmatch(r"train: run \S+, 2 actors, object milk-pack \([\d.]+ x [\d.]+ x [\d.]+ cm, grasp symmetry "
                        r"180 deg\), task precise \(the object anywhere within 40 mm of its place\), algo hindsight \(the default: the best measured, "
                        r"bench/repeatability.py\), budget 20000 env steps, light randomised 0.35:1.6:1.8, "
                        r"camera randomised real, images smoothed 1.5 px and tone-corrected, router \S+, out \S+",
                        first), first
    last = shown.splitlines()[-1]
    assert re.match(r"eval: 360 rolls, mean grasp error [\d.]+ deg \(median [\d.]+, p95 [\d.]+, max [\d.]+\)", last)


@pytest.fixture
def live(tmp_path, endpoint):
    """A router, a learner and a monitor for the run the README's tour names, secured as train
    runs them (the run's secrets where the docs say: RUN/secrets)."""
    from services import secrets
    folder = secrets.make(tmp_path / "secrets", RUN, ["0"])
    flags = ["-e", endpoint, "--run-id", RUN, "--secrets", str(folder)]
    with service("router", "-l", endpoint, "--secrets", folder, log_path=tmp_path / "router.log") as rt, \
            service("learner", "--out", tmp_path / "l", *flags), service("monitor", "--out", tmp_path / "m", *flags):
        wait_for(lambda: port_open(endpoint) or rt.poll() is not None, 15, message="the router")
        session = zenoh_client(endpoint, login=secrets.credentials(folder, secrets.VIEWER))
        seen = []
        sub = session.declare_subscriber(f"acchservo/{RUN}/monitor/status", lambda s: seen.append(1))
        wait_for(lambda: seen, 60, message="the monitor's status")
        sub.undeclare()
        session.close()
        yield endpoint


def shrunk(argv: list[str], tmp_path, endpoint: str, checkpoint) -> list[str]:
    """An ``acch-servo`` command as the docs write it, with a test's budget and places."""
    command = argv[0]
    argv = [a.replace("runs/<run>/", f"{tmp_path}/").replace("runs/seed-1/", f"{tmp_path}/") for a in argv]
    argv = [str(ROOT / a) if a.startswith("examples/") else a for a in argv]     # the repository's examples
    for i, a in enumerate(argv):
        if a.endswith("checkpoint.msgpack"):
            argv[i] = str(checkpoint)
        if i > 0 and argv[i - 1] == "--out":
            argv[i] = str(tmp_path / f"out{i}-{os.path.basename(a)}")
    if command == "train":
        for flag in ("--steps", "--episodes", "--minutes"):
            while flag in argv:
                del argv[argv.index(flag):argv.index(flag) + 2]
        argv += ["--steps", "150", "--actors", "1", "--no-eval", "-l", f"tcp/127.0.0.1:{free_port()}",
                 "--out", str(tmp_path / f"train-{len(list(tmp_path.glob('train-*')))}")]
    if command == "eval":
        argv = [a if not re.fullmatch(r"[\d.]+:[\d.]+:[\d.]+", a) else "0:360:120" for a in argv]
        argv += ["--no-figures", "--workers", "1"] + ([] if "--rolls" in argv else ["--rolls", "0:360:120"])
    if command == "watch":
        argv += ["--once"]
    if command in ("watch", "sub", "get"):
        argv += ["-e", endpoint] + (["--timeout", "30"] if command == "sub" else [])
    return argv


@pytest.mark.timeout(900)      # some thirty commands, 120-150 s on a quiet machine: 3x that and more beside load
def test_every_example_runs(live, short_run, tmp_path):
    """Every Python block of the README and the docs, run against a live learner and monitor;
    and every ``acch-servo`` line, run (train and eval with a test's budget, on the live
    router or their own); ``docker compose`` lines are the compose test's (tests/compose),
    benchmarks take the flags written (their own tests run them), mkdocs is the build test's."""
    for text, page in {text: page for page, text in blocks("python")}.items():   # each distinct block once
        code = text.replace("acchservo/<run>/", f"acchservo/{RUN}/").replace("tcp/127.0.0.1:7447", live) \
            .replace("runs/<run>/", f"{tmp_path}/")
        proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=240,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert proc.returncode == 0, f"{page.name}:\n{code}\n{proc.stderr[-3000:]}"
    ran, from_elsewhere, usages = [], [], {}
    for page, line in commands():
        argv = shlex.split(line)
        if argv[0] in (".venv/bin/acch-servo", "acch-servo"):
            argv = shrunk(argv[1:], tmp_path, live, short_run / "checkpoint.msgpack")
            if argv[0] == "train" and "--run-id" in argv:   # a run of its own, beside the live one
                argv[argv.index("--run-id") + 1] = "docs-train"
            proc = subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=tmp_path, capture_output=True,
                                  text=True, timeout=300)
            assert proc.returncode == 0, f"{page.name}: {line}\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}"
            ran.append(argv[0])
        elif "bench/" in line:
            script = next(a for a in argv if a.startswith("bench/"))
            if script not in usages:      # each script's --help once
                usages[script] = subprocess.run([sys.executable, script, "--help"], cwd=ROOT, capture_output=True,
                                                text=True, timeout=120)
            usage = usages[script]
            assert usage.returncode == 0, f"{page.name}: {line}\n{usage.stderr}"
            for flag in (a.split("=")[0] for a in argv if a.startswith("--")):
                assert flag in usage.stdout, f"{page.name}: {line}: {script} has no {flag}"
            from_elsewhere.append(script)
        elif argv[:2] == ["docker", "compose"]:
            assert argv[2] in ("up", "exec", "logs", "down", "ps"), line
            from_elsewhere.append("compose")
        elif "mkdocs" in argv[0] or line.startswith(("bash scripts/setup.sh", ".venv/bin/python -m pytest")):
            from_elsewhere.append(argv[0])
        else:
            pytest.fail(f"{page.name}: a command no test runs: {line}")
    assert {"train", "eval", "render", "watch", "sub", "get"} <= set(ran), ran
