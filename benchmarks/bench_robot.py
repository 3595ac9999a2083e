"""Real-time factor of one robot episode, with the controller and pytorch-kinematics in the loop.

    python benchmarks/bench_robot.py [--checkpoint PATH] [--bottle b4] [--controller mosaic]

Runs one episode on one core (torch with one thread) and prints the real-time factor
(simulated / wall time) and the time shares of the physics (MuJoCo steps and the cap hinge
friction), the turning policy (MosaicMixer.step or the ramp) and the kinematics
(pytorch-kinematics Jacobian + J^T w + impedance), for the Jacobian recomputed at every
control step and for the cached one (``robot.jacobian_tolerance``). The peer for the
kinematics is MuJoCo's own ``mj_jacSite`` on the same configurations, in the same process.
Without a checkpoint the policy is the torque-ramp baseline.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchmosaic.data.bottle import load_bottle  # noqa: E402
from torchmosaic.robot.config import RobotConfig  # noqa: E402
from torchmosaic.robot.episodes import (  # noqa: E402
    make_episodes,
    mixer_policy_source,
    ramp_policy_source,
    run_episode,
)
from torchmosaic.robot.kinematics import ArmKinematics  # noqa: E402
from torchmosaic.robot.scene import ARM_FILE, ARM_JOINTS  # noqa: E402


def jacobian_peer(n: int = 300) -> tuple[float, float, float]:
    """Per-call seconds of the pytorch-kinematics Jacobian and of mj_jacSite, and max error."""
    model = mujoco.MjModel.from_xml_path(str(ARM_FILE))
    data = mujoco.MjData(model)
    kinematics = ArmKinematics()
    site = model.site("grasp_site").id
    dofs = [model.joint(j).dofadr[0] for j in ARM_JOINTS]
    rng = np.random.default_rng(0)
    configs = rng.uniform(-1.5, 1.5, size=(n, 7))
    kinematics.jacobian(configs[0])
    start = time.perf_counter()
    ours = [kinematics.jacobian(q).numpy() for q in configs]
    t_pk = (time.perf_counter() - start) / n
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    peer = []
    start = time.perf_counter()
    for q in configs:
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        peer.append(np.vstack([jacp[:, dofs], jacr[:, dofs]]))
    t_mj = (time.perf_counter() - start) / n
    error = max(np.abs(a - b).max() for a, b in zip(ours, peer))
    return t_pk, t_mj, error


class _Profiler:
    """Wall time per part of an episode: wraps named functions, keeps exclusive times.

    Each wrapped function's time goes to its part, less the time of wrapped functions it
    calls (a stack), so the parts add up to the episode's wall time; ``other`` is what no
    wrapped function covers (the control step's own Python: phases, clamps, bookkeeping).
    ``mj_step`` is timed, and each step's state kept, so that :meth:`noslip_share` can step
    the same states again without the noslip solver (the recording's own time is not part of
    the episode's wall time).
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._stack: list[list[float]] = []
        self._undo: list[tuple] = []
        self.discounted = 0.0

    def wrap(self, part: str, owner, name: str) -> None:
        original = getattr(owner, name)
        self._undo.append((owner, name, original))
        profiler = self

        def timed(*args, **kwargs):
            profiler._stack.append([0.0])
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                children = profiler._stack.pop()[0]
                profiler.seconds[part] = profiler.seconds.get(part, 0.0) + elapsed - children
                profiler.calls[part] = profiler.calls.get(part, 0) + 1
                if profiler._stack:
                    profiler._stack[-1][0] += elapsed

        setattr(owner, name, timed)

    def wrap_mj_step(self) -> None:
        """Time ``mujoco.mj_step``, and keep every step's state for :meth:`noslip_share`."""
        original = mujoco.mj_step
        self._undo.append((mujoco, "mj_step", original))
        profiler, spec = self, mujoco.mjtState.mjSTATE_INTEGRATION
        self.states: list = []

        def timed(model, data):
            outer = time.perf_counter()
            state = np.empty(mujoco.mj_stateSize(model, spec))
            mujoco.mj_getState(model, data, state, spec)
            profiler.states.append((model, state, model.eq_data.copy()))
            start = time.perf_counter()
            original(model, data)
            end = time.perf_counter()
            profiler.discounted += start - outer   # the recording's own work
            part = "MuJoCo mj_step"
            profiler.seconds[part] = profiler.seconds.get(part, 0.0) + end - start
            profiler.calls[part] = profiler.calls.get(part, 0) + 1
            if profiler._stack:
                profiler._stack[-1][0] += end - outer

        mujoco.mj_step = timed

    def noslip_share(self) -> float:
        """Share of ``mj_step``'s time that the noslip solver takes, on the episode's states.

        Every recorded state is stepped again (``mj_setState`` then ``mj_step``) with the
        model's noslip iterations and with none; the share is 1 - (time without)/(time with),
        each the fastest of three passes.
        """
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        model = self.states[0][0]
        data = mujoco.MjData(model)
        noslip = model.opt.noslip_iterations

        def replay(iterations: int) -> float:
            model.opt.noslip_iterations = iterations
            stepping = setting = 0.0
            for _, state, eq_data in self.states:
                start = time.perf_counter()
                model.eq_data[:] = eq_data
                mujoco.mj_setState(model, data, state, spec)
                middle = time.perf_counter()
                mujoco.mj_step(model, data)
                stepping += time.perf_counter() - middle
                setting += middle - start
            return stepping

        try:
            times = {n: min(replay(n) for _ in range(3)) for n in (noslip, 0)}
        finally:
            model.opt.noslip_iterations = noslip
        return max(0.0, 1.0 - times[0] / times[noslip])

    def restore(self) -> None:
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()


#: (part, owner, function) of an episode, timed by :class:`_Profiler`.
def _parts():
    from torchmosaic.robot import controller, kinematics, scene, wrist

    return [
        ("cap hinge friction (CapHinge.update)", scene.CapHinge, "update"),
        ("wrist loop, Python (Episode._advance)", controller.Episode, "_advance"),
        ("wrist loop, actuation (Scene.step)", scene.Scene, "step"),
        ("wrist controller (CapTorqueController)", wrist.CapTorqueController, "__call__"),
        ("sensor reads and checks", scene.Scene, "read_wrist"),
        ("sensor reads and checks", scene.Scene, "pad_total"),
        ("sensor reads and checks", scene.Scene, "read"),
        ("sensor reads and checks", scene.Scene, "instability"),
        ("sensor reads and checks", controller.Episode, "_read"),
        ("Jacobian (pytorch-kinematics)", kinematics.ArmKinematics, "jacobian"),
        ("J^T w, impedance, bias, clamps", kinematics.CapTorqueMapper, "__call__"),
        ("J^T w, impedance, bias, clamps", controller.Episode, "_hold"),
        ("J^T w, impedance, bias, clamps", scene.Scene, "bias"),
        ("policy (MosaicMixer.step or ramp)", controller.MixerPolicy, "step"),
        ("policy (MosaicMixer.step or ramp)", controller.RampPolicy, "step"),
        ("logging and ground truth", controller.Episode, "_log"),
        ("logging and ground truth", scene.Scene, "truth"),
    ]


def profile_episode(spec, source, cfg: RobotConfig, cycle_angle: float, record: bool):
    """One episode under :class:`_Profiler`: (result, wall seconds, {part: seconds})."""
    profiler = _Profiler()
    for part, owner, name in _parts():
        profiler.wrap(part, owner, name)
    profiler.wrap_mj_step()
    try:
        start = time.perf_counter()
        result = run_episode(spec, source, cfg, cycle_angle, record=record)
        wall = time.perf_counter() - start - profiler.discounted
    finally:
        profiler.restore()
    seconds = dict(profiler.seconds)
    share = profiler.noslip_share()
    step = seconds.pop("MuJoCo mj_step")
    seconds["MuJoCo mj_step, noslip iterations"] = share * step
    seconds["MuJoCo mj_step, the rest"] = (1.0 - share) * step
    profiler.calls["physics steps"] = profiler.calls.pop("MuJoCo mj_step")
    seconds["control step, other Python (phases, clamps, traces)"] = wall - sum(seconds.values())
    return result, wall, seconds, profiler.calls


def print_profile(result, wall: float, seconds: dict, calls: dict) -> None:
    steps = calls["physics steps"]
    print(f"\nbreakdown of one episode ({result.sim_time:.2f} s simulated, {steps} physics steps, "
          f"{wall:.2f} s wall, real-time factor {result.sim_time / wall:.1f} under the profiler)")
    header = f"{'part':>52} | {'seconds':>7} | {'share':>6} | {'us/step':>7}"
    print(header)
    print("-" * len(header))
    for part, value in sorted(seconds.items(), key=lambda item: -item[1]):
        print(f"{part:>52} | {value:7.3f} | {value / wall:6.1%} | {value / steps * 1e6:7.1f}")
    print(f"{'total':>52} | {wall:7.3f} | {1:6.0%} | {wall / steps * 1e6:7.1f}")
    # what the physics alone allows: the bound on the real-time factor with no Python at all
    physics = sum(v for k, v in seconds.items() if k.startswith("MuJoCo mj_step"))
    budget = result.sim_time / 50.0 / steps - physics / steps
    print(f"MuJoCo's mj_step alone runs this episode at {result.sim_time / physics:.1f}x real "
          f"time; a real-time factor of 50x leaves {budget * 1e6:.1f} us per physics step for "
          f"everything else (now {(wall - physics) / steps * 1e6:.1f} us)")


def pool_speedup(spec_bottle: str, source, cfg: RobotConfig, cycle_angle: float,
                 episodes: int) -> list[tuple[int, float, float]]:
    """Wall seconds of ``episodes`` episodes through run_episodes with 1 and 2 workers."""
    from torchmosaic.robot.episodes import run_episodes

    specs = make_episodes(load_bottle(spec_bottle), cfg, episodes, seed=0)
    rows = []
    for workers in (1, 2):
        trial = dataclasses.replace(cfg, workers=workers, trace_episodes=0)
        start = time.perf_counter()
        results = run_episodes(specs, {"c": source}, trial, cycle_angle)["c"]
        wall = time.perf_counter() - start
        rows.append((workers, wall, sum(r.sim_time for r in results) / wall))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--bottle", default="b4")
    parser.add_argument("--controller", default="mosaic")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--rendered-damping", type=float, default=None,
                        help="robot.rendered_damping (default: the RobotConfig default)")
    parser.add_argument("--profile", action="store_true",
                        help="print the time per part of one episode (the default settings)")
    parser.add_argument("--pool", type=int, default=0, metavar="N",
                        help="also run N episodes with 1 and 2 worker processes")
    args = parser.parse_args()
    torch.set_num_threads(1)

    cfg = RobotConfig(workers=1, progress=False)
    if args.rendered_damping is not None:
        cfg = dataclasses.replace(cfg, rendered_damping=args.rendered_damping)
    if args.checkpoint:
        from torchmosaic.checkpoint import load_checkpoint, load_controllers

        checkpoint = load_checkpoint(args.checkpoint)
        source = mixer_policy_source(load_controllers(checkpoint)[args.controller])
        cycle_angle = float(checkpoint.get("cycle_angle") or 1.6)
        label = args.controller
    else:
        source, cycle_angle, label = ramp_policy_source(cfg), 1.6, "ramp"
    spec = make_episodes(load_bottle(args.bottle), cfg, 1, seed=0)[0]

    rows = []
    for tolerance in (0.0, 0.002):
        trial = dataclasses.replace(cfg, jacobian_tolerance=tolerance)
        for _ in range(args.repeats):
            result = run_episode(spec, source, trial, cycle_angle, record=False)
            timing = result.timings
            wall = result.wall_time
            rows.append((tolerance, result, wall, timing))

    print(f"\nrobot episode: {label} on {args.bottle}c3, physics {1 / cfg.physics_dt:.0f} Hz, "
          f"control {cfg.control_rate_hz:.0f} Hz, one core (torch threads = 1)\n")
    header = (f"{'jacobian':>22} | {'opened':>6} | {'sim s':>6} | {'wall s':>6} | {'RTF':>6} | "
              f"{'physics':>7} | {'policy':>7} | {'kinem.':>7} | {'other':>6} | {'pk calls':>8}")
    print(header)
    print("-" * len(header))
    for tolerance, result, wall, timing in rows:
        shares = [timing[k] / wall for k in ("physics", "policy", "kinematics")]
        name = "every control step" if tolerance == 0 else f"cached, tol {tolerance} rad"
        print(f"{name:>22} | {str(result.success):>6} | {result.sim_time:6.1f} | {wall:6.2f} | "
              f"{result.sim_time / wall:6.1f} | {shares[0]:7.0%} | {shares[1]:7.0%} | "
              f"{shares[2]:7.0%} | {1 - sum(shares):6.0%} | {timing['jacobian_calls']:8d}")

    if args.profile:
        print_profile(*profile_episode(spec, source, cfg, cycle_angle, record=True))
    if args.pool:
        print(f"\n{args.pool} episodes through run_episodes (the process pool)")
        print(f"{'workers':>8} | {'wall s':>7} | {'RTF':>6} | speed-up")
        rows = pool_speedup(args.bottle, source, cfg, cycle_angle, args.pool)
        for workers, wall, rtf in rows:
            print(f"{workers:>8} | {wall:7.2f} | {rtf:6.1f} | {rows[0][1] / wall:5.2f}x")

    t_pk, t_mj, error = jacobian_peer()
    print(f"\n{'Jacobian (one config)':>22} | {'ours (pk)':>10} | {'peer mj_jacSite':>15} | "
          f"{'ratio':>6} | max |diff|")
    print(f"{'':>22} | {t_pk * 1e6:8.1f}us | {t_mj * 1e6:13.1f}us | {t_pk / t_mj:6.1f} | "
          f"{error:.1e}")


if __name__ == "__main__":
    main()
