"""Randomized robot episodes, run in parallel across cores.

Episode ``i`` of a bottle is the same for every controller: its bottle friction, wrist-angle
noise level and grasp offset come from ``numpy.random.default_rng([seed, i])``, so the
baselines run on exactly the episodes MOSAIC runs on. The friction is drawn as the
demonstrator's was, by :meth:`torchmosaic.data.bottle.Bottle.retightened` (the bottle's
``seal_spread`` and ``thread_spread``): a trained bottle is evaluated on the distribution it
was demonstrated on. ``robot.friction_randomization`` (a number) scales every friction torque
by one factor uniform in ``1 +- r`` instead, as earlier versions did.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import multiprocessing
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchmosaic.data.bottle import CAPS, Bottle
from torchmosaic.progress import bar
from torchmosaic.robot.config import RobotConfig

__all__ = ["EpisodeSpec", "make_episodes", "ramp_policy_source", "mixer_policy_source",
           "run_episode", "run_episodes", "tune_ramp"]


@dataclass(frozen=True)
class EpisodeSpec:
    """One randomized episode.

    Parameters
    ----------
    index : int
    bottle : Bottle
        The bottle of this episode (re-tightened, see the module docstring).
    friction_scale : float
        Its seal torque over the nominal one.
    thread_scale : float
        Its kinetic (and restiction) torque over the nominal one.
    grasp_offset : (float, float)
        Bottle shift (m) from where the robot expects it.
    angle_noise : float
        Wrist-angle noise (rad) of this episode.
    noise_seed : int
    """

    index: int
    bottle: Bottle
    friction_scale: float
    grasp_offset: tuple[float, float]
    angle_noise: float
    noise_seed: int
    thread_scale: float = 1.0


def make_episodes(bottle: Bottle, cfg: RobotConfig, n: int, seed: int) -> list[EpisodeSpec]:
    """``n`` randomized episodes of ``bottle`` (episode ``i`` depends only on seed and i)."""
    specs = []
    for i in range(n):
        rng = np.random.default_rng([int(seed), i])
        r = cfg.friction_randomization
        if r is None:               # the demonstrator's own spread (Bottle.retightened)
            randomized, scale, thread = bottle.retightened(rng)
        else:
            scale = thread = float(rng.uniform(1.0 - r, 1.0 + r))
            randomized = bottle.replace(seal_torque=bottle.seal_torque * scale,
                                        kinetic_torque=bottle.kinetic_torque * scale,
                                        restiction_torque=bottle.restiction_torque * scale)
        offset = rng.normal(0.0, cfg.grasp_offset_std, size=2)
        noise = float(cfg.angle_noise * rng.uniform(0.5, 1.5))
        specs.append(EpisodeSpec(i, randomized, scale, (float(offset[0]), float(offset[1])),
                                 noise, int(rng.integers(2**31 - 1)), thread))
    return specs


def ramp_policy_source(cfg: RobotConfig) -> tuple:
    """A picklable description of the torque-ramp baseline."""
    return ("ramp", {"rate": cfg.ramp_rate, "max_torque": cfg.ramp_max_torque,
                     "grip_ratio": cfg.ramp_grip_ratio, "min_grip": cfg.min_grip})


def mixer_policy_source(mixer) -> tuple:
    """A picklable description of a MosaicMixer (its spec and state dict)."""
    from torchmosaic.checkpoint import mixer_to_dict

    return ("mixer", mixer_to_dict(mixer))


def _make_policy(source: tuple):
    from torchmosaic.robot.controller import MixerPolicy, RampPolicy

    kind, payload = source
    if kind == "ramp":
        return RampPolicy(**payload)
    if kind == "mixer":
        from torchmosaic.checkpoint import mixer_from_dict

        mixer = mixer_from_dict(payload)
        mixer.eval()
        return MixerPolicy(mixer)
    raise ValueError(f"unknown policy source {kind!r}")


@functools.lru_cache(maxsize=4)
def _kinematics(model_path: str | None):
    from torchmosaic.robot.kinematics import ArmKinematics

    return ArmKinematics(model_path)


@functools.lru_cache(maxsize=16)
def _grasp_pose(model_path: str | None, cap_name: str, physics_dt: float) -> np.ndarray:
    """IK of the initial pose at the nominal cap position (the robot ignores the offset)."""
    from torchmosaic.data.bottle import load_bottle
    from torchmosaic.robot.controller import Q7_START
    from torchmosaic.robot.scene import Scene

    scene = Scene(load_bottle("b1"), CAPS[cap_name], physics_dt=physics_dt, arm_path=model_path)
    return scene.solve_grasp(scene.cap_center, Q7_START)


def run_episode(spec: EpisodeSpec, source: tuple, cfg: RobotConfig, cycle_angle: float, *,
                record: bool = True, video_path: str | None = None,
                fault_time: float | None = None, policy=None, controller: str | None = None):
    """Run one episode to its end: opened, or failed with a measured reason.

    A measured fault (``nan_reading`` with the sensor, as in ``nan_reading (F/T torque read
    nan)``, ``nan_action``, ``mujoco_instability``, ``no_contact``, the timeouts,
    ``max_cycles``) is a failed episode, in the result's ``reason``.

    Raises
    ------
    EpisodeError
        Any exception while the episode is built or runs (MuJoCo, pytorch-kinematics, the
        controller, the policy, the video): a crash is never recorded as a failure. The
        message names the controller (``controller``, default the source's kind), the
        episode, the bottle and a fix (for an API change of a library: the installed
        versions and how to install the tested ones).
    RobotError
        A robot error raised inside (an incomplete MJCF) passes through as it is.

    Returns
    -------
    EpisodeResult
        With ``params`` describing the episode, and ``video`` in params when rendered.
    """
    from torchmosaic.robot.controller import Episode
    from torchmosaic.robot.errors import EpisodeError, RobotError
    from torchmosaic.robot.scene import Scene

    params = {"index": spec.index, "friction_scale": spec.friction_scale,
              "thread_scale": spec.thread_scale,
              "grasp_offset": list(spec.grasp_offset), "angle_noise": spec.angle_noise,
              "seal_torque": spec.bottle.seal_torque}
    try:
        cfg_episode = dataclasses.replace(cfg, angle_noise=spec.angle_noise)
        scene = Scene(spec.bottle, CAPS[cfg.cap], physics_dt=cfg.physics_dt,
                      arm_path=cfg.model_path, bottle_offset=spec.grasp_offset)
        q_grasp = _grasp_pose(cfg.model_path, cfg.cap, cfg.physics_dt)
        scene.set_arm(q_grasp)
        policy = policy if policy is not None else _make_policy(source)
        recorder = _VideoRecorder(scene, cfg) if video_path else None
        episode = Episode(scene, policy, cfg_episode, cycle_angle=cycle_angle,
                          kinematics=_kinematics(cfg.model_path),
                          rng=np.random.default_rng(spec.noise_seed), q_grasp=q_grasp,
                          truth=scene.truth, fault_time=fault_time, record=record,
                          frame_callback=recorder)
        result = episode.run()
        if recorder is not None:
            params["video"] = recorder.write(video_path)
    except RobotError:
        raise
    except Exception as error:  # a crash stops the run: it is never a failed episode
        raise EpisodeError.from_exception(
            error, controller=controller or str(source[0]), episode=spec.index,
            bottle=spec.bottle.name) from error
    result.params = params
    return result


class _VideoRecorder:
    """Offscreen frames (mujoco.Renderer, ``MUJOCO_GL=egl`` without a display) to MP4."""

    def __init__(self, scene, cfg: RobotConfig) -> None:
        import mujoco

        self.scene = scene
        self.renderer = mujoco.Renderer(scene.model, height=240, width=320)
        self.every = max(1, int(round(cfg.control_rate_hz / cfg.render_fps)))
        self.fps = cfg.render_fps
        self.frames: list[np.ndarray] = []
        self._tick = 0

    def __call__(self) -> None:
        if self._tick % self.every == 0:
            self.renderer.update_scene(self.scene.data, camera="side")
            self.frames.append(self.renderer.render().copy())
        self._tick += 1

    def write(self, path: str) -> str:
        """Write the frames; MP4 with imageio-ffmpeg, else an animated GIF beside it."""
        import imageio.v2 as imageio

        self.renderer.close()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            import imageio_ffmpeg  # noqa: F401

            # written beside the target, then renamed: a crash never leaves half a video
            tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
            writer = imageio.get_writer(tmp, fps=self.fps, codec="libx264", quality=7,
                                        macro_block_size=8)
            for frame in self.frames:
                writer.append_data(frame)
            writer.close()
            os.replace(tmp, path)
            return str(path)
        except ImportError:
            import logging

            gif = path.with_suffix(".gif")
            logging.getLogger("torchmosaic").warning(
                "imageio-ffmpeg is not installed, so %s is written as an animated GIF "
                "instead of an MP4 (pip install imageio-ffmpeg)", gif)
            tmp = gif.with_name(f".{gif.stem}.tmp.gif")
            imageio.mimsave(tmp, self.frames[::2], duration=2.0 / self.fps)
            os.replace(tmp, gif)
            return str(gif)


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")


def _work(task):
    name, spec, source, cfg, cycle_angle, record, video_path = task
    return name, spec.index, run_episode(spec, source, cfg, cycle_angle, record=record,
                                         video_path=video_path, controller=name)


def _tasks(specs, sources: dict, cfg: RobotConfig, cycle_angle: float, video_dir) -> list:
    """One task per (controller, episode); episode 0 of every controller is rendered."""
    tasks = []
    for name, source in sources.items():
        for spec in specs:
            video = None
            if cfg.render and video_dir is not None and spec.index == 0:
                video = str(Path(video_dir) / f"episode_{name}_{spec.index}.mp4")
            tasks.append((name, spec, source, cfg, cycle_angle,
                          spec.index < cfg.trace_episodes, video))
    return tasks


def run_episodes(specs: list[EpisodeSpec], sources: dict[str, tuple], cfg: RobotConfig,
                 cycle_angle: float, *, video_dir: str | os.PathLike | None = None
                 ) -> dict[str, list]:
    """Run every controller on every episode, in a process pool across the cores.

    Parameters
    ----------
    specs : list of EpisodeSpec
    sources : dict
        Controller name -> policy source (:func:`ramp_policy_source`,
        :func:`mixer_policy_source`).
    cfg : RobotConfig
        ``workers`` (0 = one per core), ``trace_episodes``, ``render``, ``progress``.
    cycle_angle : float
        Turning angle per cycle (rad).
    video_dir : path, optional
        Where the first episode of every controller is rendered when ``cfg.render``
        (``episode_<controller>_0.mp4``; software EGL renders about 3-4 frames per second
        here, so one episode each).

    Returns
    -------
    dict
        Controller name -> list of EpisodeResult in episode order.

    Raises
    ------
    EpisodeError
        The first episode that crashed (see :func:`run_episode`); the pool is terminated,
        so no further episode runs, and the error is raised here as the same class.
    """
    tasks = _tasks(specs, sources, cfg, cycle_angle, video_dir)
    workers = cfg.workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(tasks)))
    results: dict[str, dict[int, object]] = {name: {} for name in sources}
    progress = bar(len(tasks), enabled=cfg.progress, desc="robot episodes", unit="episode")
    start = time.perf_counter()
    try:
        if workers == 1:
            for task in tasks:
                name, index, result = _work(task)
                results[name][index] = result
                progress.update(1)
        else:
            context = multiprocessing.get_context("spawn")
            with context.Pool(workers, initializer=_worker_init) as pool:
                for name, index, result in pool.imap_unordered(_work, tasks):
                    results[name][index] = result
                    progress.update(1)
    finally:
        progress.close()
    del start
    return {name: [by_index[i] for i in sorted(by_index)] for name, by_index in results.items()}


def tune_ramp(cfg: RobotConfig, *, bottles=("b1", "b4"), episodes: int = 10, seed: int = 1000,
              torques=None, safeties=(1.1, 1.2, 1.3, 1.5), required: float = 0.95,
              cycle_angle: float | None = None, progress: bool = False) -> dict:
    """Tune the torque-ramp baseline on the training bottles, as fairly as the models were.

    The grip follows the torque with a ``safety`` factor over the slip limit of the config's
    cap (``grip = safety * torque / (mu r)``). For each safety factor, from the smallest, the
    plateau is the lowest torque of ``torques`` that opens every bottle of ``bottles`` in at
    least ``required`` of ``episodes`` randomized episodes (found by bisection: success
    grows with the plateau). The result is the pair with the lowest plateau, then the lowest
    safety factor. The tuning episodes use ``seed``, disjoint from the evaluation's seeds
    (episode ``i`` of seed ``k`` draws from ``default_rng([k, i])``).

    Returns
    -------
    dict
        ``{"ramp_max_torque", "ramp_grip_ratio", "ramp_rate", "safety", "bottles",
        "episodes", "seed", "trials": [[safety, torque, {bottle: successes}], ...]}``.
    """
    from torchmosaic.data.bottle import load_bottle

    cap = CAPS[cfg.cap]
    torques = np.round(np.arange(0.3, 5.01, 0.1), 2) if torques is None else np.asarray(torques)
    angle = DEFAULT_TUNING_ANGLE if cycle_angle is None else float(cycle_angle)
    specs = {b: make_episodes(load_bottle(b), cfg, episodes, seed) for b in bottles}
    trials = []
    cache: dict[tuple, bool] = {}

    def passes(safety: float, torque: float) -> bool:
        key = (safety, float(torque))
        if key in cache:
            return cache[key]
        ratio = safety / (cap.finger_friction * cap.radius)
        trial = dataclasses.replace(cfg, ramp_max_torque=float(torque), ramp_grip_ratio=ratio,
                                    progress=False)
        counts, ok = {}, True
        allowed = episodes - math.ceil(required * episodes - 1e-9)  # failures allowed
        for b in sorted(specs, key=lambda name: -load_bottle(name).seal_torque):
            counts[b] = failures = 0
            for spec in specs[b]:  # stop at the first failure too many
                success = run_episode(spec, ramp_policy_source(trial), trial, angle,
                                      record=False).success
                counts[b] += int(success)
                failures += int(not success)
                if failures > allowed:
                    ok = False
                    break
            if not ok:
                break
        trials.append([safety, float(torque), counts])
        if progress:
            print(f"safety {safety}, plateau {torque} N·m: {counts}", flush=True)
        cache[key] = ok
        return ok

    best = None
    for safety in sorted(safeties):
        lo, hi = 0, len(torques) - 1
        if not passes(safety, torques[hi]):
            continue
        while lo < hi:  # the lowest passing plateau
            mid = (lo + hi) // 2
            if passes(safety, torques[mid]):
                hi = mid
            else:
                lo = mid + 1
        candidate = (float(torques[lo]), safety)
        if best is None or candidate < best:
            best = candidate
    if best is None:
        raise RuntimeError(f"no ramp plateau in {list(torques)} opens {list(bottles)} in "
                           f"{required:.0%} of the episodes; trials {trials}")
    torque, safety = best
    return {"ramp_max_torque": torque,
            "ramp_grip_ratio": round(safety / (cap.finger_friction * cap.radius), 2),
            "ramp_rate": cfg.ramp_rate, "safety": safety, "bottles": list(bottles),
            "episodes": episodes, "seed": seed, "trials": trials}


#: Turning angle per cycle (rad) during the ramp tuning: 100 deg, a typical human stroke.
DEFAULT_TUNING_ANGLE = 1.75
