"""The bottle task's config nodes: ``data`` (the demonstrations and their preprocessing),
``bottle`` (the bottle and cap, :class:`~torchmosaic.data.bottle.Bottle`) and ``robot``
(the MuJoCo evaluation, :class:`~torchmosaic.robot.config.RobotConfig`).

:class:`~torchmosaic.tasks.bottle.BottleTask` declares them in its ``config_nodes``, so the
app's :func:`~torchmosaic.config.config_schema` holds them, and :func:`check_config` is its
share of :func:`~torchmosaic.config.validate`. Nothing here imports torch or MuJoCo.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchmosaic._config import ConfigChecks, ConfigError, MissingPathError
from torchmosaic.data.bottle import Bottle, bottle_from_dict, load_bottle
from torchmosaic.data.recording import DEFAULT_SETUPS, FORMATS, ON_ERROR
from torchmosaic.data.rosbag import DEFAULT_TOPICS
from torchmosaic.robot.config import RobotConfig, robot_config_from_dict

__all__ = ["DataConfig", "DEFAULT_BOTTLE", "BOTTLE_NODES", "check_bottle_keys"]

#: the bottle of ``conf/config.yaml``'s defaults list, which the schema's default loads
DEFAULT_BOTTLE = "b4"

# the allowed values of the str options that only this task's stages read
SOURCES = ("synthetic", "folder")
FEATURE_SCALES = ("physical", "zscore")


@dataclass
class DataConfig:
    """Where the demonstrations come from and how they are preprocessed (paper sec. 4.1-4.2).

    Parameters
    ----------
    source : str
        ``"synthetic"``: run the synthetic demonstrator (cached under ``cache_dir``, keyed by
        the hash of this config); ``"folder"``: read recordings from ``folder``.
    folder : str or None
        Folder of recordings (one sub-folder per demonstration) when ``source="folder"``.
    setups : list of str
        Setups to synthesize (bottle + cap, e.g. ``"b4c3"``).
    repetitions : int
        Repetitions per setup.
    seed : int
        Seed of the synthetic demonstrator.
    rate : float
        Resampling rate (Hz) of the preprocessing: the one rate of the bottle task. The
        mixer's control period is ``1 / rate``, and ``robot.control_rate_hz`` follows it
        (``${data.rate}`` in ``conf/robot/default.yaml``).
    cutoff_hz : float or None
        Low-pass cutoff (Hz); ``None`` keeps the preprocessing's default.
    n_cycles : int
        Turning cycles kept per demonstration.
    heldout_repetitions : list of int
        Repetitions held out for evaluation; the models train on the others. The clustering
        (module discovery) uses every repetition, as the paper does.
    feature_scale : str
        What the clustering divides ``[angle, torque, grip]`` by before soft-DTW:
        ``"physical"`` (fixed physical scales, 2 pi rad, 1 N·m and 500 N:
        :data:`torchmosaic.data.preprocess.DEFAULT_FEATURE_SCALE`) or ``"zscore"`` (each
        channel's standard deviation over all segments). README.md, "Calibration", gives
        the effect on the clustering.
    cache_dir : str
        Cache of synthesized data sets (relative paths are relative to the working directory).
    on_error : str
        ``"raise"`` (fail listing every bad recording) or ``"skip"`` (skip them with a warning).
    accept_out_of_range : bool
        Use recordings whose readings lie outside their channel's physical range (torque in
        N·mm instead of N·m, say) with a warning instead of failing on them.
    format : str
        How the recordings in ``folder`` are stored: ``"csv"`` (``docs/recording-format.md``)
        or ``"rosbag"`` (one ROS 1 / ROS 2 / MCAP bag and a meta.json per demonstration,
        ``docs/rosbag.md``; ``pip install "torchmosaic[ros]"``).
    topics : dict
        The topic map of ``format="rosbag"``: per sensor (``ft``, ``mocap``, ``hand``,
        ``tactile``) its ``topic``, message ``type`` and ``fields`` (recording column ->
        dotted field path); :data:`torchmosaic.data.rosbag.DEFAULT_TOPICS` by default.
    """

    source: str = field(default="synthetic", metadata={"choices": SOURCES})
    folder: str | None = None
    setups: list[str] = field(default_factory=lambda: list(DEFAULT_SETUPS))
    repetitions: int = 3
    seed: int = 0
    rate: float = 100.0
    cutoff_hz: float | None = None
    n_cycles: int = 4
    heldout_repetitions: list[int] = field(default_factory=lambda: [3])
    feature_scale: str = field(default="physical", metadata={"choices": FEATURE_SCALES})
    cache_dir: str = "outputs/.cache"
    on_error: str = field(default="raise", metadata={"choices": ON_ERROR})
    accept_out_of_range: bool = False
    format: str = field(default="csv", metadata={"choices": FORMATS})
    topics: dict[str, Any] = field(default_factory=lambda: copy.deepcopy(DEFAULT_TOPICS))


def _default_bottle() -> Bottle:
    return load_bottle(DEFAULT_BOTTLE)


#: the nodes of the app's config that the bottle task owns: node -> schema (or factory)
BOTTLE_NODES = {"data": DataConfig, "bottle": _default_bottle, "robot": RobotConfig}


def check_bottle_keys(check: ConfigChecks, active: bool) -> None:
    """The bottle's share of :func:`torchmosaic.config.validate`: the ``data``, ``bottle`` and
    ``robot`` nodes; with ``active`` (``task.name=bottle``), also that the robot runs the
    models at the rate of their demonstrations."""
    fail, number, positive, integer = check.fail, check.number, check.positive, check.integer
    topics = check.get("data.topics") or {}
    unknown = sorted(set(topics) - set(DEFAULT_TOPICS))
    if unknown:
        fail("data.topics", f"names unknown sensor(s) {unknown}; the sensors are "
             f"{sorted(DEFAULT_TOPICS)}", "set data.topics.<sensor>.topic=<topic>")
    for sensor, entry in topics.items():
        for name in set(entry or {}) - set(DEFAULT_TOPICS[sensor]):
            close = difflib.get_close_matches(name, list(DEFAULT_TOPICS[sensor]), n=1)
            key = f"data.topics.{sensor}.{close[0] if close else 'topic'}"
            raise ConfigError(
                f"config key 'data.topics.{sensor}.{name}' is unknown: a sensor of the topic "
                f"map has the keys {sorted(DEFAULT_TOPICS[sensor])}", key=key,
                fix=f"{key}=<value>")
    if check.get("data.source") == "folder" and not check.get("data.folder"):
        fail("data.folder", "is required when data.source=folder",
             "set data.folder=<folder of recordings>")
    if not list(check.get("data.setups")):
        fail("data.setups", "must name at least one setup", "set data.setups=[b1c3,b4c3]")
    integer("data.repetitions", 2)
    integer("data.n_cycles", 1)
    positive("data.rate")
    if check.get("data.cutoff_hz") is not None:
        positive("data.cutoff_hz")
        if number("data.cutoff_hz") >= number("data.rate") / 2:
            fail("data.cutoff_hz", "must be below the Nyquist frequency data.rate / 2",
                 "lower data.cutoff_hz")
    held = list(check.get("data.heldout_repetitions"))
    reps = check.get("data.repetitions")
    if not held or any(not isinstance(r, int) or r < 1 or r > reps for r in held) \
            or len(set(held)) >= reps:
        fail("data.heldout_repetitions",
             f"must be a non-empty list of repetitions in 1..{reps} that leaves at least one "
             "for training", "set data.heldout_repetitions=[3]")
    # bottle: Bottle's own checks
    bottle = check.get("bottle")
    try:
        bottle_from_dict(dataclasses.asdict(bottle) if isinstance(bottle, Bottle)
                         else dict(bottle), source="config group 'bottle'")
    except ValueError as error:
        # Bottle's messages name the field they are about
        found = re.search(r"field '(\w+)'", str(error))
        key = f"bottle.{found.group(1)}" if found else "bottle"
        where = f"config key {key!r}" if found else "config group 'bottle'"
        raise ConfigError(f"{where}: {error}", key=key,
                          fix=f"{key}=<a valid value> (the bottles: conf/bottle/*.yaml)"
                          ) from None
    # robot: RobotConfig validates itself
    robot = check.get("robot")
    try:
        robot = robot_config_from_dict(robot if isinstance(robot, RobotConfig) else dict(robot))
    except ValueError as error:
        # the robot schema's messages start with the key they are about
        found = re.search(r"\brobot\.\w+", str(error))
        key = found.group(0) if found else "robot"
        raise ConfigError(f"config group 'robot': {error}", key=key,
                          fix=f"{key}=<a valid value> (defaults: conf/robot/default.yaml)"
                          ) from None
    if active and robot.control_rate_hz != number("data.rate"):
        # one rate: the robot runs the models at the rate they were trained at
        raise ConfigError(
            f"config key 'robot.control_rate_hz': the controller runs the models at the rate "
            f"of their demonstrations, data.rate (got {robot.control_rate_hz:g} Hz and "
            f"data.rate={number('data.rate'):g} Hz)", key="robot.control_rate_hz",
            fix="on the command line set data.rate=<Hz> alone: robot.control_rate_hz follows "
                "it (${data.rate} in conf/robot/default.yaml); in a Config built in Python, "
                "give robot.control_rate_hz the value of data.rate")
    if robot.model_path is not None and not Path(robot.model_path).is_file():
        raise MissingPathError(
            f"config key 'robot.model_path': no MJCF file at {robot.model_path} (relative "
            f"paths start at the working folder, {Path.cwd()})", key="robot.model_path",
            fix="robot.model_path=<an existing MJCF .xml file>, or robot.model_path=null for "
                "the shipped arm (assets/iiwa14.xml)")
