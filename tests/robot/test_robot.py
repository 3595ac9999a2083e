"""The MuJoCo robot loop: cap physics on the hinge, grasp, Algorithm 2 episodes, CLI."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests import _forkserver
from torchmosaic.data.bottle import CAPS, load_bottle
from torchmosaic.robot.config import RobotConfig, robot_config_from_dict

ROOT = Path(__file__).resolve().parents[2]


# -- config ---------------------------------------------------------------------------------

def test_default_yaml_holds_only_the_derived_rate():
    """The robot group's values are RobotConfig's defaults; its file sets only the control
    rate, from the one rate data.rate (docs/configuration.md)."""
    from torchmosaic.tasks.bottle.config import DataConfig

    data = yaml.safe_load((ROOT / "conf/robot/default.yaml").read_text())
    assert data == {"control_rate_hz": "${data.rate}"}
    assert RobotConfig().control_rate_hz == DataConfig().rate
    assert robot_config_from_dict({"control_rate_hz": 100.0}) == RobotConfig()


@pytest.mark.parametrize("key,value", [("physics_dt", -0.001), ("control_rate_hz", 300.0),
                                        ("friction_randomization", 1.5), ("cycles", 0),
                                        ("controllers", ["mosaic", "pid"]), ("cap", "c9"),
                                        ("max_grip", float("nan"))])
def test_bad_robot_config_names_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        RobotConfig(**{key: value})


def test_unknown_robot_key_is_named():
    with pytest.raises(ValueError, match="unknown robot config key"):
        robot_config_from_dict({"physics_dtt": 0.001})


def test_robot_package_does_not_import_mujoco():
    code = ("import sys, torchmosaic.robot, torchmosaic.robot.config; "
            "assert 'mujoco' not in sys.modules and 'pytorch_kinematics' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# -- scene physics --------------------------------------------------------------------------

def _gripped_scene(bottle="b4", grip=200.0):
    from torchmosaic.robot.controller import Q7_START
    from torchmosaic.robot.kinematics import ArmKinematics, CapTorqueMapper
    from torchmosaic.robot.scene import Scene

    scene = Scene(load_bottle(bottle), CAPS["c3"])
    q = scene.solve_grasp(scene.cap_center, Q7_START)
    scene.set_arm(q)
    mapper = CapTorqueMapper(ArmKinematics(), scene.torque_limits, stiffness=400.0,
                             damping=40.0)
    for i in range(400):  # close gently, then ramp the squeeze
        s = scene.read()
        force = 6.0 if i < 100 else min(grip / 2, 6.0 + 2.0 * (i - 100))
        scene.step(mapper(s.q, s.qd, q, 0.0, scene.bias()), (force, force))
    assert np.all(scene.read().pad_forces > 0.9 * grip / 2)
    return scene, mapper, q


def _turn(scene, mapper, q, torque, grip, seconds, substeps=5):
    """Command a cap torque through J^T at 100 Hz (physics at 500 Hz) for ``seconds``."""
    measured = []
    for _ in range(int(seconds * 100)):
        s = scene.read()
        q_ref = q.copy()
        q_ref[6] = s.q[6]
        tau = mapper(s.q, s.qd, q_ref, torque, scene.bias())
        for _ in range(substeps):
            scene.step(tau, (grip / 2, grip / 2))
        measured.append(scene.read().bottle_torque)
    return np.array(measured)


@pytest.fixture(scope="module")
def held_b4():
    return _gripped_scene("b4", grip=200.0)


def test_static_hold_sensor_tracks_commanded_torque_and_cap_stays(held_b4):
    scene, mapper, q = held_b4
    angle0 = scene.truth().cap_angle
    for torque in (0.5, 1.0, 2.0, 2.6):  # all below b4's 3 N·m seal
        measured = _turn(scene, mapper, q, torque, 200.0, 0.6)
        settled = measured[-20:].mean()
        assert abs(settled - torque) <= 0.05 * torque, (torque, settled)
        # sub-breakaway: the cap does not move (a frictionloss-only seal would creep)
        assert abs(scene.truth().cap_angle - angle0) < 2e-3
        assert scene.cap_hinge.friction.stuck and not scene.cap_hinge.friction.seal_broken


def test_above_breakaway_the_cap_turns_and_kinetic_friction_acts():
    scene, mapper, q = _gripped_scene("b4", grip=280.0)
    # straight to the joint (no line-16 compensation): the 0.7 N·m above b4's 2.7 N·m
    # running torque accelerates the 1.2 kg·m² wrist at about 0.6 rad/s²
    _turn(scene, mapper, q, 3.4, 280.0, 1.2)
    friction = scene.cap_hinge.friction
    assert friction.seal_broken and friction.breaks >= 1
    assert scene.truth().cap_angle > 0.1
    assert scene.truth().cap_rise > 0.0  # the thread lifts the cap


def test_too_little_grip_slips_and_enough_grip_holds():
    # mu F r = 0.8 * 80 N * 0.019 m = 1.2 N·m < the 2 N·m command < b4's 3 N·m seal:
    # the fingers slip around a cap that stays put
    scene, mapper, q = _gripped_scene("b4", grip=80.0)
    q7 = scene.read().q[6]
    _turn(scene, mapper, q, 2.0, 80.0, 0.5)
    wrist = q7 - scene.read().q[6]
    assert wrist > 0.05 and abs(scene.truth().cap_angle) < 2e-3  # 0.8 N·m net on 1.2 kg·m²
    # 250 N gives 3.8 N·m of friction, well above 2 N·m: the wrist barely moves (creep only)
    scene, mapper, q = _gripped_scene("b4", grip=250.0)
    q7 = scene.read().q[6]
    _turn(scene, mapper, q, 2.0, 250.0, 0.5)
    assert q7 - scene.read().q[6] < 0.02



def test_transmitted_torque_is_the_lock_or_contact_rows_of_mujocos_constraint_force():
    """CapHinge reads the lock's row directly (no numpy mask, every physics step): the torque
    is the same as the masked sum over MuJoCo's constraint rows, whose total over all rows is
    MuJoCo's own generalized constraint force on the hinge."""
    import mujoco

    scene, mapper, q = _gripped_scene("b4", grip=280.0)
    hinge, d, nv = scene.cap_hinge, scene.data, scene.model.nv
    contact = [int(getattr(mujoco.mjtConstraint, f"mjCNSTR_CONTACT_{kind}"))
               for kind in ("FRICTIONLESS", "PYRAMIDAL", "ELLIPTIC")]
    seen = {True: 0, False: 0}
    for torque, seconds in ((2.0, 0.3), (3.4, 0.8)):  # held below b4's seal, then sliding
        for _ in range(int(seconds * 100)):
            _turn(scene, mapper, q, torque, 280.0, 0.01)
            rows = d.efc_J.reshape(d.nefc, nv)[:, hinge.dof] * d.efc_force  # (nefc,)
            assert rows.sum() == pytest.approx(d.qfrc_constraint[hinge.dof], abs=1e-9)
            locked = bool(d.eq_active[hinge.lock_id])
            if locked:
                mine = (d.efc_type == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)) & (
                    d.efc_id == hinge.lock_id)
                assert mine.sum() == 1
                expected = -rows[mine].sum()
            else:
                expected = rows[np.isin(d.efc_type, contact)].sum()
            assert hinge.transmitted_torque() == pytest.approx(expected, rel=1e-12, abs=1e-12)
            seen[locked] += 1
    assert seen[True] > 10 and seen[False] > 10  # both cases were checked

# -- episodes -------------------------------------------------------------------------------

def _cfg(**changes):
    return dataclasses.replace(RobotConfig(progress=False, workers=1), **changes)


def test_episodes_are_randomized_reproducibly_and_shared():
    from torchmosaic.robot.episodes import make_episodes

    bottle = load_bottle("b4")
    a = make_episodes(bottle, _cfg(), 20, seed=3)
    b = make_episodes(bottle, _cfg(), 5, seed=3)
    assert a[:5] == b
    # by default the demonstrator's spread: b4's seal 3 +- 0.35 N·m, its thread +- 8 %
    seals = np.array([s.bottle.seal_torque for s in a])
    threads = np.array([s.thread_scale for s in a])
    assert seals.min() >= 2.65 and seals.max() <= 3.35 and seals.std() > 0.1
    assert threads.min() >= 0.92 and threads.max() <= 1.08 and threads.std() > 0.02
    for spec in a:
        assert math.isclose(spec.bottle.seal_torque, 3.0 * spec.friction_scale)
        assert math.isclose(spec.bottle.kinetic_torque, 1.0 * spec.thread_scale)
        assert math.isclose(spec.bottle.restiction_torque, 1.3 * spec.thread_scale)
    assert len({s.grasp_offset for s in a}) == 20
    assert make_episodes(bottle, _cfg(), 3, seed=4)[0] != a[0]
    # the same draws as the demonstrator's re-tightening of a demonstration
    rng = np.random.default_rng([3, 0])
    assert bottle.retightened(rng)[0] == a[0].bottle
    # a number scales every friction torque by one factor, as earlier versions did
    for spec in make_episodes(bottle, _cfg(friction_randomization=0.15), 20, seed=3):
        assert 0.85 <= spec.friction_scale <= 1.15
        assert math.isclose(spec.bottle.kinetic_torque, 1.0 * spec.friction_scale)


def test_ramp_episode_opens_b1():
    from torchmosaic.robot.episodes import make_episodes, ramp_policy_source, run_episode

    cfg = _cfg()
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    result = run_episode(spec, ramp_policy_source(cfg), cfg, cycle_angle=1.6)
    assert result.success, result.reason
    assert result.cycles >= cfg.cycles
    assert result.cap_angle >= spec.bottle.open_angle
    trace = result.trace
    turning = trace["phase"] == 1
    # the wrist reading follows the true cap angle up to noise and slip
    assert np.abs(trace["angle"][turning] - trace["true_angle"][turning]).max() < 0.1
    assert result.sim_time > 0 and result.wall_time > 0


def test_ramp_fails_on_b4_with_a_recorded_reason():
    from torchmosaic.robot.episodes import make_episodes, ramp_policy_source, run_episode

    cfg = _cfg(max_cycles=4, turn_timeout=1.0, ramp_max_torque=2.0)
    spec = make_episodes(load_bottle("b4"), cfg, 1, seed=0)[0]
    result = run_episode(spec, ramp_policy_source(cfg), cfg, cycle_angle=1.6, record=False)
    assert not result.success and result.reason == "max_cycles"
    assert result.cap_angle < 0.01  # 2 N·m never breaks the 3 N·m seal


def test_nan_sensor_reading_stops_the_episode_safely():
    from torchmosaic.robot.episodes import make_episodes, ramp_policy_source, run_episode

    cfg = _cfg()
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    result = run_episode(spec, ramp_policy_source(cfg), cfg, cycle_angle=1.6, fault_time=0.8)
    assert not result.success and result.reason == "nan_reading (joint 7 encoder read nan)"
    assert 0.8 <= result.sim_time < 0.9


def test_nan_in_the_wrist_loop_releases_the_grip_and_names_the_sensor(monkeypatch):
    """A NaN F/T torque in the physics-rate wrist loop (what the policy's a_prev is made of)
    is a measured fault: a failed episode naming the sensor, the hand opened, no crash."""
    from torchmosaic.robot.episodes import make_episodes, ramp_policy_source, run_episode
    from torchmosaic.robot.scene import Scene

    read_wrist, safe_stop = Scene.read_wrist, Scene.safe_stop
    released = []

    def faulty_read_wrist(self):
        q7, qd7, torque = read_wrist(self)
        return q7, qd7, (math.nan if self.time >= 0.8 else torque)

    def recorded_safe_stop(self):
        safe_stop(self)
        released.append(self.data.ctrl[self.finger_act].copy())

    monkeypatch.setattr(Scene, "read_wrist", faulty_read_wrist)
    monkeypatch.setattr(Scene, "safe_stop", recorded_safe_stop)
    cfg = _cfg()
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    result = run_episode(spec, ramp_policy_source(cfg), cfg, cycle_angle=1.6, record=False)
    assert not result.success and result.reason == "nan_reading (F/T torque read nan)"
    assert 0.8 <= result.sim_time < 0.82           # within the control period of the fault
    assert len(released) == 1 and np.all(released[0] <= 0.0)   # no finger squeezes


class _NaN:
    n_modules = 0

    def reset(self):
        pass

    def step(self, *args):
        return np.array([math.nan, 10.0]), np.zeros(0)


def test_a_nan_action_ends_the_episode_and_a_crashing_policy_ends_the_run(exploding_policy):
    """A non-finite action is a measured fault (a recorded failure); an exception in the
    policy is a crash: it raises EpisodeError, never a failed episode."""
    from torchmosaic.robot.episodes import make_episodes, run_episode
    from torchmosaic.robot.errors import EpisodeError

    cfg = _cfg()
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    result = run_episode(spec, ("ramp", {}), cfg, cycle_angle=1.6, policy=_NaN())
    assert not result.success and result.reason == "nan_action"
    with pytest.raises(EpisodeError, match="episode 0 of controller 'ramp' on bottle b1 "
                                           "crashed: FloatingPointError: boom"):
        run_episode(spec, ("ramp", {}), cfg, cycle_angle=1.6, policy=exploding_policy)


def test_grip_and_cap_torque_clamps_are_counted():
    from torchmosaic.robot.controller import RampPolicy
    from torchmosaic.robot.episodes import make_episodes, run_episode

    cfg = _cfg(max_grip=150.0, max_cap_torque=1.5, max_cycles=4)
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    result = run_episode(spec, ("ramp", {}), cfg, cycle_angle=1.6, record=False,
                         policy=RampPolicy(rate=3.0, max_torque=2.0, grip_ratio=110.0))
    assert result.clamps["grip"] > 0 and result.clamps["cap_torque"] > 0
    assert result.peak_grip <= 150.0 and result.peak_cap_torque <= 1.5


def test_evaluation_cli_writes_metrics(tmp_path):
    run_dir = tmp_path / "run"
    _forkserver.run([sys.executable, "-m", "torchmosaic.evaluate", "+exp=b1", "episodes=2",
                     "robot.controllers=[ramp]", "robot.workers=1", "logger.progress=false",
                     "bottle.seal_torque=0.35", f"hydra.run.dir={run_dir}"],
                    check=True, cwd=ROOT, timeout=300)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    robot = metrics["robot"]
    assert robot["bottle"] == "b1" and robot["episodes"] == 2
    entry = robot["controllers"]["ramp"]
    for key in ("success_rate", "cycles_to_open", "time_to_open", "peak_joint_torques",
                "peak_grip", "slip_events", "clamps", "failure_reasons"):
        assert key in entry
    assert entry["success_rate"] == 1.0
    assert robot["real_time_factor"] > 0
    episodes = json.loads((run_dir / "robot/episodes.json").read_text())
    seals = [e["params"]["seal_torque"] / e["params"]["friction_scale"] for e in episodes["ramp"]]
    assert np.allclose(seals, 0.35)  # the command-line bottle override reached the scene
    assert (run_dir / "robot/trace_ramp_0.png").is_file()


def test_robot_evaluation_from_plain_arguments(tmp_path):
    """The library half of ``python -m torchmosaic.evaluate``: no Hydra config, a bottle
    name, a RobotConfig and a folder."""
    import torchmosaic.robot.evaluation as evaluation

    robot = RobotConfig(controllers=["ramp"], workers=1)
    metrics = evaluation.run_robot_evaluation(None, robot, "b1", tmp_path, episodes=1, seed=3)
    assert metrics["bottle"] == "b1" and metrics["episodes"] == 1
    assert set(metrics["controllers"]) == {"ramp"}
    assert "no checkpoint: only the ramp baseline ran" in metrics["notes"]
    assert metrics["bottle_overrides"] == {}
    assert (tmp_path / "robot" / "episodes.json").is_file()
    with pytest.raises(TypeError, match="RobotConfig"):
        evaluation.run_robot_evaluation(None, {"controllers": ["ramp"]}, "b1", tmp_path)


@pytest.mark.slow
def test_training_app_runs_the_robot_evaluation_at_its_end(trained_run, tmp_path):
    """The training hook: a tiny training run through the command line (the session's
    shared one, tests/conftest.py), then run_robot_evaluation into metrics.json."""
    run_dir = trained_run.run
    assert "robot.controllers=[mosaic,single,hard_switch,ramp]" in trained_run.args
    robot = json.loads((run_dir / "metrics.json").read_text())["robot"]
    assert set(robot["controllers"]) == {"mosaic", "single", "hard_switch", "ramp"}
    assert robot["episodes"] == 1 and robot["cycle_angle"] > 0
    for entry in robot["controllers"].values():
        assert 0.0 <= entry["success_rate"] <= 1.0
        assert sum(entry["failure_reasons"].values()) + entry["successes"] == 1
    # the mixers' traces carry their responsibilities
    assert (run_dir / "robot/trace_mosaic_0.png").is_file()
    assert robot["controllers"]["mosaic"]["out_of_data_share"] is not None
    assert robot["controllers"]["mosaic"]["module_agreement"]["share"] is not None

    # the checkpoint alone: its training data cannot be rebuilt (the config points at a
    # folder that does not exist), and the evaluation still has every metric
    import copy

    import torchmosaic.robot.evaluation as evaluation
    from torchmosaic.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(run_dir / "checkpoint.pt")
    assert checkpoint["robot_reference"]["expected"]["b1c3"]
    checkpoint["config"]["data"].update(source="folder", folder=str(tmp_path / "gone"))
    cfg = RobotConfig(controllers=["mosaic", "single"], workers=1, cycles=2, max_cycles=2,
                      progress=False)
    for responsibility in ("joint", "conditional"):
        variant = copy.deepcopy(checkpoint)
        variant["controllers"]["mosaic"]["spec"]["responsibility"] = responsibility
        variant["controllers"]["single"]["spec"]["responsibility"] = responsibility
        out = evaluation.run_robot_evaluation(variant, cfg, "b1", tmp_path / responsibility,
                                              episodes=1, seed=5)
        entry = out["controllers"]["mosaic"]
        assert entry["module_agreement"]["share"] is not None
        assert out["expected_modules"]["source"] == "clustering"
        assert entry["out_of_data_share"] is not None and not out["notes"]
    # one definition of "outside the data" (the single GMM's joint density), whatever the
    # mixer's responsibility option: the same turns score the same
    turns = json.loads((tmp_path / "joint/robot/episodes.json").read_text())["single"][0]["turns"]
    from torchmosaic.checkpoint import load_controllers
    from torchmosaic.robot.metrics import out_of_data_share

    threshold = checkpoint["robot_reference"]["threshold"]
    values = []
    for responsibility in ("joint", "conditional"):
        variant = copy.deepcopy(checkpoint)
        variant["controllers"]["single"]["spec"]["responsibility"] = responsibility
        single = load_controllers(variant)["single"]
        values.append(out_of_data_share(single, turns, threshold))
    assert values[0] == values[1] and values[0] is not None


def test_model_path_loads_another_arm_file_and_names_a_missing_one(tmp_path):
    from torchmosaic.robot.kinematics import ArmKinematics
    from torchmosaic.robot.scene import ARM_FILE, Scene

    copy = tmp_path / "my_iiwa.xml"
    copy.write_text(ARM_FILE.read_text())
    scene = Scene(load_bottle("b1"), CAPS["c3"], arm_path=copy)
    assert scene.model.nu == 9
    assert tuple(ArmKinematics(copy).chain.get_joint_parameter_names())[-1] == "joint7"
    with pytest.raises(FileNotFoundError, match="robot.model_path"):
        Scene(load_bottle("b1"), CAPS["c3"], arm_path=tmp_path / "missing.xml")
    with pytest.raises(ValueError, match="model_path"):
        RobotConfig(model_path="arm.urdf")


def test_offscreen_video_is_written_atomically(tmp_path):
    """render=true's recorder: offscreen frames (MUJOCO_GL=egl) to an MP4 (or GIF) via a
    temporary file, so no half-written video or temporary is left behind."""
    from torchmosaic.data.bottle import CAPS, load_bottle
    from torchmosaic.robot.config import RobotConfig
    from torchmosaic.robot.episodes import _VideoRecorder
    from torchmosaic.robot.scene import Scene

    scene = Scene(load_bottle("b1"), CAPS["c3"])
    recorder = _VideoRecorder(scene, RobotConfig(render_fps=50))
    for _ in range(8):
        recorder()
    assert len(recorder.frames) == 4 and recorder.frames[0].shape == (240, 320, 3)
    written = Path(recorder.write(str(tmp_path / "episode.mp4")))
    assert written.exists() and written.stat().st_size > 1000
    assert written.suffix in (".mp4", ".gif")
    assert [p.name for p in tmp_path.iterdir()] == [written.name]


# calibration: seals 0.24 / 0.48 N·m, 1 / 0 successes: b1's seal 0.30 N·m (docs/calibration.md)
@pytest.mark.calibration
def test_success_versus_seal_on_two_points():
    """The curve's points: the seal set exactly to each factor of the nominal one, every
    controller on the same episodes; a ramp whose plateau lies between the two seals opens
    the weaker one and not the stronger one."""
    from torchmosaic.robot.evaluation import success_versus_seal

    robot = _cfg(controllers=["ramp"], ramp_max_torque=0.42, ramp_grip_ratio=110.0,
                 max_cycles=6)
    curve = success_versus_seal(None, robot, "b1", factors=(0.8, 1.6), episodes=2)
    assert curve["bottle"] == "b1" and curve["episodes"] == 2
    assert curve["seals"] == pytest.approx([0.24, 0.48])
    assert curve["success"] == {"ramp": [1.0, 0.0]}
