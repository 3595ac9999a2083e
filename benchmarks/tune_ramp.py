"""Tune the torque-ramp baseline on the training bottles (b1, b4): the procedure of
``torchmosaic.robot.episodes.tune_ramp``, with seeds disjoint from the evaluation's.

    python benchmarks/tune_ramp.py [--episodes 10] [--seed 1000] [--cycle-angle 1.7]

Prints every trial and the result to put into ``conf/robot/default.yaml``
(``ramp_max_torque``, ``ramp_grip_ratio``).
"""

import argparse
import json
import time

from torchmosaic.robot.config import RobotConfig
from torchmosaic.robot.episodes import tune_ramp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--cycle-angle", type=float, default=None,
                        help="turning angle per cycle (rad); default: the tuning default")
    args = parser.parse_args()
    start = time.perf_counter()
    result = tune_ramp(RobotConfig(progress=False), episodes=args.episodes, seed=args.seed,
                       cycle_angle=args.cycle_angle, progress=True)
    print(json.dumps({k: v for k, v in result.items() if k != "trials"}, indent=2))
    print(f"{len(result['trials'])} trials in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
