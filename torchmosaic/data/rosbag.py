"""Recordings as ROS bags: ROS 1 ``.bag``, ROS 2 (sqlite3 or MCAP) in, the same pipeline after.

A demonstration stored as a bag is a folder, as in the CSV format
(``docs/recording-format.md``), that holds the bag and a sidecar ``meta.json``::

    DATASET/
      b2c3_r1/
        meta.json     the same meta.json as the CSV format's
        b2c3_r1/      the bag: a ROS 2 bag folder (metadata.yaml + .db3 or .mcap),
                      or a ROS 1 file b2c3_r1.bag, or a single .mcap file
        truth.csv     optional, synthetic data only; the pipeline never reads it

A topic map (:data:`DEFAULT_TOPICS`, ``data.topics`` in the app) names, per sensor, the
topic, its message type and the message fields that become each recording column:

- ``ft``: ``geometry_msgs/msg/WrenchStamped``, ``wrench.torque.z`` -> ``torque_z`` and
  ``wrench.force.z`` -> ``force_z``;
- ``mocap``: ``geometry_msgs/msg/PoseStamped`` of the cap, its ``pose.orientation``
  (a quaternion) -> the rotation matrix ``r00`` .. ``r22``;
- ``hand``: ``geometry_msgs/msg/PoseStamped`` of the hand, ``pose.position.x/y/z`` ->
  ``hand_x/y/z``; its frames are joined with the cap's on equal stamps (a motion-capture
  system stamps every rigid body of a frame alike), so a frame with either body occluded is
  dropped, as the CSV format asks;
- ``tactile``: ``std_msgs/msg/Float64MultiArray``, ``data`` -> one value per patch, in the
  order of ``columns`` (default :data:`~torchmosaic.data.recording.TACTILE_COLUMNS`).

A message's time is its ``header.stamp``; a message without a header (the multi-arrays) has
the bag's log time. Preprocessing (sec. 4.2, tap-pulse synchronisation included) then runs
unchanged on the :class:`~torchmosaic.data.recording.Recording`.

:func:`read_bag_episode` is the generic form for any :class:`~torchmosaic.task.Task`:
state and action channels, each a topic and a dotted field path, resampled onto one clock.

The ``rosbags`` library is the optional extra ``pip install "torchmosaic[ros]"``; it is
imported only when a bag is read or written.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from torchmosaic._io import atomic_write_json

from .recording import (
    FT_COLUMNS,
    MOCAP_COLUMNS,
    TACTILE_COLUMNS,
    TRUTH_COLUMNS,
    Recording,
    RecordingError,
    _read_csv,
    _read_meta,
    _write_csv,
    read_folders,
    write_dataset,
)

__all__ = ["DEFAULT_TOPICS", "BAG_VERSIONS", "RosbagUnavailableError", "write_bag",
           "read_bag", "read_bag_dataset", "write_bag_dataset", "write_topics",
           "read_bag_episode"]

#: sensor -> its topic, message type and fields (column -> dotted path into the message).
#: ``mocap``'s field ``rotation`` is a quaternion (-> r00..r22), ``tactile``'s ``pressures``
#: an array (-> ``columns``, null for :data:`TACTILE_COLUMNS`); every other field a number.
DEFAULT_TOPICS = {
    "ft": {"topic": "/ft_sensor/wrench", "type": "geometry_msgs/msg/WrenchStamped",
           "fields": {"torque_z": "wrench.torque.z", "force_z": "wrench.force.z"}},
    "mocap": {"topic": "/mocap/cap/pose", "type": "geometry_msgs/msg/PoseStamped",
              "fields": {"rotation": "pose.orientation"}},
    "hand": {"topic": "/mocap/hand/pose", "type": "geometry_msgs/msg/PoseStamped",
             "fields": {"hand_x": "pose.position.x", "hand_y": "pose.position.y",
                        "hand_z": "pose.position.z"}},
    "tactile": {"topic": "/tactile/pressure", "type": "std_msgs/msg/Float64MultiArray",
                "fields": {"pressures": "data"}, "columns": None},
}
#: what :func:`write_bag` writes: ``"ros2"`` (sqlite3 storage), ``"ros2-mcap"``, ``"ros1"``
BAG_VERSIONS = ("ros2", "ros2-mcap", "ros1")
_INSTALL = 'pip install "torchmosaic[ros]"'
_BYTE_TYPES = {"byte": "uint8", "char": "uint8", "octet": "uint8"}
_ROTATION = tuple(f"r{i}{j}" for i in range(3) for j in range(3))


class RosbagUnavailableError(RecordingError, ImportError):
    """The optional ``rosbags`` library is not installed."""


def _rosbags():
    """The parts of ``rosbags`` used here, imported on first use."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise RosbagUnavailableError(
            f"reading or writing ROS bags needs the rosbags library: {_INSTALL}",
            fix=_INSTALL) from None
    return {"AnyReader": AnyReader, "AnyReaderError": AnyReaderError, "Writer1": Writer1,
            "Writer2": Writer2, "StoragePlugin": StoragePlugin, "Stores": Stores,
            "get_typestore": get_typestore}


def _topics(topics) -> dict:
    """The topic map: :data:`DEFAULT_TOPICS` with ``topics`` (a partial map) merged over it."""
    merged = copy.deepcopy(DEFAULT_TOPICS)
    for sensor, entry in dict(topics or {}).items():
        if sensor not in merged:
            raise RecordingError(f"the topic map names an unknown sensor {sensor!r}; the "
                                 f"sensors are {sorted(merged)}", column=sensor)
        for key, value in dict(entry or {}).items():
            if key not in merged[sensor]:
                raise RecordingError(f"the topic map's sensor {sensor!r} has no key {key!r}; "
                                     f"its keys are {sorted(merged[sensor])}", column=key)
            merged[sensor][key] = dict(value) if key == "fields" else value
    return merged


def _short(msgtype: str) -> str:
    """``geometry_msgs/msg/Pose`` and ROS 1's ``geometry_msgs/Pose`` compare equal."""
    return str(msgtype).replace("/msg/", "/")


# ---- writing ---------------------------------------------------------------------------

def _message(ts, msgtype: str, values: Mapping):
    """A message of ``msgtype`` with the nested ``values`` set and every other field zero."""
    from rosbags.typesys.base import Nodetype

    if msgtype not in ts.fielddefs:
        raise RecordingError(f"unknown message type {msgtype!r}; the type store knows e.g. "
                             f"{sorted(ts.fielddefs)[:5]} ...", column=msgtype)
    kwargs = {}
    for name, (kind, detail) in ts.fielddefs[msgtype][1]:
        given = values.get(name)
        if kind == Nodetype.NAME:
            kwargs[name] = _message(ts, detail, given or {})
        elif kind == Nodetype.BASE:
            base = detail[0]
            default = "" if base == "string" else False if base == "bool" else 0
            kwargs[name] = default if given is None else given
        elif kind in (Nodetype.SEQUENCE, Nodetype.ARRAY):
            (inner_kind, inner), length = detail
            if inner_kind == Nodetype.BASE and inner[0] not in ("string", "bool"):
                dtype = _BYTE_TYPES.get(inner[0], inner[0])
                kwargs[name] = np.asarray([] if given is None else given, dtype=dtype)
            else:
                kwargs[name] = list(given or [])
        else:  # pragma: no cover - the stores' types hold no other kinds
            raise RecordingError(f"cannot build field {name!r} of {msgtype!r}")
    return ts.types[msgtype](**kwargs)


def _nested(fields: Mapping[str, object]) -> dict:
    """``{"wrench.torque.z": 1.0}`` -> ``{"wrench": {"torque": {"z": 1.0}}}``."""
    out: dict = {}
    for path, value in fields.items():
        *heads, last = path.split(".")
        node = out
        for head in heads:
            node = node.setdefault(head, {})
        node[last] = value
    return out


def _stamp(ns: int) -> dict:
    sec, nanosec = divmod(int(ns), 10**9)
    return {"sec": sec, "nanosec": nanosec}


def _nanoseconds(times, where: str) -> np.ndarray:
    """Seconds -> integer nanoseconds (what a stamp holds)."""
    times = np.asarray(times, dtype=np.float64)
    if times.size and (not np.all(np.isfinite(times)) or times.min() < 0):
        raise RecordingError(f"{where}: a bag's stamps are nanoseconds >= 0; the times must "
                             "be finite and >= 0 s (shift the clock)", column="time")
    return np.rint(times * 1e9).astype(np.int64)


def write_topics(path, streams: Mapping[str, tuple], *, version: str = "ros2") -> Path:
    """Write message streams into a new bag at ``path``, atomically.

    Parameters
    ----------
    path : path-like
        The bag: a folder for ROS 2 (``version="ros2"``, sqlite3 storage), a ``.mcap``-storage
        folder (``"ros2-mcap"``) or a ``.bag`` file (``"ros1"``). It is replaced if it exists.
    streams : dict topic -> (msgtype, times, fields)
        ``times`` : ndarray, shape (N,), seconds >= 0 (the log time and, for a type with a
        ``header``, its stamp); ``fields`` : dict of dotted field path -> values, shape (N,)
        or (N, K) for an array field.
    version : {"ros2", "ros2-mcap", "ros1"}

    Returns
    -------
    Path
    """
    rb = _rosbags()
    if version not in BAG_VERSIONS:
        raise RecordingError(f"unknown bag version {version!r}; choose one of "
                             f"{list(BAG_VERSIONS)}", column="version")
    path = Path(path)
    ros1 = version == "ros1"
    ts = rb["get_typestore"](rb["Stores"].ROS1_NOETIC if ros1 else rb["Stores"].ROS2_HUMBLE)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        target = tmp / path.name
        if ros1:
            writer = rb["Writer1"](target)
        else:
            plugin = rb["StoragePlugin"].MCAP if version == "ros2-mcap" else \
                rb["StoragePlugin"].SQLITE3
            writer = rb["Writer2"](target, version=9, storage_plugin=plugin)
        serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
        with writer:
            queue = []
            for topic, (msgtype, times, fields) in streams.items():
                connection = writer.add_connection(topic, msgtype, typestore=ts)
                stamps = _nanoseconds(times, f"topic {topic}")
                columns = {k: np.asarray(v) for k, v in fields.items()}
                stamped = any(name == "header" for name, _ in ts.fielddefs[msgtype][1])
                for i, ns in enumerate(stamps):
                    values = {k: float(v[i]) if v.ndim == 1 else v[i] for k, v in columns.items()}
                    if stamped:
                        values["header.stamp"] = _stamp(ns)
                    message = _message(ts, msgtype, _nested(values))
                    queue.append((int(ns), connection, serialize(message, msgtype)))
            for ns, connection, data in sorted(queue, key=lambda item: item[0]):
                writer.write(connection, ns, data)
        _replace(target, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def _replace(source: Path, target: Path) -> None:
    """Move ``source`` onto ``target`` (a file or a folder), replacing what is there."""
    if target.is_dir() and not target.is_symlink():
        trash = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp",
                                      dir=target.parent))
        os.replace(target, trash / target.name)
        os.replace(source, target)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(source, target)


def _bag_name(folder: Path, version: str) -> str:
    return folder.name + (".bag" if version == "ros1" else "")


def _quaternions(table: dict) -> np.ndarray:
    """The rotation columns r00..r22 as unit quaternions (x, y, z, w), shape (N, 4)."""
    from scipy.spatial.transform import Rotation

    mats = np.stack([np.asarray(table[c], dtype=np.float64) for c in _ROTATION], -1)
    return Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_quat()


def _matrices(quats: np.ndarray) -> dict:
    """Unit quaternions (x, y, z, w), shape (N, 4) -> the columns r00..r22."""
    from scipy.spatial.transform import Rotation

    mats = Rotation.from_quat(quats).as_matrix().reshape(-1, 9)
    return {c: mats[:, k].copy() for k, c in enumerate(_ROTATION)}


def write_bag(rec: Recording, folder, *, topics=None, version: str = "ros2") -> Path:
    """Write one recording as a bag plus its sidecar ``meta.json`` into ``folder``.

    Parameters
    ----------
    rec : Recording
    folder : path-like
        The demonstration's folder (created if needed); the bag is ``folder/<folder name>``
        (``.bag`` for ROS 1), then ``truth.csv`` if the recording has one, then ``meta.json``
        last (a folder with meta.json is complete). Each is written atomically.
    topics : dict, optional
        A topic map (partial maps are merged over :data:`DEFAULT_TOPICS`).
    version : {"ros2", "ros2-mcap", "ros1"}

    Returns
    -------
    Path
        The folder.
    """
    topics = _topics(topics)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    columns = list(topics["tactile"]["columns"] or TACTILE_COLUMNS)
    missing = [c for c in columns if c not in rec.tactile]
    if missing:
        raise RecordingError(f"the tactile channel lacks the column(s) {missing} that the "
                             "topic map's tactile columns name", folder=rec.name,
                             file="tactile.csv", column=missing[0])

    def fields(sensor: str, values: dict) -> dict:
        return {topics[sensor]["fields"][k]: v for k, v in values.items()}

    mocap = rec.mocap
    quat = _quaternions(mocap)  # (N, 4): x, y, z, w
    rotation = topics["mocap"]["fields"]["rotation"]
    cap = {f"{rotation}.{axis}": quat[:, k] for k, axis in enumerate("xyzw")}
    hand = fields("hand", {k: mocap[k] for k in ("hand_x", "hand_y", "hand_z")})
    streams = {
        topics["ft"]["topic"]: (topics["ft"]["type"], rec.ft["time"], fields(
            "ft", {k: rec.ft[k] for k in ("torque_z", "force_z")})),
        topics["mocap"]["topic"]: (topics["mocap"]["type"], mocap["time"], cap),
        topics["tactile"]["topic"]: (topics["tactile"]["type"], rec.tactile["time"], fields(
            "tactile", {"pressures": np.stack([rec.tactile[c] for c in columns], -1)})),
    }
    if topics["hand"]["topic"] == topics["mocap"]["topic"]:  # one message holds both
        cap.update(hand)
    else:
        streams[topics["hand"]["topic"]] = (topics["hand"]["type"], mocap["time"], hand)
    write_topics(folder / _bag_name(folder, version), streams, version=version)
    if rec.truth is not None:
        _write_csv(folder / "truth.csv", rec.truth)
    atomic_write_json(folder / "meta.json", rec.meta)
    return folder


def write_bag_dataset(recordings, folder, *, topics=None, version: str = "ros2",
                      progress: bool = False) -> list[Path]:
    """:func:`write_bag` for each recording into ``folder/<setup>_r<repetition>/``."""
    return write_dataset(recordings, folder, progress=progress, write_one=lambda rec, sub:
                         write_bag(rec, sub, topics=topics, version=version))


# ---- reading ---------------------------------------------------------------------------

def _find_bag(folder: Path) -> Path:
    """The one bag inside a demonstration folder."""
    found = sorted(p for p in folder.iterdir() if not p.name.startswith(".") and (
        (p.is_dir() and (p / "metadata.yaml").is_file())
        or (p.is_file() and p.suffix in (".bag", ".mcap"))))
    if len(found) != 1:
        listing = sorted(p.name for p in folder.iterdir())
        raise RecordingError(
            f"{'no' if not found else len(found)} bag(s) found, need exactly one: a ROS 2 bag "
            "folder (with metadata.yaml), a ROS 1 .bag file or an .mcap file; the folder "
            f"holds {listing}", folder=folder,
            fix="put one bag and its meta.json into each demonstration folder")
    return found[0]


class _Bag:
    """An open bag: its topics and their messages, with errors that name the bag."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._rb = _rosbags()
        if not self.path.exists():
            raise RecordingError("the bag does not exist", file=str(self.path))

    def __enter__(self):
        try:
            self.reader = self._rb["AnyReader"]([self.path])
            self.reader.open()
        except Exception as error:  # rosbags' own errors for an unreadable file
            raise RecordingError(f"cannot read the bag: {type(error).__name__}: {error}; is "
                                 "it a complete ROS 1 .bag, ROS 2 bag folder or .mcap file?",
                                 file=str(self.path)) from None
        return self

    def __exit__(self, *exc):
        self.reader.close()

    def topics(self) -> dict[str, str]:
        """topic -> message type (ROS 2 spelling)."""
        return {c.topic: c.msgtype for c in self.reader.connections}

    def messages(self, topic: str, msgtype: str | None):
        """``(log time ns, message)`` of ``topic``, checking that it exists and its type."""
        found = self.topics()
        if topic not in found:
            raise RecordingError(
                f"topic {topic!r} is not in the bag; it has the topics "
                + ", ".join(f"{t} ({m})" for t, m in sorted(found.items())),
                file=str(self.path), column=topic,
                fix="name the right topic in the topic map (data.topics)")
        if msgtype is not None and _short(found[topic]) != _short(msgtype):
            raise RecordingError(
                f"topic {topic!r} has message type {found[topic]}, expected {msgtype}",
                file=str(self.path), column=topic,
                fix=f"set the topic map's type to {found[topic]} or name another topic")
        connections = [c for c in self.reader.connections if c.topic == topic]
        try:
            for connection, ns, raw in self.reader.messages(connections=connections):
                yield ns, self.reader.deserialize(raw, connection.msgtype)
        except self._rb["AnyReaderError"] as error:
            raise RecordingError(f"cannot decode a message of {topic!r}: {error}",
                                 file=str(self.path), column=topic) from None


def _field(message, path: str, *, bag: Path, topic: str):
    """The value at the dotted ``path`` of a message."""
    value = message
    for depth, name in enumerate(path.split(".")):
        if not dataclasses.is_dataclass(value) or not hasattr(value, name):
            kind = getattr(value, "__msgtype__", type(value).__name__)
            names = [f.name for f in dataclasses.fields(value) if f.name != "__msgtype__"] \
                if dataclasses.is_dataclass(value) else []
            where = ".".join(path.split(".")[:depth]) or "the message"
            raise RecordingError(
                f"field {path!r}: {where} ({kind}) has no field {name!r}; its fields are "
                f"{names}", file=str(bag), column=topic,
                fix="name an existing field path in the topic map")
        value = getattr(value, name)
    return value


def _stamps_and_values(bag: _Bag, topic: str, msgtype, paths: Sequence[str]):
    """Time stamps (ns) and, per path, the list of values of every message of a topic."""
    stamps, columns = [], {p: [] for p in paths}
    for log_ns, message in bag.messages(topic, msgtype):
        header = getattr(message, "header", None)
        stamp = getattr(header, "stamp", None)
        stamps.append(log_ns if stamp is None else stamp.sec * 10**9 + stamp.nanosec)
        for p in paths:
            columns[p].append(_field(message, p, bag=bag.path, topic=topic))
    if not stamps:
        raise RecordingError(f"topic {topic!r} has no messages", file=str(bag.path),
                             column=topic)
    return np.asarray(stamps, dtype=np.int64), columns


def _seconds(ns: np.ndarray) -> np.ndarray:
    # exact for the stamps below 2**53 ns (104 days); a stamp on a microsecond grid, as
    # the synthetic clocks are, comes back as the same float64 as the CSV's value
    return ns / 1e9


def _numbers(values, path: str, topic: str, bag: Path) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordingError(f"field {path!r} is not a number (got {type(values[0]).__name__})",
                             file=str(bag), column=topic,
                             fix="name a numeric field path in the topic map") from None


def read_bag(folder, *, topics=None) -> Recording:
    """Read one demonstration folder written by :func:`write_bag` or by a rig.

    Parameters
    ----------
    folder : path-like
        Holds ``meta.json`` and exactly one bag (see the module docstring).
    topics : dict, optional
        A topic map, merged over :data:`DEFAULT_TOPICS`.

    Raises
    ------
    RecordingError
        Naming the folder or bag and the topic: a missing topic (listing those in the bag),
        a wrong message type (the expected and the found one), a missing field (listing the
        message's fields), an unreadable bag.
    """
    topics = _topics(topics)
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError("not a folder", folder=folder)
    meta = _read_meta(folder)
    path = _find_bag(folder)
    columns = list(topics["tactile"]["columns"] or TACTILE_COLUMNS)
    with _Bag(path) as bag:
        ft = _numeric_table(bag, topics["ft"])
        spec = topics["mocap"]
        rotation = spec["fields"]["rotation"]
        cap_ns, cap = _stamps_and_values(bag, spec["topic"], spec["type"], [rotation])
        quats = np.asarray([[q.x, q.y, q.z, q.w] for q in cap[rotation]], dtype=np.float64)
        hand = _numeric_table(bag, topics["hand"], seconds=False)
        common, i_cap, i_hand = np.intersect1d(cap_ns, hand.pop("time"),
                                               assume_unique=True, return_indices=True)
        if common.size == 0:
            raise RecordingError(
                f"the cap poses ({spec['topic']}) and the hand poses "
                f"({topics['hand']['topic']}) share no time stamp; a motion-capture frame "
                "stamps every body alike", file=str(path), column=topics["hand"]["topic"])
        mocap = {"time": _seconds(common), **_matrices(quats[i_cap])}
        mocap.update({k: v[i_hand] for k, v in hand.items()})
        mocap = {c: mocap[c] for c in MOCAP_COLUMNS}
        spec = topics["tactile"]
        field = spec["fields"]["pressures"]
        ns, values = _stamps_and_values(bag, spec["topic"], spec["type"], [field])
        widths = {len(v) for v in values[field]}
        if widths != {len(columns)}:
            raise RecordingError(
                f"field {field!r} holds {sorted(widths)} value(s) per message, the topic map "
                f"names {len(columns)} tactile columns", file=str(path), column=spec["topic"],
                fix="set the topic map's tactile columns to the patch names, in order")
        pressures = np.asarray(values[field], dtype=np.float64)
        tactile = {"time": _seconds(ns), **{c: pressures[:, k].copy()
                                            for k, c in enumerate(columns)}}
    truth = None
    if (folder / "truth.csv").is_file():
        truth = _read_csv(folder, "truth.csv", TRUTH_COLUMNS)
    return Recording(meta=meta, ft={c: ft[c] for c in FT_COLUMNS}, mocap=mocap,
                     tactile=tactile, truth=truth, source=str(folder))


def _numeric_table(bag: _Bag, spec: Mapping, *, seconds: bool = True) -> dict:
    """``{"time": ..., column: values}`` of a topic whose fields are all numbers."""
    paths = dict(spec["fields"])
    ns, values = _stamps_and_values(bag, spec["topic"], spec["type"], list(paths.values()))
    table = {"time": _seconds(ns) if seconds else ns}
    for column, path in paths.items():
        table[column] = _numbers(values[path], path, spec["topic"], bag.path)
    return table


def read_bag_dataset(folder, *, topics=None, on_error: str = "raise",
                     progress: bool = False) -> list[Recording]:
    """Read every demonstration folder (each subfolder) of a bag data set, in sorted order.

    Parameters
    ----------
    folder : path-like
    topics : dict, optional
        A topic map, merged over :data:`DEFAULT_TOPICS`.
    on_error : {"raise", "skip"}
        As :func:`~torchmosaic.data.recording.read_dataset`: fail once listing every bad
        recording, or leave them out with a warning each.
    """
    return read_folders(folder, lambda sub: read_bag(sub, topics=topics), on_error=on_error,
                        progress=progress)


# ---- any task --------------------------------------------------------------------------

def read_bag_episode(path, task, *, states: Mapping, actions: Mapping, rate: float):
    """One episode of any :class:`~torchmosaic.task.Task` from a bag.

    Each channel is a topic and a dotted field path into its messages (``{"topic":
    "/ft/wrench", "field": "wrench.torque.z", "type": optional}``); every channel is
    linearly resampled at ``rate`` onto one clock, from the latest first message to the
    earliest last one (the stamps, else the log times, in seconds).

    Parameters
    ----------
    path : path-like
        A ROS 1 ``.bag``, a ROS 2 bag folder or an ``.mcap`` file.
    task : Task
    states, actions : dict channel name -> {"topic", "field"[, "type"]}
        One entry per :attr:`Task.state_names` / :attr:`Task.action_names`.
    rate : float
        Samples per second of the episode.

    Returns
    -------
    states : Tensor, shape (T, d_s)
    actions : Tensor, shape (T, d_a)
    """
    path = Path(path)
    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    specs = {}
    for names, given, what in ((task.state_names, states, "states"),
                               (task.action_names, actions, "actions")):
        unknown = sorted(set(given) - set(names))
        missing = [n for n in names if n not in given]
        if missing or unknown:
            raise RecordingError(
                f"{what} must map each of task {task.name!r}'s channels {list(names)} to a "
                f"topic and field; missing {missing}, unknown {unknown}", file=str(path))
        specs.update({n: dict(given[n]) for n in names})
    with _Bag(path) as bag:
        by_topic: dict[str, list[str]] = {}
        for name, spec in specs.items():
            by_topic.setdefault(spec["topic"], []).append(name)
        streams = {}
        for topic, names in by_topic.items():
            types = {specs[n].get("type") for n in names} - {None}
            ns, values = _stamps_and_values(bag, topic, types.pop() if types else None,
                                            [specs[n]["field"] for n in names])
            for n in names:
                streams[n] = (_seconds(ns), _numbers(values[specs[n]["field"]],
                                                     specs[n]["field"], topic, path))
    start = max(t[0] for t, _ in streams.values())
    stop = min(t[-1] for t, _ in streams.values())
    grid = start + np.arange(int(np.floor((stop - start) * rate + 1e-9)) + 1) / rate
    columns = {n: np.interp(grid, t, v) for n, (t, v) in streams.items()}
    return task.episode(np.stack([columns[n] for n in task.state_names], -1),
                        np.stack([columns[n] for n in task.action_names], -1),
                        name=str(path))
