"""Print the README's robot comparison table from evaluation metrics.json files.

Usage::

    python benchmarks/robot_table.py RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a ``python -m torchmosaic.evaluate`` (or ``torchmosaic.train``) run folder;
its ``metrics.json`` ``robot`` key gives one block of rows.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _fmt(value, digits=1):
    return "-" if value is None else f"{value:.{digits}f}"


def _clamps(clamps) -> str:
    if isinstance(clamps, dict):
        return f"{clamps.get('total', '-')} (grip {clamps.get('grip', 0)})"
    return str(clamps)


def rows(metrics: dict) -> list[str]:
    robot = metrics.get("robot", metrics)
    out = []
    for name, entry in robot["controllers"].items():
        out.append(
            f"| {robot['bottle']} | {name} | {entry['successes']}/{robot['episodes']} | "
            f"{_fmt(entry.get('cycles_to_open'))} | {_fmt(entry.get('time_to_open'))} | "
            f"{_fmt(entry.get('mean_peak_grip'), 0)} | {_fmt(entry.get('mean_slip_events'))} | "
            f"{_clamps(entry.get('clamps'))} |"
        )
    return out


def main(argv: list[str]) -> None:
    print("| bottle | controller | opened | cycles to open | time to open (s) | "
          "mean peak grip (N) | slips / episode | clamps |")
    print("|---|---|---|---|---|---|---|---|")
    for folder in argv:
        metrics = json.loads((Path(folder) / "metrics.json").read_text())
        print("\n".join(rows(metrics)))


if __name__ == "__main__":
    main(sys.argv[1:])
