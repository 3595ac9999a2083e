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

from torchmosaic.bottle import load_bottle  # noqa: E402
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--bottle", default="b4")
    parser.add_argument("--controller", default="mosaic")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(1)

    cfg = RobotConfig(workers=1, progress=False)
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

    t_pk, t_mj, error = jacobian_peer()
    print(f"\n{'Jacobian (one config)':>22} | {'ours (pk)':>10} | {'peer mj_jacSite':>15} | "
          f"{'ratio':>6} | max |diff|")
    print(f"{'':>22} | {t_pk * 1e6:8.1f}us | {t_mj * 1e6:13.1f}us | {t_pk / t_mj:6.1f} | "
          f"{error:.1e}")


if __name__ == "__main__":
    main()
