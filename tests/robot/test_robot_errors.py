"""A crashed episode is an error, not a failure to open (issue 17).

An exception inside the simulator, the kinematics or the policy stops the run with one
block and exit status 3 (never "success 0 %"); the measured faults stay recorded failures;
an incomplete arm MJCF is named part by part before anything runs; and the robot stack is
checked at start-up, before any learning.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests import _forkserver
from torchmosaic.data.bottle import CAPS, load_bottle
from torchmosaic.robot.config import RobotConfig
from torchmosaic.robot.errors import EpisodeError, RobotModelError, RobotStackError

ROOT = Path(__file__).resolve().parents[2]
#: What a MuJoCo binding says when its signature changed under the code.
API_BREAK = ("mj_step(): incompatible function arguments. The following argument types "
             "are supported: ...")


def _run(code: str, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("HYDRA_FULL_ERROR", None)
    return _forkserver.run([sys.executable, "-c", code], cwd=cwd, env=env, timeout=timeout)


def _patched_app(app: str, args: list[str], after: float) -> str:
    """``python -m torchmosaic.<app> ARGS`` with Scene.step raising MuJoCo's TypeError once
    the simulated time passes ``after`` seconds (0: from the first step)."""
    return ("import runpy, sys\n"
            "from torchmosaic.robot.scene import Scene\n"
            "step = Scene.step\n"
            "def broken(self, *a):\n"
            f"    if self.data.time >= {after!r}:\n"
            f"        raise TypeError({API_BREAK!r})\n"
            "    return step(self, *a)\n"
            "Scene.step = broken\n"
            f"sys.argv = ['{app}', *{args!r}]\n"
            f"runpy.run_module('torchmosaic.{app}', run_name='__main__', alter_sys=True)\n")


def _one_block(proc, status: int, *expected: str) -> str:
    err = proc.stderr
    assert proc.returncode == status, proc.stdout[-2000:] + err[-4000:]
    assert "Traceback" not in err and "Error executing job" not in err, err
    assert err.count("stopped by a robot error") == 1 and "fix:" in err, err
    flat = re.sub(r"\s+", " ", err)
    for text in expected:
        assert text in flat, err
    return err


def test_an_episode_crashing_in_the_simulator_stops_evaluate_with_one_message(tmp_path):
    run_dir = tmp_path / "run"
    args = ["+exp=b1", "episodes=2", "robot.controllers=[ramp]", "robot.workers=1",
            "logger.progress=false", f"hydra.run.dir={run_dir}"]
    proc = _run(_patched_app("evaluate", args, after=0.5), tmp_path)
    import mujoco

    err = _one_block(proc, 3, "robot episode 0 of controller 'ramp' on bottle b1 crashed",
                     "TypeError: mj_step(): incompatible function arguments",
                     f"mujoco {mujoco.__version__}", "pip install -c constraints.txt -e .")
    assert "success" not in proc.stdout + err
    assert not (run_dir / "metrics.json").exists()


def test_a_broken_simulator_stops_train_before_any_learning(tmp_path):
    """The start-up check steps the scene: with every mj_step failing, train stops in
    seconds, before the data stage, and leaves no run folder."""
    args = ["+exp=b1", "logger.progress=false", f"data.cache_dir={tmp_path / 'cache'}"]
    proc = _run(_patched_app("train", args, after=0.0), tmp_path, timeout=120)
    _one_block(proc, 3, "robot start-up check: 10 physics steps of the scene failed",
               "pip install -c constraints.txt -e .")
    assert not (tmp_path / "cache").exists()       # no data was made: nothing was learned
    assert not (tmp_path / "outputs").exists()


def test_a_crashing_policy_is_an_episode_error_that_crosses_processes(exploding_policy):
    from torchmosaic.robot.episodes import make_episodes, run_episode

    cfg = RobotConfig(progress=False, workers=1)
    spec = make_episodes(load_bottle("b1"), cfg, 1, seed=0)[0]
    with pytest.raises(EpisodeError) as caught:
        run_episode(spec, ("ramp", {}), cfg, cycle_angle=1.6, policy=exploding_policy,
                    controller="mosaic")
    error = caught.value
    assert (error.controller, error.episode, error.bottle) == ("mosaic", 0, "b1")
    assert error.cause == "FloatingPointError: boom"
    assert "rerun with robot.workers=1" in error.fix   # not an API change: no version advice
    again = pickle.loads(pickle.dumps(error))          # it crosses the process pool
    assert type(again) is EpisodeError and str(again) == str(error)
    assert (again.controller, again.episode, again.fix) == ("mosaic", 0, error.fix)


def test_a_crash_in_a_pool_worker_stops_the_pool_and_reaches_the_parent():
    from torchmosaic.robot.episodes import make_episodes, run_episodes

    cfg = RobotConfig(progress=False, workers=2, controllers=["ramp"])
    specs = make_episodes(load_bottle("b1"), cfg, 2, seed=0)
    broken = ("ramp", {"rate": "fast", "max_torque": 1.0, "grip_ratio": 50.0})
    with pytest.raises(EpisodeError, match="controller 'ramp' on bottle b1 crashed: "
                                           "ValueError") as caught:
        run_episodes(specs, {"ramp": broken}, cfg, cycle_angle=1.6)
    assert caught.value.controller == "ramp" and caught.value.episode in (0, 1)


def _arm_without(tmp_path: Path, *patterns: str) -> Path:
    from torchmosaic.robot.scene import ARM_FILE

    text = ARM_FILE.read_text()
    for pattern in patterns:
        text, n = re.subn(pattern, "", text)
        assert n == 1, pattern
    path = tmp_path / "arm.xml"
    path.write_text(text)
    return path


def test_an_arm_file_without_the_grasp_site_and_a_pad_sensor_is_named_part_by_part(tmp_path):
    from torchmosaic.robot.scene import Scene

    arm = _arm_without(tmp_path, r'<site name="grasp_site"[^>]*/>',
                       r'<touch name="pad_left"[^>]*/>')
    with pytest.raises(RobotModelError) as caught:
        Scene(load_bottle("b1"), CAPS["c3"], arm_path=arm)
    error = caught.value
    assert str(arm) in str(error) and error.path == str(arm)
    assert set(error.missing) == {"site 'grasp_site'", "sensor 'pad_left'"}
    assert "robot.model_path=null" in error.fix


def test_an_incomplete_arm_file_is_a_clean_error_of_evaluate(tmp_path):
    arm = _arm_without(tmp_path, r'<touch name="pad_right"[^>]*/>')
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = _forkserver.run([sys.executable, "-m", "torchmosaic.evaluate", "+exp=b1",
                            "episodes=1", f"robot.model_path={arm}"], cwd=tmp_path, env=env,
                           timeout=120)
    err = proc.stderr
    assert proc.returncode == 2, err
    assert "Traceback" not in err and "stopped by a robot model error" in err, err
    flat = re.sub(r"\s+", " ", err)
    assert "lacks 1 of the parts the cap-opening scene needs: sensor 'pad_right'" in flat
    assert "field: robot.model_path" in flat and f"file: {arm}" in flat
    assert not (tmp_path / "outputs").exists()


def test_the_start_up_check_passes_on_the_installed_stack_and_names_a_missing_library(
        monkeypatch):
    from torchmosaic.robot.preflight import check_robot_stack

    report = check_robot_stack(RobotConfig(), load_bottle("b1"))
    assert report["versions"]["mujoco"] != "missing" and report["seconds"] < 30
    real_import = __import__

    def no_kinematics(name, *args, **kwargs):
        if name.startswith("pytorch_kinematics"):
            raise ModuleNotFoundError("No module named 'pytorch_kinematics'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr("builtins.__import__", no_kinematics)
    with pytest.raises(RobotStackError, match="import pytorch_kinematics failed") as caught:
        check_robot_stack(RobotConfig(), load_bottle("b1"))
    assert "pip install -c constraints.txt -e ." in caught.value.fix


def test_metrics_count_only_episodes_that_ran_to_their_end(tmp_path):
    """A recorded failure (here max_cycles: 2 N·m never breaks b4's seal) is in
    failure_reasons and in the rate's denominator; nothing else is."""
    import torchmosaic.robot.evaluation as evaluation

    robot = RobotConfig(controllers=["ramp"], workers=1, progress=False, max_cycles=4,
                        turn_timeout=0.5, ramp_max_torque=2.0)
    metrics = evaluation.run_robot_evaluation(None, robot, "b4", tmp_path, episodes=1)
    ramp = metrics["controllers"]["ramp"]
    assert ramp["success_rate"] == 0.0 and ramp["failure_reasons"] == {"max_cycles": 1}
    episodes = json.loads((tmp_path / "robot" / "episodes.json").read_text())["ramp"]
    assert [e["reason"] for e in episodes] == ["max_cycles"]
