"""ROS bags in, the same pipeline after (issue 20): torchmosaic.data.rosbag."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("rosbags")

from torchmosaic import Task  # noqa: E402
from torchmosaic.data import (  # noqa: E402
    RecordingError,
    preprocess,
    read_recording,
    write_recording,
)
from torchmosaic.data.recording import MOCAP_COLUMNS  # noqa: E402
from torchmosaic.data.rosbag import (  # noqa: E402
    read_bag,
    read_bag_dataset,
    read_bag_episode,
    write_bag,
    write_topics,
)
from torchmosaic.data.synthesize import main as synthesize_main  # noqa: E402
from torchmosaic.data.synthesize import synthesize  # noqa: E402
from torchmosaic.tasks.bottle.config import DataConfig  # noqa: E402

_ROTATION = [c for c in MOCAP_COLUMNS if c.startswith("r")]
#: the quaternion <-> rotation-matrix conversion of a PoseStamped rounds: the matrices come
#: back within a few ulp (5.6e-16 measured), the cap angle within 3e-15 rad (measured)
ROTATION_ATOL = 2e-15
ANGLE_ATOL = 1e-13


@pytest.fixture(scope="module")
def recording():
    return synthesize(("b1c3",), repetitions=1, seed=3)[0]


def _assert_same_recording(a, b):
    """Bit for bit, except the rotation matrices (within ROTATION_ATOL)."""
    assert a.meta == b.meta
    for name in ("ft", "mocap", "tactile", "truth"):
        x, y = getattr(a, name), getattr(b, name)
        assert list(x) == list(y), name
        for column in x:
            if name == "mocap" and column in _ROTATION:
                np.testing.assert_allclose(y[column], x[column], rtol=0, atol=ROTATION_ATOL)
            else:
                assert np.array_equal(x[column], y[column]), (name, column)


def _assert_same_demoset(a, b):
    assert [s.label for s in a] == [s.label for s in b] and len(a) == len(b) > 0
    for s, u in zip(a, b):
        assert (s.setup, s.bottle, s.cap, s.repetition, s.cycle, s.phase) == \
            (u.setup, u.bottle, u.cap, u.repetition, u.cycle, u.phase)
        for key in ("t", "torque", "grip"):  # exactly identical
            assert torch.equal(getattr(s, key), getattr(u, key)), (s.label, key)
        torch.testing.assert_close(s.angle, u.angle, rtol=0, atol=ANGLE_ATOL)
        assert abs(s.angle_offset - u.angle_offset) <= ANGLE_ATOL
    for x, y in zip(a.aligned, b.aligned):
        assert x.cycles == y.cycles
        assert all(np.array_equal(x.pulses[k], y.pulses[k]) for k in x.pulses)


@pytest.mark.parametrize("version", ["ros2", "ros2-mcap", "ros1"])
def test_bag_and_csv_give_the_same_demoset(recording, version, tmp_path):
    """The same synthetic demonstration written as CSV and as a bag: the same recording and
    the same preprocessed DemoSet (time stamps, F/T, hand and tactile bit for bit: the
    synthetic clocks are on a microsecond grid, and the values float64 in the messages)."""
    write_recording(recording, tmp_path / "csv")
    write_bag(recording, tmp_path / "bag" / "b1c3_r1", version=version)
    bag = tmp_path / "bag" / "b1c3_r1" / ("b1c3_r1.bag" if version == "ros1" else "b1c3_r1")
    assert bag.exists()
    from_csv = read_recording(tmp_path / "csv")
    from_bag = read_bag(tmp_path / "bag" / "b1c3_r1")
    _assert_same_recording(from_csv, from_bag)
    _assert_same_recording(recording, from_bag)
    _assert_same_demoset(preprocess([from_csv]), preprocess([from_bag]))


def test_synthesize_writes_bags_that_load_as_the_csv_set(tmp_path):
    """``python -m torchmosaic.data.synthesize format=rosbag`` and ``data.format=rosbag``
    give the DemoSet that the CSV set gives."""
    from torchmosaic.tasks.bottle.demonstrations import load_demonstrations

    common = ["seed=1", "repetitions=2", "setups=b2c3"]
    assert synthesize_main([f"out={tmp_path / 'bags'}", "format=rosbag", *common]) == 0
    assert synthesize_main([f"out={tmp_path / 'csv'}", *common]) == 0
    assert sorted(p.name for p in (tmp_path / "bags").iterdir()) == ["b2c3_r1", "b2c3_r2"]
    base = dict(n_cycles=4, setups=["b2c3"], repetitions=2, heldout_repetitions=[2])
    from_bags, _ = load_demonstrations(DataConfig(source="folder", format="rosbag",
                                                  folder=str(tmp_path / "bags"), **base))
    from_csv, _ = load_demonstrations(DataConfig(source="folder", folder=str(tmp_path / "csv"),
                                                 **base))
    _assert_same_demoset(from_csv, from_bags)


def test_a_bag_copied_twice_is_refused(recording, tmp_path):
    write_bag(recording, tmp_path / "set" / "a", version="ros2-mcap")
    write_bag(recording, tmp_path / "set" / "b", version="ros1")
    with pytest.raises(RecordingError, match="is a copy of"):
        read_bag_dataset(tmp_path / "set")


# ---- errors ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bag_folder(recording, tmp_path_factory):
    return write_bag(recording, tmp_path_factory.mktemp("bag") / "b1c3_r1")


def _meta_only(folder, recording):
    folder.mkdir(parents=True)
    (folder / "meta.json").write_text(json.dumps(recording.meta))
    return folder


def test_a_missing_topic_names_the_topics_in_the_bag(bag_folder):
    with pytest.raises(RecordingError) as info:
        read_bag(bag_folder, topics={"ft": {"topic": "/rig/ft"}})
    message = str(info.value)
    assert "'/rig/ft' is not in the bag" in message
    for topic in ("/ft_sensor/wrench (geometry_msgs/msg/WrenchStamped)", "/mocap/cap/pose",
                  "/mocap/hand/pose", "/tactile/pressure"):
        assert topic in message
    assert "data.topics" in info.value.fix


def test_a_wrong_message_type_names_the_expected_and_the_found(recording, tmp_path):
    folder = _meta_only(tmp_path / "demo", recording)
    write_topics(folder / "bag", {"/ft_sensor/wrench": (
        "geometry_msgs/msg/Vector3Stamped", [0.0, 0.1], {"vector.z": [1.0, 2.0]})})
    with pytest.raises(RecordingError) as info:
        read_bag(folder)
    assert ("topic '/ft_sensor/wrench' has message type geometry_msgs/msg/Vector3Stamped, "
            "expected geometry_msgs/msg/WrenchStamped") in str(info.value)
    assert str(folder / "bag") in str(info.value)


def test_a_missing_field_names_the_path_and_the_fields(bag_folder):
    with pytest.raises(RecordingError) as info:
        read_bag(bag_folder, topics={"ft": {"fields": {"torque_z": "wrench.torque.q",
                                                       "force_z": "wrench.force.z"}}})
    message = str(info.value)
    assert "field 'wrench.torque.q'" in message
    assert "geometry_msgs/msg/Vector3" in message and "['x', 'y', 'z']" in message


def test_a_corrupt_or_missing_bag_names_the_path(recording, tmp_path):
    folder = _meta_only(tmp_path / "corrupt", recording)
    (folder / "b.bag").write_bytes(b"#ROSBAG V2.0\nnot a bag")
    with pytest.raises(RecordingError, match="cannot read the bag") as info:
        read_bag(folder)
    assert str(folder / "b.bag") in str(info.value)
    empty = _meta_only(tmp_path / "empty", recording)
    with pytest.raises(RecordingError, match=r"no bag\(s\) found.*'meta.json'"):
        read_bag(empty)
    with pytest.raises(RecordingError, match="does not exist") as info:
        read_bag_episode(tmp_path / "nothing.bag", Task.generic(1, 1), states={
            "s0": {"topic": "/a", "field": "data"}}, actions={
            "a0": {"topic": "/a", "field": "data"}}, rate=10.0)
    assert str(tmp_path / "nothing.bag") in str(info.value)


def test_a_dataset_lists_every_bad_bag_or_skips_them(bag_folder, recording, tmp_path):
    import shutil

    shutil.copytree(bag_folder, tmp_path / "set" / "b1c3_r1")
    bad = _meta_only(tmp_path / "set" / "b1c3_r2", recording)
    (bad / "b1c3_r2.bag").write_bytes(b"garbage")
    with pytest.raises(RecordingError, match="1 bad recording") as info:
        read_bag_dataset(tmp_path / "set")
    assert info.value.errors[0].folder == str(bad)
    with pytest.warns(UserWarning, match="cannot read the bag"):
        assert len(read_bag_dataset(tmp_path / "set", on_error="skip")) == 1


def test_without_rosbags_the_error_names_the_extra(monkeypatch, bag_folder):
    import builtins

    real_import = builtins.__import__

    def no_rosbags(name, *args, **kwargs):
        if name.startswith("rosbags"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_rosbags)
    with pytest.raises(RecordingError, match=r'pip install "torchmosaic\[ros\]"') as info:
        read_bag(bag_folder)
    assert isinstance(info.value, ImportError)


def test_the_cli_shows_a_bag_error_without_traceback(bag_folder):
    from torchmosaic.cli import USER_ERRORS, exit_status

    with pytest.raises(USER_ERRORS) as info:
        read_bag(bag_folder, topics={"tactile": {"type": "std_msgs/msg/Float32MultiArray"}})
    assert exit_status(info.value) == 2
    assert "expected std_msgs/msg/Float32MultiArray" in str(info.value)


# ---- any task ------------------------------------------------------------------------------

@pytest.mark.parametrize("version", ["ros2", "ros1"])
def test_a_toy_task_reads_state_and_action_topics_onto_one_clock(version, tmp_path):
    """A 2-D point task: the states from a PointStamped topic at 50 Hz, the actions from a
    Vector3Stamped at 80 Hz starting later; the episode is both, linearly resampled at 20 Hz
    from the later start. Linear signals, so the resampled values are known exactly."""
    t_state = np.arange(0, 101) / 50.0 + 3.0                 # 3.00 .. 5.00 s
    t_action = np.arange(0, 121) / 80.0 + 3.25               # 3.25 .. 4.75 s
    path = tmp_path / ("toy.bag" if version == "ros1" else "toy")
    write_topics(path, {
        "/point": ("geometry_msgs/msg/PointStamped", t_state,
                   {"point.x": 2.0 * t_state, "point.y": 1.0 - t_state}),
        "/cmd": ("geometry_msgs/msg/Vector3Stamped", t_action,
                 {"vector.x": 0.5 * t_action, "vector.y": -3.0 + 0 * t_action}),
    }, version=version)
    task = Task("toy", ("x", "y"), ("vx", "vy"))
    states, actions = read_bag_episode(path, task, rate=20.0, states={
        "x": {"topic": "/point", "field": "point.x", "type": "geometry_msgs/msg/PointStamped"},
        "y": {"topic": "/point", "field": "point.y"}}, actions={
        "vx": {"topic": "/cmd", "field": "vector.x"}, "vy": {"topic": "/cmd", "field": "vector.y"}})
    grid = 3.25 + np.arange(31) / 20.0                       # 3.25 .. 4.75 s
    assert states.shape == (31, 2) and actions.shape == (31, 2)
    np.testing.assert_allclose(states[:, 0], 2.0 * grid, rtol=0, atol=1e-12)
    np.testing.assert_allclose(states[:, 1], 1.0 - grid, rtol=0, atol=1e-12)
    np.testing.assert_allclose(actions[:, 0], 0.5 * grid, rtol=0, atol=1e-12)
    assert torch.equal(actions[:, 1], torch.full((31,), -3.0, dtype=torch.float64))
    assert task.forward_rows([(states, actions)]).shape == (30, task.forward_width)
    with pytest.raises(RecordingError, match=r"missing \['y'\]"):
        read_bag_episode(path, task, rate=20.0, states={"x": {"topic": "/point",
                                                              "field": "point.x"}},
                         actions={"vx": {"topic": "/cmd", "field": "vector.x"},
                                  "vy": {"topic": "/cmd", "field": "vector.y"}})


def test_the_bag_holds_the_documented_messages(bag_folder, recording):
    """Read with rosbags' own reader (not ours): each sensor's topic, type, stamps and fields
    as docs/rosbag.md describes them, so a swap in the topic map that the round trip cannot
    see (writer and reader share it) is caught here."""
    from rosbags.highlevel import AnyReader
    from scipy.spatial.transform import Rotation

    with AnyReader([bag_folder / "b1c3_r1"]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == {"/ft_sensor/wrench": "geometry_msgs/msg/WrenchStamped",
                         "/mocap/cap/pose": "geometry_msgs/msg/PoseStamped",
                         "/mocap/hand/pose": "geometry_msgs/msg/PoseStamped",
                         "/tactile/pressure": "std_msgs/msg/Float64MultiArray"}
        got = {t: [] for t in types}
        for connection, ns, raw in reader.messages():
            got[connection.topic].append((ns, reader.deserialize(raw, connection.msgtype)))
    ft = got["/ft_sensor/wrench"]
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in ft] == \
        [ns for ns, _ in ft] == [round(t * 1e9) for t in recording.ft["time"]]
    assert np.array_equal([m.wrench.torque.z for _, m in ft], recording.ft["torque_z"])
    assert np.array_equal([m.wrench.force.z for _, m in ft], recording.ft["force_z"])
    hand = got["/mocap/hand/pose"]
    for axis in "xyz":
        assert np.array_equal([getattr(m.pose.position, axis) for _, m in hand],
                              recording.mocap[f"hand_{axis}"])
    quats = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                       m.pose.orientation.w] for _, m in got["/mocap/cap/pose"]])
    mats = np.stack([recording.mocap[c] for c in _ROTATION], -1).reshape(-1, 3, 3)
    np.testing.assert_allclose(Rotation.from_quat(quats).as_matrix(), mats, rtol=0,
                               atol=ROTATION_ATOL)
    tactile = got["/tactile/pressure"]
    assert [ns for ns, _ in tactile] == [round(t * 1e9) for t in recording.tactile["time"]]
    assert np.array_equal(np.stack([m.data for _, m in tactile]), np.stack(
        [recording.tactile[c] for c in recording.tactile if c != "time"], -1))
