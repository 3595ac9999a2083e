"""The robot evaluation (paper sec. 4.4-4.5) from plain arguments.

:func:`run_robot_evaluation` runs MOSAIC and the baselines (single module, hard switching, a
fixed torque ramp tuned on b2c3, the synthetic demonstrator) on the same randomized episodes
of the MuJoCo iiwa scene and writes, into ``<run_dir>/robot/``:

- ``episodes.json``: every episode's outcome and parameters;
- ``trace_<controller>_<i>.png``: angle, true angle, torque, grip and responsibilities
  against time (the style of the paper's Figs. 10-13), and ``comparison.png``; the same
  figures go to TensorBoard when a writer is given;
- ``episode_<controller>_0.mp4`` when ``robot.render`` is true (offscreen, ``MUJOCO_GL=egl``).

It takes a checkpoint, a :class:`~torchmosaic.robot.config.RobotConfig` and a
:class:`~torchmosaic.data.bottle.Bottle`, not a Hydra config: ``python -m torchmosaic.evaluate``
and ``python -m torchmosaic.train`` (``robot.evaluate=true``) both call it.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")      # offscreen rendering (render=true)

import numpy as np  # noqa: E402

from torchmosaic._io import atomic_write_json, write_png  # noqa: E402
from torchmosaic.data.bottle import Bottle, load_bottle  # noqa: E402
from torchmosaic.data.preprocess import DEFAULT_FEATURE_SCALE  # noqa: E402
from torchmosaic.robot.config import RobotConfig, check_control_rate  # noqa: E402

__all__ = ["run_robot_evaluation", "summarize", "run_human", "bottle_record",
           "success_versus_seal", "DEFAULT_CYCLE_ANGLE", "evaluate_checkpoint",
           "SEAL_FACTORS"]

log = logging.getLogger("torchmosaic")

#: Turning angle per cycle (rad) when neither the config nor the checkpoint gives one.
DEFAULT_CYCLE_ANGLE = 1.6
#: Seal torques of the success-versus-seal curve, as factors of the bottle's nominal seal.
SEAL_FACTORS = (0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4)


def summarize(results: list) -> dict:
    """Aggregate the episodes of one controller into its metrics.json entry.

    Parameters
    ----------
    results : list of EpisodeResult
    """
    n = len(results)
    opened = [r for r in results if r.success]
    reasons = collections.Counter(r.reason for r in results if not r.success)
    peak_tau = np.array([r.peak_joint_torques for r in results]) if results else np.zeros((0, 7))
    clamps = {"joints": [0] * 7, "grip": 0, "cap_torque": 0, "negative_torque": 0, "total": 0}
    for r in results:
        for key in ("grip", "cap_torque", "negative_torque", "total"):
            clamps[key] += int(r.clamps.get(key, 0))
        for j, count in enumerate(r.clamps.get("joints", [0] * 7)):
            clamps["joints"][j] += int(count)

    def mean(values):
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    from torchmosaic.robot.metrics import grip_statistics, tracking, turn_profile

    turns = [t for r in results for t in r.turns]
    profiles = [turn_profile(t) for t in turns if len(t["s"])]
    return {
        "success_rate": len(opened) / n if n else 0.0,
        "detected_rate": sum(r.detected for r in results) / n if n else 0.0,
        "successes": len(opened),
        "cycles_to_open": mean([r.cycles for r in opened]),
        "cycles": [int(r.cycles) for r in results],
        "time_to_open": mean([r.time_to_open for r in opened]),
        "peak_joint_torques": [float(v) for v in peak_tau.max(axis=0)] if n else [0.0] * 7,
        "peak_grip": float(max((r.peak_grip for r in results), default=0.0)),
        "mean_peak_grip": mean([r.peak_grip for r in results]),
        "peak_grip_measured": float(max((r.peak_grip_measured for r in results), default=0.0)),
        "slip_events": int(sum(r.slip_events for r in results)),
        "mean_slip_events": mean([r.slip_events for r in results]),
        "total_slip": float(sum(r.total_slip for r in results)),
        "clamps": clamps,
        "failure_reasons": dict(reasons),
        "real_time_factor": _rtf(results),
        "tracking": tracking(turns),
        **{f"turning_{k}": v for k, v in grip_statistics(profiles, 0.01).items()},
    }


def _nanmean(values) -> float | None:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(values)) if values else None


def run_human(specs, robot: RobotConfig) -> dict:
    """The demonstrator on each episode's (randomized) bottle: the reference strategy.

    Returns
    -------
    dict
        ``{"summary": metrics.json entry, "profiles": per run, per cycle (T, 3) arrays}``.
    """
    from torchmosaic.data.bottle import CAPS
    from torchmosaic.data.synthesize import demonstrate
    from torchmosaic.robot.metrics import grip_statistics, human_profile

    cap = CAPS[robot.cap]
    profiles, opened, cycles, times = [], [], [], []
    for spec in specs:
        runs, ok = demonstrate(spec.bottle, cap, np.random.default_rng(spec.noise_seed),
                               max_cycles=robot.max_cycles)
        profiles.append([human_profile(c, robot.control_rate_hz) for c in runs])
        opened.append(ok)
        cycles.append(len(runs))
        times.append(runs[-1].start + runs[-1].duration if runs else None)
    n = len(specs)
    flat = [p for run in profiles for p in run]
    summary = {
        "success_rate": sum(opened) / n if n else 0.0,
        "successes": int(sum(opened)),
        "cycles_to_open": _nanmean([c for c, ok in zip(cycles, opened) if ok]),
        "cycles": cycles,
        "time_to_open": _nanmean([t for t, ok in zip(times, opened) if ok]),
        "failure_reasons": {"max_cycles": n - int(sum(opened))} if n - sum(opened) else {},
        "slip_events": None,
        "tracking": None,
        **{f"turning_{k}": v for k, v in
           grip_statistics(flat, 1.0 / robot.control_rate_hz).items()},
        "note": "the synthetic demonstrator (torchmosaic.data.synthesize.demonstrate) on the "
                "same randomized bottles; time includes its reach and release",
    }
    return {"summary": summary, "profiles": profiles}


def robot_arguments(config: dict) -> dict:
    """The keyword arguments of :func:`run_robot_evaluation` (all but ``checkpoint``,
    ``run_dir`` and ``writer``) from a run config as plain containers.

    Parameters
    ----------
    config : dict
        Keys ``robot``, ``bottle``, ``episodes`` (default 20), ``seed`` (0) and ``render``
        (``True`` turns on ``robot.render``).

    Returns
    -------
    dict
        ``{"robot": RobotConfig, "bottle": Bottle, "episodes": int, "seed": int}``.
    """
    from torchmosaic.data.bottle import bottle_from_dict
    from torchmosaic.robot.config import robot_config_from_dict

    robot = robot_config_from_dict(dict(config.get("robot") or {}))
    if bool(config.get("render", False)) and not robot.render:
        robot = dataclasses.replace(robot, render=True)
    bottle = bottle_from_dict(dict(config["bottle"]), source="config key 'bottle'")
    return {"robot": robot, "bottle": bottle, "episodes": int(config.get("episodes", 20)),
            "seed": int(config.get("seed", 0))}


def evaluate_checkpoint(checkpoint, config: dict, *, run_dir=None, writer=None) -> dict:
    """The bottle task's evaluation hook (:attr:`torchmosaic.tasks.TaskPlugin.evaluation`):
    :func:`run_robot_evaluation` of ``checkpoint`` with the settings of ``config`` (the run
    config as plain containers, :func:`robot_arguments`)."""
    return run_robot_evaluation(checkpoint, run_dir=run_dir, writer=writer,
                                source=config.get("checkpoint"), **robot_arguments(config))


def _legacy_reference(checkpoint: dict) -> dict:
    """:func:`robot_reference` rebuilt from the data config of a checkpoint written before
    checkpoints stored it (synthesizes the training data again)."""
    from torchmosaic.checkpoint import load_controllers
    from torchmosaic.config import ClusterConfig
    from torchmosaic.tasks.bottle.config import DataConfig
    from torchmosaic.tasks.bottle.demonstrations import load_demonstrations, split_repetitions
    from torchmosaic.tasks.bottle.reference import robot_reference

    data = DataConfig(**checkpoint["config"]["data"])
    demos, _ = load_demonstrations(data)
    train, _ = split_repetitions(demos, data.heldout_repetitions)
    cluster = checkpoint["config"].get("cluster") or dataclasses.asdict(ClusterConfig())
    return robot_reference(demos, checkpoint["cluster_labels"], train,
                           load_controllers(checkpoint)["single"], cluster)


def _training_reference(checkpoint: dict, bottle: str, cap: str) -> dict:
    """The checkpoint's :func:`robot_reference`, with ``expected`` for this bottle and cap.

    ``expected``: cycle -> module index (0-based) of the human's segments of this bottle (the
    clustering's labels for a trained setup, else the nearest cluster by the clustering's
    distance to the human's cycles on the nominal bottle).
    """
    from torchmosaic.data.bottle import CAPS, load_bottle
    from torchmosaic.data.synthesize import demonstrate
    from torchmosaic.dtw import pairwise
    from torchmosaic.robot.metrics import human_profile

    stored = checkpoint.get("robot_reference")
    reference = dict(stored) if stored is not None else _legacy_reference(checkpoint)
    setup = f"{bottle}{cap}"
    source = "clustering"
    expected = {int(c): int(m) for c, m in reference["expected"].get(setup, {}).items()}
    if not expected:  # an unseen bottle: the human's cycles go to the nearest cluster
        source = "nearest cluster"
        try:
            nominal = load_bottle(bottle)
        except FileNotFoundError:
            nominal = None
        if nominal is not None:
            import torch

            scale = np.asarray(reference["feature_scale"])
            labels = [int(v) for v in reference["labels"]]
            human = []
            for rep in range(3):  # the human baseline's demonstrator, not the models' data
                runs, _ = demonstrate(nominal, CAPS[cap], np.random.default_rng([7, rep]))
                human.extend((c + 1, human_profile(r))
                             for c, r in enumerate(runs[:reference["n_cycles"]]))
            train_series = list(reference["series"])
            series = train_series + [torch.as_tensor(p / scale, dtype=torch.float64)
                                     for _, p in human]
            matrix = pairwise(series, **reference["distance"]).numpy()
            n = len(train_series)
            k = max(labels) + 1
            votes: dict[int, list[int]] = {}
            for i, (c, _) in enumerate(human):
                row = matrix[n + i, :n]
                mean = [row[[j for j in range(n) if labels[j] == m]].mean() for m in range(k)]
                votes.setdefault(c, []).append(int(np.argmin(mean)))
            expected = {c: max(set(v), key=v.count) for c, v in votes.items()}
    return {"expected": expected, "threshold": float(reference["threshold"]),
            "feature_scale": [float(v) for v in reference["feature_scale"]],
            "distance": dict(reference["distance"]), "expected_source": source}


def _rtf(results) -> float | None:
    sim = sum(r.sim_time for r in results if r.wall_time > 0)
    wall = sum(r.wall_time for r in results if r.wall_time > 0)
    return float(sim / wall) if wall > 0 else None


def bottle_record(bottle) -> dict:
    """The effective bottle of a run: every field, and those that differ from its file.

    Parameters
    ----------
    bottle : Bottle
        The bottle the episodes ran on (after overrides such as ``bottle.seal_torque=2.0``).

    Returns
    -------
    dict
        ``{"parameters": {field: value}, "overrides": {field: value} or None,
        "description": str}``; the overrides are the fields that differ from
        ``conf/bottle/<name>.yaml`` (None when no such file exists).
    """
    parameters = {f.name: getattr(bottle, f.name) for f in dataclasses.fields(bottle)
                  if f.name != "description"}
    try:
        stock = load_bottle(bottle.name)
    except (FileNotFoundError, ValueError):
        return {"parameters": parameters, "overrides": None, "description": bottle.description}
    overrides = {k: v for k, v in parameters.items() if getattr(stock, k) != v}
    return {"parameters": parameters, "overrides": overrides, "description": bottle.description}


def _save_png(fig, path, writer=None, tag: str | None = None) -> None:
    """Save a figure atomically (a kill never leaves a 0-byte PNG under its final name); with
    ``writer``, log the same pixels to TensorBoard as ``tag``."""
    write_png(fig, path, writer=writer, tag=tag, dpi=90)


def _trace_figure(result, title: str, expected: dict | None = None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result.trace
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    t = np.asarray(tr["t"])
    turning = np.asarray(tr["phase"]) == 1
    cycles = np.asarray(tr["cycle"])
    for ax in axes:
        for c in np.unique(cycles[turning]):
            sel = t[turning & (cycles == c)]
            ax.axvspan(sel[0], sel[-1], color="0.92", zorder=0)
    angle = np.where(turning, tr["angle"], np.nan)
    true = np.where(turning, tr["true_angle"], np.nan)
    axes[0].plot(t, np.degrees(angle), label="wrist encoder (what the controller sees)")
    axes[0].plot(t, np.degrees(true), "--", label="cap (simulator truth, not seen)")
    axes[0].set_ylabel("displacement (deg)")
    axes[0].legend(loc="upper left", fontsize=8)
    axes[1].plot(t, tr["torque"], label="commanded (models)")
    axes[1].plot(t, tr["bottle_torque"], alpha=0.7, label="bottle F/T sensor")
    axes[1].set_ylabel("torque (N·m)")
    axes[1].legend(loc="upper left", fontsize=8)
    axes[2].plot(t, tr["grip"], label="commanded")
    axes[2].plot(t, tr["grip_measured"], alpha=0.7, label="fingertip sensors")
    axes[2].set_ylabel("grip force (N)")
    axes[2].legend(loc="upper left", fontsize=8)
    width = max((len(r) for r in tr["responsibilities"]), default=0)
    if width:
        resp = np.full((len(t), width), np.nan)
        for i, r in enumerate(tr["responsibilities"]):
            if len(r) == width:
                resp[i] = r
        for k in range(width):
            axes[3].plot(t, resp[:, k], color=f"C{k}", label=f"module {k + 1}")
        if expected:  # the human's cluster of the same cycle and phase (Figs. 12-13 style)
            from torchmosaic.robot.metrics import module_agreement

            rows = module_agreement(result.turns, expected, 0.01)["cycles"]
            wanted = {cycle: want for cycle, _, _, want in rows}
            for c in np.unique(cycles[turning]):
                if int(c) in wanted:
                    sel = t[turning & (cycles == c)]
                    axes[3].axvspan(sel[0], sel[-1], color=f"C{wanted[int(c)]}", alpha=0.15,
                                    zorder=0)
            axes[3].set_title("shaded: the module of the human's segment of the same cycle and"
                              " phase (phase I until the seal breaks)", fontsize=8)
        axes[3].legend(loc="upper left", fontsize=8)
    else:
        axes[3].text(0.5, 0.5, "no modules (fixed ramp)", ha="center", va="center",
                     transform=axes[3].transAxes)
    axes[3].set_ylabel("responsibility")
    axes[3].set_ylim(-0.05, 1.05)
    axes[3].set_xlabel("time (s)")
    outcome = "opened" if result.success else f"failed: {result.reason}"
    fig.suptitle(f"{title} ({outcome}, {result.cycles} cycles)")
    fig.tight_layout()
    return fig


def _comparison_figure(summary: dict, bottle: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary)
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.2))
    panels = [("success_rate", "success rate"), ("cycles_to_open", "cycles to open"),
              ("turning_grip_impulse", "grip impulse per cycle (N·s)"),
              ("distance_to_human", "distance to the human")]
    for ax, (key, label) in zip(axes, panels):
        values = [summary[n].get(key) or 0.0 for n in names]
        ax.bar(names, values, color=[f"C{i}" for i in range(len(names))])
        ax.set_title(label, fontsize=10)
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    fig.suptitle(f"robot evaluation on {bottle}")
    fig.tight_layout()
    return fig


def check_bottle_task(controllers: dict, source) -> None:
    """Raise a CheckpointError unless every controller is of the bottle task.

    The robot loop feeds the models a cap angle and reads (torque, grip) from them, so a
    checkpoint of another task (LASA's positions and velocities, say) cannot run on it.

    Parameters
    ----------
    controllers : dict of str to MosaicMixer
        As :func:`torchmosaic.checkpoint.load_controllers` returns them.
    source : path or None
        The checkpoint file, for the message.
    """
    from torchmosaic.checkpoint import check_task
    from torchmosaic.data.preprocess import BOTTLE

    check_task(controllers, BOTTLE, source,
               fix="pass a checkpoint of a bottle run (python -m torchmosaic.train +exp=b4)")


def run_robot_evaluation(checkpoint, robot: RobotConfig, bottle: Bottle | str,
                         run_dir: str | os.PathLike, *, episodes: int = 20, seed: int = 0,
                         writer=None, source: str | os.PathLike | None = None) -> dict:
    """Run the robot episodes for every controller and write the outputs.

    Parameters
    ----------
    checkpoint : path, dict or None
        A trained checkpoint file, or a dict returned by
        :func:`torchmosaic.checkpoint.load_checkpoint`; without one only the ramp baseline
        runs.
    robot : RobotConfig
        The controllers to run, the scene and the loop (``render=True`` records videos).
    bottle : Bottle or str
        The bottle of the episodes (a name such as ``"b4"`` loads ``conf/bottle/b4.yaml``).
    run_dir : path
        Output folder (``robot/`` inside it).
    episodes : int
        Randomized episodes per controller.
    seed : int
        Seed of the episodes' randomization.
    writer : SummaryWriter, optional
        TensorBoard writer for the figures and scalars.
    source : path, optional
        Where a ``checkpoint`` given as a dict came from, for the messages.

    Returns
    -------
    dict
        ``{"bottle", "episodes", "controllers": {name: {...}}, "real_time_factor", ...}``,
        the value of metrics.json's ``robot`` key. ``success_rate`` and
        ``failure_reasons`` count episodes that ran to their end.

    Raises
    ------
    EpisodeError
        An episode crashed (:func:`torchmosaic.robot.episodes.run_episodes`): no metrics.
    """
    from torchmosaic.robot.episodes import (
        make_episodes,
        mixer_policy_source,
        ramp_policy_source,
        run_episodes,
    )

    if not isinstance(robot, RobotConfig):
        raise TypeError(f"robot must be a RobotConfig, got {type(robot).__name__}; build one "
                        "with torchmosaic.robot.config.robot_config_from_dict")
    if isinstance(bottle, str):
        bottle = load_bottle(bottle)
    episodes = int(episodes)
    seed = int(seed)
    run_dir = Path(run_dir)
    out = run_dir / "robot"

    sources: dict[str, tuple] = {}
    cycle_angle = robot.cycle_angle
    notes = []
    if checkpoint is not None:
        from torchmosaic.checkpoint import load_checkpoint, load_controllers

        if not isinstance(checkpoint, dict):
            source = checkpoint
            checkpoint = load_checkpoint(source)
        controllers = load_controllers(checkpoint, source=source)
        check_bottle_task(controllers, source)
        check_control_rate(controllers, robot, source)
        for name in ("mosaic", "single", "hard_switch"):
            if name in robot.controllers:
                sources[name] = mixer_policy_source(controllers[name])
        if cycle_angle is None and checkpoint.get("cycle_angle"):
            cycle_angle = float(checkpoint["cycle_angle"])
    else:
        notes.append("no checkpoint: only the ramp baseline ran")
    if "ramp" in robot.controllers:
        sources["ramp"] = ramp_policy_source(robot)
    if cycle_angle is None:
        cycle_angle = DEFAULT_CYCLE_ANGLE
        notes.append(f"cycle angle {DEFAULT_CYCLE_ANGLE} rad (none in config or checkpoint)")

    out.mkdir(parents=True, exist_ok=True)      # after the checkpoint is known to be good
    specs = make_episodes(bottle, robot, episodes, seed)
    results = run_episodes(specs, sources, robot, cycle_angle, video_dir=out)

    summary = {name: summarize(rs) for name, rs in results.items()}
    all_results = [r for rs in results.values() for r in rs]
    human = run_human(specs, robot) if "human" in robot.controllers else None
    reference = None
    if checkpoint is not None:
        try:
            reference = _training_reference(checkpoint, bottle.name, robot.cap)
        except Exception as error:  # the data the checkpoint was trained on is not at hand
            notes.append(f"no distance/agreement/out-of-data metrics: {error}")
    expected = reference["expected"] if reference else None
    if human is not None:
        summary["human"] = human["summary"]
    scale = reference["feature_scale"] if reference else DEFAULT_FEATURE_SCALE
    distance = reference["distance"] if reference else {}
    from torchmosaic.robot.metrics import (
        module_agreement,
        out_of_data_share,
        profile_distance,
        turn_profile,
    )

    human_profiles = human["profiles"] if human is not None else None
    for name, rs in results.items():
        entry = summary[name]
        if human_profiles:
            robot_profiles = [[turn_profile(t) for t in r.turns if len(t["s"])] for r in rs]
            distances = profile_distance(robot_profiles, human_profiles, scale, **distance)
            entry["distance_to_human"] = _nanmean(distances)
        if reference:
            entry["out_of_data_share"] = out_of_data_share(
                controllers["single"], [t for r in rs for t in r.turns], reference["threshold"])
            if name in ("mosaic", "hard_switch"):
                entry["module_agreement"] = module_agreement(
                    [t for r in rs for t in r.turns], expected, 1.0 / robot.control_rate_hz)
                entry["module_agreement"]["expected"] = {str(k): v for k, v in
                                                         expected.items()}
    if human is not None and human_profiles:
        summary["human"]["distance_to_human"] = _nanmean(
            profile_distance(human_profiles, human_profiles, scale, exclude_self=True,
                             **distance))
        if reference:  # the metric's own floor: the demonstrator's states, as the robot logs them
            summary["human"]["out_of_data_share"] = out_of_data_share(
                controllers["single"],
                [{"s": p[:, 0], "torque_measured": p[:, 1], "grip_measured": p[:, 2]}
                 for run in human_profiles for p in run], reference["threshold"])
    record = bottle_record(bottle)
    metrics = {
        "bottle": bottle.name,
        "bottle_parameters": record["parameters"],
        "bottle_overrides": record["overrides"],
        "bottle_description": record["description"],
        "previous_action": robot.previous_action,
        "compensation": robot.compensation,
        "expected_modules": None if reference is None else {
            "source": reference["expected_source"],
            "by_cycle": {str(k): v for k, v in reference["expected"].items()}},
        "cap": robot.cap,
        "episodes": episodes,
        "cycle_angle": cycle_angle,
        "friction_randomization": robot.friction_randomization,
        "controllers": summary,
        "real_time_factor": _rtf(all_results),
        "notes": notes,
    }
    videos = [r.params["video"] for r in all_results if "video" in r.params]
    if videos:
        metrics["videos"] = videos
    atomic_write_json(out / "episodes.json", {
        name: [{k: v for k, v in r.__dict__.items() if k != "trace"} for r in rs]
        for name, rs in results.items()})

    figures = []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name, rs in results.items():
        for r in rs:
            if not r.trace:
                continue
            index = r.params.get("index", 0)
            fig = _trace_figure(r, f"{name} on {bottle.name}, episode {index}",
                                expected if name in ("mosaic", "hard_switch") else None)
            path = out / f"trace_{name}_{index}.png"
            _save_png(fig, path, writer, f"robot/trace_{name}_{index}")
            figures.append(str(path))
            plt.close(fig)
    if writer is not None:
        for name, entry in summary.items():
            values = dict(entry, torque_tracking=(entry.get("tracking") or {}).get("torque"),
                          module_agreement=(entry.get("module_agreement") or {}).get("share"))
            for key in ("success_rate", "cycles_to_open", "turning_peak_grip",
                        "turning_grip_impulse", "distance_to_human", "out_of_data_share",
                        "torque_tracking", "module_agreement", "slip_events"):
                if isinstance(values.get(key), (int, float)):
                    writer.add_scalar(f"robot/{name}/{key}", values[key])
    fig = _comparison_figure(summary, bottle.name)
    _save_png(fig, out / "comparison.png", writer, "robot/comparison")
    figures.append(str(out / "comparison.png"))
    plt.close(fig)
    metrics["figures"] = figures
    for name, entry in summary.items():
        log.info("robot %s on %s: success %.0f%%, cycles %s, peak grip %s N, distance to "
                 "human %s", name, bottle.name, 100 * entry["success_rate"],
                 entry["cycles_to_open"], entry.get("turning_peak_grip"),
                 entry.get("distance_to_human"))
    return metrics




def success_versus_seal(checkpoint, robot: RobotConfig, bottle: Bottle | str, *,
                        factors=SEAL_FACTORS, episodes: int = 10, seed: int = 0,
                        progress: bool = False) -> dict:
    """Success rate of every controller against the seal torque: how far each generalizes.

    Each point sets the bottle's seal to ``factor`` times its nominal one, exactly (no
    re-tightening spread: ``friction_randomization=0``), and runs ``episodes`` randomized
    episodes (sensor noise, grasp offset) of every controller of ``robot.controllers``, the
    human included, on the same episodes. The demonstrations of a trained bottle span about
    +-12 % around its nominal seal (:attr:`~torchmosaic.data.bottle.Bottle.seal_spread`), so the
    points outside that measure generalization beyond what was shown.

    Parameters
    ----------
    checkpoint : path or dict
        A trained checkpoint (see :func:`run_robot_evaluation`).
    robot : RobotConfig
    bottle : Bottle or str
    factors : sequence of float
        Seal torques as factors of the nominal one (default :data:`SEAL_FACTORS`).
    episodes : int
        Episodes per point and controller.

    Returns
    -------
    dict
        ``{"bottle", "nominal_seal", "factors", "seals", "episodes",
        "success": {controller: [rate per factor]}}``.
    """
    import tempfile

    if isinstance(bottle, str):
        bottle = load_bottle(bottle)
    robot = dataclasses.replace(robot, friction_randomization=0.0, trace_episodes=0,
                                render=False, progress=False)
    if checkpoint is not None and not isinstance(checkpoint, dict):
        from torchmosaic.checkpoint import load_checkpoint

        checkpoint = load_checkpoint(checkpoint)
    success: dict[str, list[float]] = {}
    seals = []
    for factor in factors:
        seal = float(bottle.seal_torque * factor)
        seals.append(seal)
        point = bottle.replace(seal_torque=seal)
        with tempfile.TemporaryDirectory() as tmp:
            metrics = run_robot_evaluation(checkpoint, robot, point, tmp, episodes=episodes,
                                           seed=seed)
        for name, entry in metrics["controllers"].items():
            success.setdefault(name, []).append(float(entry["success_rate"]))
        if progress:
            print(f"seal {seal:.3f} N·m ({factor:g} x): " + ", ".join(
                f"{k} {v[-1]:.0%}" for k, v in success.items()), flush=True)
    return {"bottle": bottle.name, "nominal_seal": float(bottle.seal_torque),
            "factors": [float(f) for f in factors], "seals": seals, "episodes": int(episodes),
            "success": success}
