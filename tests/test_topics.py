"""Fit the tools people use: declared encodings, `acch-servo sub` / `get` against a live run, a
stock zenoh subscriber reading the monitor's status with json alone, TensorBoard event files."""

import json
import subprocess
import sys

import pytest

from conftest import ROOT, router, service, wait_for, zenoh_client
from protocol import keys
from services.monitor.jsonl import read_lines

STOCK_SUBSCRIBER = """
import json, sys, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"client"'); conf.insert_json5("connect/endpoints", '["%s"]')
with zenoh.open(conf) as session:
    sub = session.declare_subscriber("acchservo/*/monitor/status")
    sample = sub.recv()
    status = json.loads(sample.payload.to_string())
    print(json.dumps({"encoding": str(sample.encoding), "kind": status["kind"], "episodes": status["episodes"]}))
"""


def cli(*argv, timeout=120):
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, argv)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.timeout(400)
def test_live_topics_read_by_our_commands_and_by_a_stock_client(tmp_path, endpoint):
    run = "t-topics"
    flags = ["-e", endpoint, "--run-id", run]
    with router(endpoint, tmp_path), service("learner", "--out", tmp_path / "l", *flags), \
            service("monitor", "--out", tmp_path / "m", *flags):
        session = zenoh_client(endpoint)
        encodings = {}
        subs = [session.declare_subscriber(f"acchservo/{run}/**", lambda s: encodings.setdefault(
            str(s.key_expr).split("/")[2], str(s.encoding)))]
        try:
            with service("actor", "--actor-id", "a", "--episodes", "4", *flags) as actor:
                wait_for(lambda: {"transitions", "qtable", "codebook", "episodes", "learner", "monitor"}
                         <= set(encodings), 120, message=f"every kind of message (have {sorted(encodings)})")
                actor.wait(120)
            stock = subprocess.run([sys.executable, "-c", STOCK_SUBSCRIBER % endpoint], capture_output=True,
                                   text=True, timeout=60, cwd=tmp_path)
            sub = cli("sub", f"acchservo/{run}/monitor/status", "--count", 2, *flags)
            get = cli("get", f"acchservo/{run}/qtable", *flags)
            full = cli("get", f"acchservo/{run}/codebook", "--full", *flags)
            pub = session.declare_publisher(f"acchservo/{run}/odd")
            stranger = subprocess.Popen([sys.executable, "-m", "services.cli", "sub", f"acchservo/{run}/odd", "--count",
                                         "1", *flags], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            wait_for(lambda: (pub.put(b"\xff\x00 not ours"), stranger.poll() is not None)[1], 60, interval=0.5,
                     message="the odd sample")
            odd_out, odd_err = stranger.communicate()
        finally:
            for s in subs:
                s.undeclare()
            session.close()
    assert encodings["transitions"].startswith("application/msgpack;acchservo.transitions")
    assert encodings["qtable"].startswith("application/msgpack;acchservo.qtable")
    assert encodings["codebook"].startswith("application/msgpack;acchservo.codebook")
    assert encodings["episodes"].startswith("application/json;acchservo.episode")
    assert encodings["monitor"].startswith("application/json;acchservo.monitor_status")
    assert stock.returncode == 0, stock.stderr
    read = json.loads(stock.stdout)
    assert read["kind"] == "monitor_status" and read["encoding"].startswith("application/json")
    assert sub.returncode == 0 and "Traceback" not in sub.stderr, sub.stderr
    lines = [json.loads(line) for line in sub.stdout.splitlines()]
    assert len(lines) == 2 and all(line["kind"] == "monitor_status" for line in lines)
    assert get.returncode == 0, get.stderr
    parts = [json.loads(line) for line in get.stdout.splitlines()]
    assert parts and all(p["kind"] == "qtable" for p in parts)
    q = parts[0]["message"]["q"]
    assert q["dtype"] == "<f4" and q["shape"][1] == 5 and {"min", "max", "mean"} <= set(q)
    chunk = json.loads(full.stdout.splitlines()[0])["message"]["acchs"]
    assert len(chunk["values"]) == chunk["shape"][0] and len(chunk["values"][0]) == 2100
    assert odd_err == "" or "Traceback" not in odd_err
    odd = json.loads(odd_out.splitlines()[0])
    assert odd["size"] == 11 and odd["not_a_message"] == "msgpack" and "kind" not in odd


def test_get_with_no_answer_is_one_sentence(tmp_path, endpoint):
    with router(endpoint, tmp_path):
        proc = cli("get", "acchservo/nobody/qtable", "-e", endpoint, "--timeout", 2)
    assert proc.returncode == 2 and "no queryable answered" in proc.stderr and "Traceback" not in proc.stderr


def test_tensorboard_reads_the_runs_scalars_and_figures(short_run):
    """The monitor's event file and the eval's (train evaluates at the end), read back with
    TensorBoard's own loader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    episodes = read_lines(short_run / "episodes.jsonl")
    statuses = read_lines(short_run / "status.jsonl")
    monitor = EventAccumulator(str(short_run), size_guidance={"scalars": 0, "images": 0}).Reload()
    tags = monitor.Tags()
    expected = ["train/success_rate", "train/mean_grasp_error_deg", "learner/states", "actors/env_steps_per_s",
                "learner/transitions_applied", "monitor/rejected"]
    if any(s["policy_lag"] for s in statuses):            # what a short run has measured yet
        expected.append("learner/policy_lag_p50")
    if any(s["max_abs_dq"] is not None for s in statuses):
        expected.append("learner/max_abs_dq")
    for tag in expected:
        assert tag in tags["scalars"], (tag, tags["scalars"])
    last = monitor.Scalars("learner/states")[-1]
    assert last.value > 0 and last.step <= len(episodes)
    assert "figures/learning_curve" in tags["images"]
    evaluation = EventAccumulator(str(short_run / "eval"), size_guidance={"scalars": 0, "images": 0}).Reload()
    report = json.loads((short_run / "eval" / "eval.json").read_text())
    assert evaluation.Scalars("eval/mean_error_deg")[0].value == pytest.approx(report["mean_error_deg"], rel=1e-5)
    assert {"eval/roll_errors", "eval/q_values_action3"} <= set(evaluation.Tags()["images"])
