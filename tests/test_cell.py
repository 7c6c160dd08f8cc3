"""A real cell: ROS 2 over Zenoh in rmw_zenoh's conventions (checked against bytes and names of
implementations no one here wrote: rmw_zenoh_cpp's, rosbags', the mcap library's), the simulated
cell as a ROS 2 robot driven end to end through a router by ``acch-servo servo`` (real processes),
recordings in MCAP read back by two readers and replayed, a live view read back with Rerun's own
API, and the arm's safety (limits, the watchdog, the stop topic, refused messages)."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, router, service, wait_for
from services.ros2 import msgs
from services.ros2.msgs import CellError

# rmw_zenoh's own, verbatim (its docs/design.md: a listener node and a talker's /chatter publisher)
DESIGN_NODE = "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DESIGN_PUBLISHER = ("@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::"
                    "String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
# a sample's attachment as rmw_zenoh_cpp 0.2.13 wrote it: sequence 3, its source timestamp, its GID
CPP_ATTACHMENT = bytes.fromhex("0300000000000000dca5f02d39ace8181031b1bb10e2fda68e3b7018e216540748")
HASHES = {  # the RIHS01 hashes of ROS 2 Jazzy's types (rosbags' type store; rmw_zenoh puts them in every key)
    msgs.IMAGE: "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    msgs.COMPRESSED_IMAGE: "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a",
    msgs.JOINT_STATE: "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    msgs.JOINT_TRAJECTORY: "RIHS01_179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}
NAMES = ("pan", "lift1", "lift2", "lift3", "wrist_roll")


def cli(*argv, timeout=300, **kw):
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, argv)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, **kw)


def test_the_wire_is_rmw_zenohs():
    from services.ros2 import rmw_zenoh as rz
    assert rz.node_token(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "", "listener") == DESIGN_NODE
    assert rz.entity_token(0, "8b20917502ee955ac4476e0266340d5c", 0, 10, "MP", "", "talker", "/chatter",
                           "std_msgs/msg/String", "::,7:,:,:,,") == DESIGN_PUBLISHER
    sequence, stamp, gid = rz.parse_attachment(CPP_ATTACHMENT)
    assert sequence == 3 and gid.hex() == "31b1bb10e2fda68e3b7018e216540748" and stamp > 0
    assert rz.attachment(sequence, stamp, gid) == CPP_ATTACHMENT
    for typename, rihs in HASHES.items():
        assert msgs.type_hash(typename) == rihs
    assert rz.topic_key(0, "/camera/image_raw", msgs.IMAGE) == \
        f"0/camera/image_raw/sensor_msgs::msg::dds_::Image_/{HASHES[msgs.IMAGE]}"
    with pytest.raises(CellError) as info:
        rz.parse_attachment(b"\x01" * 20)
    assert info.value.reason == "attachment"


def _messages(rng):
    rgb = rng.integers(0, 256, (200, 200, 3), dtype=np.uint8)
    return rgb, {
        msgs.IMAGE: msgs.image_message(rgb, 1_700_000_000_123_456_789),
        msgs.JOINT_STATE: msgs.joint_state_message(NAMES, rng.normal(size=5), ns=5),
        msgs.JOINT_TRAJECTORY: msgs.trajectory_message(NAMES, rng.normal(size=5), 0.25, ns=7),
        msgs.SERVO_STEP: msgs.servo_step_message({"step": 3, "phase": "approach", "state": 17, "row": 340,
                                                  "q_values": rng.normal(size=5), "action": 2, "elevation_deg": 45.0,
                                                  "roll_deg": 355.0, "aim_mm": [1.5, -2.0], "roll_error_deg": 0.4,
                                                  "position_error_mm": 3.1}, ns=9)}


def test_every_message_decodes_with_rosbags_and_what_rosbags_writes_is_read_here():
    from rosbags.typesys import Stores, get_typestore
    theirs = get_typestore(Stores.ROS2_JAZZY)
    rgb, written = _messages(np.random.default_rng(0))
    for typename, message in written.items():
        if typename == msgs.SERVO_STEP:
            continue        # not a Jazzy type: the MCAP test reads it with the file's own schema
        back = theirs.deserialize_cdr(msgs.serialize(message, typename), typename)
        assert theirs.serialize_cdr(back, typename) == theirs.serialize_cdr(message, typename)
    image = theirs.types[msgs.IMAGE]
    header = theirs.types["std_msgs/msg/Header"](stamp=theirs.types["builtin_interfaces/msg/Time"](sec=1, nanosec=2),
                                                frame_id="cam")
    bgr = image(header=header, height=200, width=200, encoding="bgr8", is_bigendian=0, step=600,
                data=np.ascontiguousarray(rgb[..., ::-1]).reshape(-1))
    raw = bytes(theirs.serialize_cdr(bgr, msgs.IMAGE))
    assert np.array_equal(msgs.image_of(msgs.deserialize(raw, msgs.IMAGE), msgs.IMAGE, 200), rgb)
    state = theirs.types[msgs.JOINT_STATE](header=header, name=list(reversed(NAMES)), position=np.arange(5.0),
                                           velocity=np.zeros(5), effort=np.zeros(0))
    read = msgs.joints_of(msgs.deserialize(bytes(theirs.serialize_cdr(state, msgs.JOINT_STATE)), msgs.JOINT_STATE), NAMES)
    assert read.tolist() == [4.0, 3.0, 2.0, 1.0, 0.0]
    target, seconds = msgs.trajectory_target(msgs.deserialize(msgs.serialize(written[msgs.JOINT_TRAJECTORY],
                                                                             msgs.JOINT_TRAJECTORY),
                                                              msgs.JOINT_TRAJECTORY), NAMES)
    assert seconds == pytest.approx(0.25) and np.allclose(target, written[msgs.JOINT_TRAJECTORY].points[0].positions)
    compressed = msgs.compressed_message(rgb, image_format="png")
    assert np.array_equal(msgs.image_of(compressed, msgs.COMPRESSED_IMAGE, 200), rgb)


def test_a_recording_reads_back_with_the_mcap_library_and_with_rosbags(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from services.records.mcap import Recorder, read
    rgb, written = _messages(np.random.default_rng(1))
    recorder = Recorder(tmp_path / "run.mcap")
    recorder.on_image(rgb, 11)
    recorder.on_joints(NAMES, written[msgs.JOINT_STATE].position, 12)
    recorder.on_command(NAMES, written[msgs.JOINT_TRAJECTORY].points[0].positions, 0.25, 13)
    step = {"step": 3, "phase": "fine", "state": 17, "row": 340, "q_values": [0.1, 0.2, 0.3, 0.4, 0.5], "action": 2,
            "elevation_deg": 90.0, "roll_deg": 2.5, "aim_mm": [1.0, 2.0], "roll_error_deg": 0.25}
    recorder.on_step(step, 14)
    recorder.close()
    with open(tmp_path / "run.mcap", "rb") as f:    # an independent CDR decoder (mcap_ros2's), from the schemas
        decoded = {channel.topic: (schema.name, m) for schema, channel, _, m in
                   make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()}
    assert decoded["/camera/image_raw"][0] == msgs.IMAGE and bytes(decoded["/camera/image_raw"][1].data) == rgb.tobytes()
    assert list(decoded["/joint_states"][1].name) == list(NAMES)
    assert decoded["/acch_servo/step"][0] == msgs.SERVO_STEP
    servo_step = decoded["/acch_servo/step"][1]
    assert (servo_step.state, servo_step.phase, list(servo_step.q_values)) == (17, "fine", step["q_values"])
    assert math.isnan(servo_step.position_error_mm) and servo_step.roll_error_deg == 0.25
    with AnyReader([tmp_path / "run.mcap"]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        back = {c.topic: reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()}
    assert types["/arm_controller/joint_trajectory"] == msgs.JOINT_TRAJECTORY
    assert list(back["/arm_controller/joint_trajectory"].joint_names) == list(NAMES)
    assert back["/acch_servo/step"].row == 340
    assert [t for t, _, _ in read(tmp_path / "run.mcap")] == ["/camera/image_raw", "/joint_states",
                                                               "/arm_controller/joint_trajectory", "/acch_servo/step"]


def test_bad_input_is_one_sentence(tmp_path):
    from mcap_ros2.writer import Writer
    from services.errors import UsageError
    from services.records.mcap import read
    rgb, written = _messages(np.random.default_rng(2))
    small = msgs.image_message(rgb[:100, :120])
    for bad, reason in ((small, "size"), (msgs.new(msgs.IMAGE, header=msgs.header(), height=200, width=200,
                                                    encoding="yuv422", is_bigendian=0, step=400,
                                                    data=np.zeros(80000, np.uint8)), "encoding")):
        with pytest.raises(CellError) as info:
            msgs.image_of(bad, msgs.IMAGE, 200)
        assert info.value.reason == reason and "\n" not in str(info.value)
    with pytest.raises(CellError, match="without the arm's joint"):
        msgs.joints_of(msgs.joint_state_message(("a", "b"), [0.0, 0.0]), NAMES)
    with pytest.raises(CellError, match="for joints a, b"):
        msgs.trajectory_target(msgs.trajectory_message(("a", "b"), [0.0, 0.0], 1.0), NAMES)
    with pytest.raises(CellError) as info:
        msgs.deserialize(b"\x00\x01\x00\x00\x05", msgs.JOINT_STATE)
    assert info.value.reason == "malformed"
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        writer = Writer(f)
        schema = writer.register_msgdef("std_msgs/msg/String", "string data\n")
        writer.write_message("/chatter", schema, {"data": "hello"}, log_time=1, publish_time=1)
        writer.finish()
    with pytest.raises(UsageError, match="holds topic /chatter of std_msgs/msg/String"):
        read(other)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    for path in (other, tmp_path / "junk.mcap", tmp_path / "none.mcap"):
        proc = cli("replay", path, "--checkpoint", tmp_path / "none.msgpack")
        assert proc.returncode == 2 and "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_the_arm_models_limits_hold_every_objects_workspace_and_commands_respect_them():
    from services.world.arm_limits import MODEL_LIMITS, nearest_turn
    from services.world.builtin_objects import BUILT_IN
    from services.world.physics import KatanaPhysics
    margin = math.radians(5.0)
    for name in BUILT_IN:
        physics = KatanaPhysics(object=name, anywhere=True)
        for aim in ((0.0, 0.0), (40.0, 0.0), (-28.0, 28.0)):
            for roll in (0.0, 175.0, 185.0, 355.0):
                joints = nearest_turn(physics.inverse_kinematics(0.0, 0.0, aim), np.zeros(5))
                for elevation in range(0, 91, 5):   # the path an episode takes, each joint followed continuously
                    joints = nearest_turn(physics.inverse_kinematics(elevation, roll if elevation else 0.0, aim), joints)
                    assert not MODEL_LIMITS.outside(joints + margin) and not MODEL_LIMITS.outside(joints - margin), \
                        (name, aim, roll, elevation, MODEL_LIMITS.outside(joints))
        physics.close()
    move = np.radians([0.0, 10.0, 0.0, -20.0, 5.0])
    duration = MODEL_LIMITS.command_duration(np.zeros(5), move)
    assert np.all(1.5 * np.abs(move) / duration <= MODEL_LIMITS.velocity + 1e-9)   # the cubic's peak, within
    assert MODEL_LIMITS.outside(np.array([0.0, 0.0, 0.0, 0.0, math.radians(250.0)])) == ["wrist_roll 4.36 > 3.49 rad"]


@pytest.fixture
def cell(endpoint, tmp_path):
    """A router and the simulated robot (the milk pack at its place, roll 0: to record the goal at)."""
    def robot(*flags, log="sim.log"):
        return service("sim-robot", "-e", endpoint, "--time-scale", "0", *flags, log_path=tmp_path / log)
    with router(endpoint, tmp_path):
        yield robot


def record_at_the_cell(cell, endpoint, checkpoint, folder):
    """What a cell records once for the precise task: its empty views (the object taken away),
    then the goal image (the object at its place, roll 0)."""
    for flags, what in ((["--empty"], "--record-empty"), ([], "--record-goal")):
        with cell("--object-roll", "0", *flags, log=f"sim{what}.log"):
            recorded = cli("servo", "-e", endpoint, "--checkpoint", checkpoint, what, folder)
        assert recorded.returncode == 0, recorded.stdout + recorded.stderr
    from services.env.precise import EMPTY_VIEW_NAMES
    assert (folder / "goal.png").is_file() and all((folder / name).is_file() for name in EMPTY_VIEW_NAMES)


@pytest.mark.timeout(600)
def test_the_servo_drives_the_simulated_robot_through_a_router(short_run, cell, endpoint, tmp_path):
    """Separate processes: record the goal image at the grasp pose, then an episode with the object
    20 mm off its place, recorded (MCAP, replayed to the same decisions) and shown (a Rerun
    recording read back); the robot's and the servo's nodes and topics are in the ROS graph."""
    from rerun.chunk import RrdReader
    from services.records.mcap import COMMAND_TOPIC, read
    from services.world.arm_limits import MODEL_LIMITS
    from conftest import zenoh_client
    checkpoint = short_run / "checkpoint.msgpack"
    record_at_the_cell(cell, endpoint, checkpoint, tmp_path / "goal")
    with cell("--placement-offset-mm", "20,0", "--seed", "4", log="sim2.log"):
        session = zenoh_client(endpoint)
        tokens = []
        session.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: tokens.append(str(s.key_expr)), history=True)
        run = cli("servo", "-e", endpoint, "--checkpoint", checkpoint, "--goal", tmp_path / "goal", "--episodes", "1",
                  "--record", tmp_path / "run.mcap", "--rerun-save", tmp_path / "run.rrd", "--report",
                  tmp_path / "report.json")
        session.close()
    assert run.returncode == 0, run.stdout + run.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    end = report["episodes"][0]
    assert end["outcome"] == "top" and end["final_elevation_deg"] == pytest.approx(90.0, abs=3.0)
    assert end["position_error_mm"] < 30.0 and report["holds"] == 0 and report["refused"] == {}
    assert any("/NN/%/%/acch_servo" in t for t in tokens) and any("/NN/%/%/acch_sim_robot" in t for t in tokens)
    assert any(f"/MP/%/%/acch_servo/%arm_controller%joint_trajectory/trajectory_msgs::msg::dds_::JointTrajectory_/"
               f"{HASHES[msgs.JOINT_TRAJECTORY]}/" in t for t in tokens)
    assert any(f"/MS/%/%/acch_servo/%camera%image_raw/sensor_msgs::msg::dds_::Image_/{HASHES[msgs.IMAGE]}/" in t
               for t in tokens)
    messages = read(tmp_path / "run.mcap")
    commands = [m for topic, _, m in messages if topic == COMMAND_TOPIC]
    assert len(commands) >= end["steps"] and all(list(c.joint_names) == list(NAMES) for c in commands)
    assert not any(MODEL_LIMITS.outside(np.asarray(c.points[0].positions)) for c in commands)
    replayed = cli("replay", tmp_path / "run.mcap", "--checkpoint", checkpoint)
    assert replayed.returncode == 0 and "every one the same" in replayed.stdout, replayed.stdout + replayed.stderr
    entities = {chunk.entity_path for chunk in RrdReader(tmp_path / "run.rrd").stream()}
    assert {"/camera/image", "/camera/labels", "/acch", "/q_values", "/pose/elevation_deg", "/joints/pan"} <= entities


@pytest.mark.timeout(600)
def test_the_arm_holds_when_the_camera_falls_silent_and_stops_on_the_stop_topic(short_run, cell, endpoint, tmp_path):
    from conftest import zenoh_client
    from services.ros2.rmw_zenoh import RosNode
    checkpoint = short_run / "checkpoint.msgpack"
    record_at_the_cell(cell, endpoint, checkpoint, tmp_path / "goal")
    with cell("--seed", "5", log="sim2.log") as robot:
        out = tmp_path / "servo.log"
        servo = subprocess.Popen([sys.executable, "-m", "services.cli", "servo", "-e", endpoint, "--checkpoint",
                                  str(checkpoint), "--goal", str(tmp_path / "goal"), "--episodes", "50", "--report",
                                  str(tmp_path / "report.json")], cwd=ROOT, stdout=open(out, "w"),
                                 stderr=subprocess.STDOUT)
        try:
            wait_for(lambda: "episode 0:" in out.read_text(), 300, message="the first episode")
            robot.send_signal(signal.SIGSTOP)              # the camera falls silent
            wait_for(lambda: "no fresh image within 200 ms" in out.read_text(), 60, message="the watchdog")
            robot.send_signal(signal.SIGCONT)
            episodes = out.read_text().count("servo: episode")
            wait_for(lambda: out.read_text().count("servo: episode") > episodes, 300, message="the loop going on")
            session = zenoh_client(endpoint)
            node = RosNode(session, "operator")
            stop = node.publisher("/acch_servo/stop", msgs.EMPTY)
            wait_for(lambda: (stop.put(msgs.new(msgs.EMPTY)), servo.poll() is not None)[1], 60, interval=0.5,
                     message="the servo to stop")
            node.close()
            session.close()
        finally:
            if servo.poll() is None:
                servo.kill()
    text = out.read_text()
    assert servo.returncode == 1 and "a stop was asked for" in text and "Traceback" not in text, text
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["holds"] >= 1


def test_stale_out_of_order_malformed_and_mistyped_samples_are_counted_and_refused(endpoint, tmp_path):
    from conftest import zenoh_client
    from services.ros2 import rmw_zenoh as rz
    seen = []
    with router(endpoint, tmp_path):
        sub_session, pub_session = zenoh_client(endpoint), zenoh_client(endpoint)
        node = rz.RosNode(sub_session, "listener")
        node.subscription("/joint_states", msgs.JOINT_STATE, lambda t, m, ns: seen.append(list(m.position)))
        key = rz.topic_key(0, "/joint_states", msgs.JOINT_STATE)
        good = msgs.serialize(msgs.joint_state_message(NAMES, np.arange(5.0)), msgs.JOINT_STATE)
        gid, now = bytes(range(16)), time.time_ns()
        time.sleep(0.5)
        pub_session.put(key, good, attachment=rz.attachment(5, now, gid))                       # taken
        pub_session.put(key, good, attachment=rz.attachment(4, now, gid))                       # out of order
        pub_session.put(key, good, attachment=rz.attachment(6, now - 10_000_000_000, gid))      # stale
        pub_session.put(key, good[:9], attachment=rz.attachment(7, now, gid))                  # malformed
        pub_session.put(key, good)                                                               # no attachment
        pub_session.put(rz.topic_key(0, "/joint_states", "std_msgs/msg/String"),
                        msgs.serialize(msgs.new("std_msgs/msg/String", data="x"), "std_msgs/msg/String"),
                        attachment=rz.attachment(8, now, gid))                                   # another type
        wait_for(lambda: sum(node.refused.values()) == 5, 10, message="five refusals")
        node.close()
        sub_session.close()
        pub_session.close()
    assert seen == [[0.0, 1.0, 2.0, 3.0, 4.0]]
    assert node.refused == {"out_of_order": 1, "stale": 1, "malformed": 1, "attachment": 1, "wrong_type": 1}


def test_servo_flags_are_one_sentence_before_anything_starts(short_run, tmp_path):
    checkpoint = short_run / "checkpoint.msgpack"
    (tmp_path / "limits.json").write_text('{"pan": {"lower": 0}}')
    import cv2
    (tmp_path / "goal-only").mkdir()
    cv2.imwrite(str(tmp_path / "goal-only" / "goal.png"), np.zeros((200, 200, 3), np.uint8))
    cases = [([], "record it once with --record-goal"),
             (["--goal", tmp_path / "nowhere"], "no goal image"),
             (["--goal", tmp_path / "goal-only"], "record them once with acch-servo servo --record-empty"),
             (["--record-goal", tmp_path / "g", "--record-empty", tmp_path / "g"], "are two runs"),
             (["--goal", tmp_path, "--camera", "0"], "--camera and --arm go together"),
             (["--goal", tmp_path, "--image-topic", "camera image"], "is not a ROS 2 topic name"),
             (["--goal", tmp_path, "--domain-id", "300"], "--domain-id must lie in 0..232"),
             (["--goal", tmp_path, "--joint-limits", tmp_path / "limits.json"], "joint limits file"),
             (["--goal", tmp_path, "--joint-names", "a,b"], "--joint-names must name the arm's 5 joints"),
             (["--record-goal", tmp_path / "g", "--camera", "/dev/nothing", "--arm", "nosuch:Arm"], "--arm nosuch:Arm")]
    for extra, message in cases:
        proc = cli("servo", "--checkpoint", checkpoint, "-e", "tcp/127.0.0.1:1", *extra, timeout=120)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, (extra, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.timeout(600)
def test_the_servo_loop_bench_prints_its_line(short_run, tmp_path):
    """bench/servo_loop.py end to end on one episode: the empty cell and the goal recorded, the
    loop timed, one line (its exit code says whether the targets were met; beside load they may not)."""
    proc = subprocess.run([sys.executable, "bench/servo_loop.py", "--checkpoint", str(short_run / "checkpoint.msgpack"),
                           "--episodes", "1", "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=540)
    assert proc.returncode in (0, 1), proc.stdout + proc.stderr
    line = proc.stdout.strip().splitlines()[-1]
    assert line.startswith("servo loop (1 episodes, precise task") and "image to command p50" in line, line
    assert (tmp_path / "servo_loop.json").is_file() and (tmp_path / "goal" / "goal.png").is_file()
