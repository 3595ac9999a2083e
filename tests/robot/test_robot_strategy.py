"""The honest robot: cap-torque tracking, no ground truth in the controller, the fairly tuned
ramp, and the strategy metrics against the human (issue: the robot opens caps because of the
learned human strategies)."""

import dataclasses
import math

import numpy as np
import pytest

from torchmosaic.data.bottle import CAPS, load_bottle
from torchmosaic.robot.config import RobotConfig


def _cfg(**changes):
    return dataclasses.replace(RobotConfig(progress=False, workers=1), **changes)


class _Scripted:
    """A torque profile in time and a fixed grip: no model, so the test sees the arm only."""

    n_modules = 0

    def __init__(self, profile, grip):
        self.profile, self.grip = profile, grip

    def reset(self):
        pass

    def step(self, s_t, s_prev, a_prev, t):
        torque = self.profile(t)
        return np.array([torque, self.grip(torque)]), np.zeros(0)


def _human_grip(torque):
    """A person's grip on c3: a small preload and 30 % over the slip limit (N)."""
    return 5.0 + 1.3 * abs(torque) / (0.8 * 0.019)


def _scripted_turn(bottle, profile, grip=_human_grip, **changes):
    from torchmosaic.robot.episodes import make_episodes, run_episode

    cfg = _cfg(**{"cycles": 1, "max_cycles": 1, "turn_timeout": 2.0,
                  "friction_randomization": 0.0, **changes})
    spec = make_episodes(bottle, cfg, 1, seed=0)[0]
    result = run_episode(spec, ("ramp", {}), cfg, cycle_angle=3.0,
                         policy=_Scripted(profile, grip))
    return result, result.turns[0]


def test_sliding_cap_reads_the_running_torque():
    """The thread friction reaches the F/T sensor while the cap slides (MuJoCo's soft
    frictionloss did not: it resisted like a damper, 0.2-0.8 N·m against b4's 2.7)."""
    from torchmosaic.robot.controller import Q7_START
    from torchmosaic.robot.kinematics import ArmKinematics, CapTorqueMapper
    from torchmosaic.robot.scene import Scene

    bottle = load_bottle("b1").replace(seal_drag=0.0)
    scene = Scene(bottle, CAPS["c3"])
    q = scene.solve_grasp(scene.cap_center, Q7_START)
    scene.set_arm(q)
    mapper = CapTorqueMapper(ArmKinematics(), scene.torque_limits, stiffness=400.0,
                             damping=40.0)
    readings = []
    for i in range(400):
        s = scene.read()
        force = 6.0 if i < 100 else min(100.0, 6.0 + 2.0 * (i - 100))
        q_ref = q.copy()
        q_ref[6] = s.q[6]
        torque = 0.0 if i < 150 else 0.6  # well above the 0.30 N·m seal: the cap slides
        scene.step(mapper(s.q, s.qd, q_ref, torque, scene.bias()), (force, force))
        truth = scene.truth()
        velocity = float(scene.data.qvel[scene.cap_hinge.dof])
        if truth.seal_broken and velocity > 0.05 and not truth.opened:
            readings.append((scene.read().bottle_torque, bottle.running_at(truth.cap_angle)))
    assert len(readings) > 20
    sensed, running = np.array(readings).T
    assert np.allclose(sensed, running, rtol=0.05)


def test_held_cap_tracks_a_scripted_torque_profile():
    """Below the seal the F/T sensor reads what the arm was commanded, within 5 % RMS, and the
    fingertips read the commanded grip."""
    from torchmosaic.robot.metrics import tracking

    profile = lambda t: min(2.5, 2.5 * t) if t < 1.4 else max(1.0, 2.5 - 3.0 * (t - 1.4))
    _, turn = _scripted_turn(load_bottle("b4"), profile)
    ratios = tracking([turn])
    assert ratios["torque"] < 0.05 and ratios["grip"] < 0.05
    assert max(turn["s"]) < 0.02  # 2.5 N·m never breaks b4's 3 N·m seal


def test_line16_compensation_lets_the_commanded_torque_turn_the_heavy_wrist():
    """A torque just above the running friction turns the cap like a person's hand when the
    wrist's own inertia is compensated, and barely moves the 1.2 kg·m² wrist without; the
    sensed torque follows the command within 10 % RMS."""
    from torchmosaic.robot.metrics import tracking

    bottle = load_bottle("b1").replace(seal_drag=0.0)
    profile = lambda t: min(0.32, 0.8 * t) if t < 0.45 else 0.126
    _, with_comp = _scripted_turn(bottle, profile)
    _, without = _scripted_turn(bottle, profile, compensation=False)
    assert max(with_comp["s"]) > 1.0
    assert max(without["s"]) < 0.5 * max(with_comp["s"])
    sliding = {k: v[50:] for k, v in with_comp.items() if isinstance(v, list)}
    assert tracking([sliding])["torque"] < 0.10  # once the scripted torque stops pushing


class _Planned(_Scripted):
    """A scripted torque with a planned cap speed, as a mixer's desired next state gives."""

    def __init__(self, profile, grip, speed):
        super().__init__(profile, grip)
        self.speed = speed

    def planned_speed(self, s_t):
        return self.speed


def _speeds(turn, dt=0.01):
    return np.diff(np.asarray(turn["s"])) / dt


def test_rendered_damping_turns_a_sliding_cap_at_the_planned_speed():
    """A torque equal to the running friction leaves a rendered inertia's speed undetermined:
    the cap creeps at whatever speed the seal break left. With the rendered hand's damping
    about the plan (robot.rendered_damping, the demonstrator's forearm 0.12 N·m·s/rad), the
    cap turns at the planned speed; a plan slower than the cap never brakes it."""
    bottle = load_bottle("b1").replace(seal_drag=0.0)
    friction = bottle.kinetic_torque
    profile = lambda t: min(0.32, 0.8 * t) if t < 0.42 else friction
    _, plain = _scripted_turn(bottle, profile, rendered_damping=0.0)
    _, damped = _scripted_turn(bottle, lambda t: profile(t), rendered_damping=0.12)
    # the _Scripted policy has no plan: damping changes nothing for it
    assert plain["s"] == damped["s"]

    from torchmosaic.robot.episodes import make_episodes, run_episode

    def planned(speed, damping):
        cfg = _cfg(cycles=1, max_cycles=1, turn_timeout=2.0, friction_randomization=0.0,
                   rendered_damping=damping)
        spec = make_episodes(bottle, cfg, 1, seed=0)[0]
        result = run_episode(spec, ("ramp", {}), cfg, cycle_angle=3.0,
                             policy=_Planned(profile, _human_grip, speed))
        return result.turns[0]

    creep = _speeds(planned(1.2, 0.0))[80:150]
    held = _speeds(planned(1.2, 0.12))[80:150]
    assert abs(np.median(held) - 1.2) < 0.1, np.median(held)
    assert abs(np.median(creep) - 1.2) > 0.3, np.median(creep)
    # a plan below the cap's own speed: the same trajectory as without the damping
    slow = planned(0.0, 0.12)
    assert slow["s"] == planned(0.0, 0.0)["s"]
    assert np.allclose(slow["s"], plain["s"])


def test_a_turn_ends_when_the_policy_unloads_a_stopped_cap():
    """The demonstrations end each stroke by unloading, then releasing. A policy that stops
    pushing short of the cycle angle, with its grip still up, ends the turn once the cap has
    stopped (controller.UNLOAD_SHARE of the turning torque); one that keeps pushing a
    stopped cap goes on to the turn timeout."""
    from torchmosaic.robot.controller import UNLOAD_SHARE

    bottle = load_bottle("b1").replace(seal_drag=0.0)
    friction = bottle.kinetic_torque
    push = lambda t: min(0.32, 0.8 * t) if t < 0.42 else friction + 0.03
    unload = lambda t: push(t) if t < 0.9 else 0.2 * UNLOAD_SHARE * friction
    hold = lambda t: push(t) if t < 0.9 else 0.9 * friction   # below the friction: it stops
    grip = lambda torque: 30.0                                 # never let go
    _, unloaded = _scripted_turn(bottle, unload, grip, turn_timeout=3.0)
    _, held = _scripted_turn(bottle, hold, grip, turn_timeout=3.0)
    assert max(unloaded["s"]) > 0.3 and max(held["s"]) > 0.3     # both turned, then stopped
    assert unloaded["duration"] < 1.6, unloaded["duration"]
    assert held["duration"] >= 2.99, held["duration"]


class _RobotOnly:
    """What a real robot has: encoders, the F/T sensor, the fingertips, and its actuators.

    Anything else (the cap hinge, the simulator data, the ground truth) is absent, so a
    controller that reads it fails with AttributeError."""

    _ALLOWED = ("read", "read_wrist", "pad_total", "step", "bias", "instability", "safe_stop",
                "wrist_dynamics", "torque_limits", "joint_range", "finger_range")

    def __init__(self, scene):
        self._scene = scene

    @property
    def time(self):
        return self._scene.time

    def __getattr__(self, name):
        if name in self._ALLOWED:
            return getattr(self._scene, name)
        raise AttributeError(f"the controller asked for {name!r}, which a real robot lacks")


def test_controller_runs_on_sensors_without_ground_truth():
    from torchmosaic.robot.controller import Episode, RampPolicy
    from torchmosaic.robot.episodes import _grasp_pose, _kinematics, make_episodes
    from torchmosaic.robot.scene import Scene, Sensors

    truth_fields = {"cap_angle", "cap_rise", "opened", "seal_broken"}
    assert not truth_fields & {f.name for f in dataclasses.fields(Sensors)}
    cfg = _cfg()
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    scene = Scene(spec.bottle, CAPS["c3"], bottle_offset=spec.grasp_offset)
    q = _grasp_pose(None, "c3", cfg.physics_dt)
    scene.set_arm(q)
    reading = scene.read()
    assert not any(hasattr(reading, name) for name in truth_fields)
    episode = Episode(_RobotOnly(scene), RampPolicy(rate=3.0, max_torque=0.6, grip_ratio=86.0),
                      cfg, cycle_angle=1.75, kinematics=_kinematics(None),
                      rng=np.random.default_rng(0), q_grasp=q, truth=None)
    result = episode.run()
    assert result.reason == "opened" and result.detected, result.reason
    assert scene.truth().opened  # the controller's own conclusion was right
    assert math.isnan(result.cap_angle)  # and it never read the true angle


# calibration: plateau 0.6 N·m (0.2 fails): b1's seal 0.30 N·m, not the sourced 0.6 (calibration.md)
@pytest.mark.calibration
def test_ramp_tuning_picks_the_lowest_passing_plateau():
    from torchmosaic.robot.episodes import tune_ramp

    cfg = _cfg(cycles=4, max_cycles=6)
    result = tune_ramp(cfg, bottles=("b1",), episodes=1, torques=[0.2, 0.6, 1.0],
                       safeties=(1.3,), cycle_angle=1.75)
    assert result["ramp_max_torque"] == 0.6  # 0.2 N·m is below b1's 0.30 N·m seal
    tried = {(s, t): c for s, t, c in result["trials"]}
    assert tried[(1.3, 0.2)]["b1"] == 0 and tried[(1.3, 0.6)]["b1"] == 1
    assert result["seed"] != 0  # tuning seeds are not the evaluation's
    assert result["ramp_grip_ratio"] == pytest.approx(1.3 / (0.8 * 0.019), abs=0.01)


def test_distance_to_human_is_zero_on_itself_and_positive_on_a_scaled_copy():
    from torchmosaic.data.preprocess import DEFAULT_FEATURE_SCALE
    from torchmosaic.data.synthesize import demonstrate
    from torchmosaic.robot.metrics import human_profile, profile_distance

    runs = []
    for seed in (0, 1):
        cycles, opened = demonstrate(load_bottle("b2"), CAPS["c3"], np.random.default_rng(seed))
        assert opened
        runs.append([human_profile(c) for c in cycles])
    same = profile_distance(runs[:1], runs[:1], DEFAULT_FEATURE_SCALE)
    assert same[0] == pytest.approx(0.0, abs=1e-6)
    scaled = [[p * np.array([1.0, 1.5, 1.5]) for p in runs[0]]]
    assert profile_distance(scaled, runs[:1], DEFAULT_FEATURE_SCALE)[0] > 1e-3
    other = profile_distance(runs[1:], runs[:1], DEFAULT_FEATURE_SCALE)[0]
    assert other > 0.0


def test_tracking_and_module_agreement_by_hand():
    from torchmosaic.robot.metrics import module_agreement, tracking

    turn = {"s": [0, 0, 0.1, 0.3], "torque": [1.0, 1.0, 1.0, 1.0],
            "torque_measured": [1.0, 0.0, 1.0, 1.0], "grip": [2.0] * 4,
            "grip_measured": [2.0] * 4, "cycle": 1,
            "responsibilities": [[0.9, 0.1], [0.8, 0.2], [0.2, 0.8], [0.7, 0.3]]}
    ratios = tracking([turn])
    assert ratios["torque"] == pytest.approx(0.5) and ratios["grip"] == 0.0
    second = dict(turn, cycle=2, responsibilities=[[0.1, 0.9]] * 2)
    agreement = module_agreement([turn, second], {1: 0, 2: 1}, dt=0.01)
    assert agreement["share"] == 1.0
    assert agreement["cycles"] == [[1, 1, 0, 0], [2, 2, 1, 1]]
    # a robot that never breaks the seal stays in phase I: its cycle 2 is the human's cycle 1
    stuck = dict(turn, s=[0.0] * 4)
    agreement = module_agreement([stuck, dict(second, s=[0.0] * 2)], {1: 0, 2: 1}, dt=0.01)
    assert agreement["cycles"] == [[1, 1, 0, 0], [2, 1, 1, 0]]
    assert agreement["share"] == pytest.approx(4 / 6)
    # cycles past the last expected one repeat its module (phase II)
    many = [turn] + [dict(second, cycle=c) for c in (2, 3, 4, 5)]
    assert module_agreement(many, {1: 0, 2: 1}, 0.01)["share"] == 1.0


def test_commanded_grip_is_never_negative_in_the_trace():
    """The trace's grip is the squeeze asked for, never the fingers' opening force (the old
    trace dipped to about -15 N at the start of every cycle)."""
    from torchmosaic.robot.episodes import make_episodes, ramp_policy_source, run_episode

    cfg = _cfg(max_cycles=5)
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    result = run_episode(spec, ramp_policy_source(cfg), cfg, cycle_angle=1.75)
    assert result.trace["grip"].min() >= 0.0
    reaching = result.trace["phase"] == 0
    assert np.all(result.trace["grip"][reaching] > 0.0)


def test_every_controller_is_rendered_and_a_gif_fallback_says_so(tmp_path, monkeypatch, caplog):
    import logging
    import sys

    from torchmosaic.robot.episodes import _tasks, _VideoRecorder, make_episodes
    from torchmosaic.robot.scene import Scene

    cfg = _cfg(render=True)
    specs = make_episodes(load_bottle("b1"), cfg, 2, seed=0)
    sources = {"mosaic": ("ramp", {}), "single": ("ramp", {}), "ramp": ("ramp", {})}
    videos = [t[-1] for t in _tasks(specs, sources, cfg, 1.75, tmp_path) if t[-1]]
    assert sorted(videos) == sorted(str(tmp_path / f"episode_{n}_0.mp4") for n in sources)
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # not installed
    recorder = _VideoRecorder(Scene(load_bottle("b1"), CAPS["c3"]), RobotConfig(render_fps=50))
    for _ in range(4):
        recorder()
    with caplog.at_level(logging.WARNING, logger="torchmosaic"):
        written = recorder.write(str(tmp_path / "episode.mp4"))
    assert written.endswith(".gif") and "GIF" in caplog.text


def test_the_thread_running_out_is_felt_and_ends_the_episode_early():
    """Without LIFTCAP tries before cycle 15, only the felt free thread (the wrist turns, the
    F/T torque vanishes) can start LIFTCAP: the cap still comes off in about 5 cycles."""
    from torchmosaic.robot.episodes import make_episodes, ramp_policy_source, run_episode

    cfg = _cfg(cycles=15, max_cycles=15)
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    result = run_episode(spec, ramp_policy_source(cfg), cfg, cycle_angle=1.75, record=False)
    assert result.success and result.detected, result.reason
    assert result.cycles < 8


def test_distance_to_human_is_the_mean_of_same_cycle_divergences():
    """profile_distance against its definition, pair by pair (soft_dtw_divergence), with runs
    of unequal cycle counts: an episode with no cycle, one with fewer, a shorter human run."""
    import torch

    from torchmosaic.dtw import soft_dtw_divergence
    from torchmosaic.robot.metrics import profile_distance

    rng = np.random.default_rng(3)
    run = lambda n: [rng.normal(size=(int(rng.integers(20, 40)), 3)).cumsum(0) for _ in range(n)]
    robot = [run(5), run(2), [], run(4)]
    human = [run(4), run(3), run(5)]
    scale = np.array([1.0, 2.0, 50.0])

    def reference(robot, human, exclude_self):
        out = []
        for r, cycles in enumerate(robot):
            values = [float(soft_dtw_divergence(
                torch.as_tensor(x / scale)[None], torch.as_tensor(h[c] / scale)[None], gamma=0.1,
                normalize="path"))
                for c, x in enumerate(cycles[:4]) for k, h in enumerate(human)
                if c < len(h) and not (exclude_self and k == r)]
            out.append(np.mean(values) if values else np.nan)
        return np.array(out)

    ours = np.array(profile_distance(robot, human, scale))
    np.testing.assert_allclose(ours, reference(robot, human, False), rtol=1e-12, atol=1e-14)
    assert np.isnan(ours[2])
    ours = np.array(profile_distance(human, human, scale, exclude_self=True))
    np.testing.assert_allclose(ours, reference(human, human, True), rtol=1e-12, atol=1e-14)
