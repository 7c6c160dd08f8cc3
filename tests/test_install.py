"""A real install: ``pip install .`` (not editable) into a fresh venv, then ``acch-servo train``
and ``acch-servo eval`` from a folder outside the checkout. The scene XML and everything else
the services need must be in the wheel. (The dependencies come from the project's venv, which
``scripts/setup.sh`` installs from the same pyproject: pip builds and installs the project alone.)"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT
from services.processes import free_port


@pytest.mark.timeout(900)
def test_pip_install_then_train_and_eval_outside_the_checkout(tmp_path):
    # a copy of the checkout: pip builds in the source tree, and the checkout must stay clean
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".git", ".venv", "runs", "build", "*.egg-info",
                                                                  "__pycache__", ".pytest_cache"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    # the dependencies from this venv (setup.sh installs them from the same pyproject; a path
    # in a .pth, so pip counts them installed and builds and installs the project alone)
    site_of = "import site; print(site.getsitepackages()[0])"
    ours = subprocess.run([sys.executable, "-c", site_of], capture_output=True, text=True, check=True).stdout.strip()
    theirs = subprocess.run([str(python), "-c", site_of], capture_output=True, text=True, check=True).stdout.strip()
    (Path(theirs) / "acch-servo-dependencies.pth").write_text(ours + "\n")
    install = subprocess.run([str(python), "-m", "pip", "install", "-q", str(source)], capture_output=True,
                             text=True, timeout=800)
    assert install.returncode == 0, install.stdout[-3000:] + install.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    where = subprocess.run([str(python), "-c", "import services, protocol; print(services.__file__)"], cwd=elsewhere,
                           capture_output=True, text=True, env=env)
    assert str(venv) in where.stdout and str(ROOT) not in where.stdout and str(source) not in where.stdout, \
        where.stdout + where.stderr
    cli = str(venv / "bin" / "acch-servo")
    train = subprocess.run([cli, "train", "--steps", "200", "--actors", "1", "--out", "run", "-l", f"tcp/127.0.0.1:{free_port()}",
                            "--no-eval"], cwd=elsewhere, capture_output=True, text=True, timeout=400, env=env)
    assert train.returncode == 0, train.stdout[-3000:] + train.stderr[-3000:]
    assert (elsewhere / "run" / "checkpoint.msgpack").is_file()
    evaluation = subprocess.run([cli, "eval", "--checkpoint", "run/checkpoint.msgpack", "--out", "run/eval",
                                 "--rolls", "0:360:30"], cwd=elsewhere, capture_output=True, text=True, timeout=300,
                                env=env)
    assert evaluation.returncode == 0, evaluation.stdout[-3000:] + evaluation.stderr[-3000:]
    assert "mean grasp error" in evaluation.stdout and (elsewhere / "run" / "eval" / "eval.json").is_file()
