"""Print the README's robot tables from evaluation metrics.json files.

Usage::

    python benchmarks/robot_table.py RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a ``python -m torchmosaic.evaluate`` (or ``torchmosaic.train``) run folder;
its ``metrics.json`` ``robot`` key gives one block of rows. Two tables come out: the outcome
and the strategy (grip, torque, distance to the human), then the honesty checks (tracking,
inputs outside the training data, module agreement).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _fmt(value, digits=1):
    return "-" if value is None else f"{value:.{digits}f}"


def _pct(value):
    return "-" if value is None else f"{100 * value:.0f} %"


def strategy_rows(metrics: dict) -> list[str]:
    robot = metrics.get("robot", metrics)
    out = []
    for name, e in robot["controllers"].items():
        slips = e.get("slip_events")
        per_episode = None if slips is None else slips / robot["episodes"]
        out.append(
            f"| {robot['bottle']} | {name} | {e['successes']}/{robot['episodes']} | "
            f"{_fmt(e.get('cycles_to_open'))} | {_fmt(e.get('time_to_open'))} | "
            f"{_fmt(e.get('turning_peak_grip'), 0)} | {_fmt(e.get('turning_mean_grip'), 0)} | "
            f"{_fmt(e.get('turning_grip_impulse'), 0)} | {_fmt(e.get('turning_peak_torque'), 2)} | "
            f"{_fmt(per_episode)} | {_fmt(e.get('distance_to_human'), 4)} |")
    return out


def honesty_rows(metrics: dict) -> list[str]:
    robot = metrics.get("robot", metrics)
    out = []
    for name, e in robot["controllers"].items():
        tracking = e.get("tracking") or {}
        agreement = (e.get("module_agreement") or {}).get("share")
        out.append(f"| {robot['bottle']} | {name} | {_fmt(tracking.get('torque'), 3)} | "
                   f"{_fmt(tracking.get('grip'), 3)} | {_pct(e.get('out_of_data_share'))} | "
                   f"{_pct(agreement)} |")
    return out


def main(argv: list[str]) -> None:
    runs = [json.loads((Path(folder) / "metrics.json").read_text()) for folder in argv]
    print("| bottle | controller | opened | cycles | time to open (s) | peak grip (N) | "
          "mean grip (N) | grip impulse / cycle (N·s) | peak torque (N·m) | slips / episode | "
          "distance to the human |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for metrics in runs:
        print("\n".join(strategy_rows(metrics)))
    print()
    print("| bottle | controller | torque tracking | grip tracking | steps outside the data | "
          "module agreement |")
    print("|---|---|---|---|---|---|")
    for metrics in runs:
        print("\n".join(honesty_rows(metrics)))


if __name__ == "__main__":
    main(sys.argv[1:])
