"""Print the README's robot tables from evaluation metrics.json files, or run them.

Usage::

    python benchmarks/robot_table.py RUN_DIR [RUN_DIR ...]
    python benchmarks/robot_table.py --run CHECKPOINT [CHECKPOINT ...] --bottles b1,b4,b5,b6
        [--episodes 20] [--out DIR]

Each RUN_DIR is a ``python -m torchmosaic.evaluate`` (or ``torchmosaic.train``) run folder;
its ``metrics.json`` ``robot`` key gives one block of rows. Two tables come out: the outcome
and the strategy (grip, torque, distance to the human), then the honesty checks (tracking,
inputs outside the training data, module agreement).

``--run`` evaluates every checkpoint (one per data seed) on every bottle itself, with the
defaults (20 episodes, seed 0, every controller), writes each run into ``--out`` and prints
the two tables per checkpoint, then MOSAIC's acceptance figures per seed and pooled. This is
the one run of the unseen bottles (b5, b6): every choice was made before it, on b1 and b4.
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


ACCEPTANCE = ("success >= 95 %, module agreement >= 80 %, outside the data <= 25 %, torque "
              "and grip tracking < 0.10, closer to the human than single, hard_switch and "
              "ramp, grip impulse <= the ramp's")


def acceptance_row(seed: str, robot: dict) -> str:
    c = robot["controllers"]
    m = c["mosaic"]
    tracking = m.get("tracking") or {}
    distance = m.get("distance_to_human")
    closer = all(distance is not None and c[k].get("distance_to_human") is not None
                 and distance < c[k]["distance_to_human"]
                 for k in ("single", "hard_switch", "ramp") if k in c)
    impulse = m.get("turning_grip_impulse")
    ramp_impulse = (c.get("ramp") or {}).get("turning_grip_impulse")
    agreement = (m.get("module_agreement") or {}).get("share")
    return (f"| {seed} | {robot['bottle']} | {m['successes']}/{robot['episodes']} | "
            f"{_pct(agreement)} | {_pct(m.get('out_of_data_share'))} | "
            f"{_fmt(tracking.get('torque'), 3)} / {_fmt(tracking.get('grip'), 3)} | "
            f"{'yes' if closer else 'no'} | {_fmt(impulse, 0)} / {_fmt(ramp_impulse, 0)} |")


def run(checkpoints: list[str], bottles: list[str], episodes: int, out: Path) -> list[dict]:
    from torchmosaic.robot.config import RobotConfig
    from torchmosaic.robot.evaluation import run_robot_evaluation

    runs = []
    for path in checkpoints:
        for bottle in bottles:
            folder = out / f"{Path(path).parent.name}_{bottle}"
            folder.mkdir(parents=True, exist_ok=True)
            robot = run_robot_evaluation(path, RobotConfig(progress=False), bottle, folder,
                                         episodes=episodes, seed=0)
            metrics = {"checkpoint": str(path), "robot": robot}
            (folder / "metrics.json").write_text(json.dumps(metrics, indent=1))
            runs.append(metrics)
            print(f"ran {path} on {bottle}: MOSAIC "
                  f"{robot['controllers']['mosaic']['successes']}/{episodes}", flush=True)
    return runs


def tables(runs: list[dict]) -> None:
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


def main(argv: list[str]) -> None:
    if argv and argv[0] == "--run":
        import argparse

        parser = argparse.ArgumentParser()
        parser.add_argument("--run", nargs="+", required=True)
        parser.add_argument("--bottles", default="b1,b4,b5,b6")
        parser.add_argument("--episodes", type=int, default=20)
        parser.add_argument("--out", default="outputs/robot_table")
        args = parser.parse_args(argv)
        runs = run(args.run, args.bottles.split(","), args.episodes, Path(args.out))
        import subprocess

        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, cwd=Path(__file__).resolve().parents[1]).stdout
        print(f"\ncommit {commit.strip()}, {args.episodes} episodes per bottle, seed 0\n")
        for path in args.run:
            print(f"\n### {path}\n")
            tables([m for m in runs if m["checkpoint"] == str(path)])
        print(f"\nMOSAIC's acceptance ({ACCEPTANCE}):\n")
        print("| checkpoint | bottle | opened | module agreement | outside the data | "
              "tracking torque / grip | closer to the human | grip impulse mosaic / ramp |")
        print("|---|---|---|---|---|---|---|---|")
        for m in runs:
            print(acceptance_row(Path(m["checkpoint"]).parent.name, m["robot"]))
        pooled: dict[str, list[int]] = {}
        for m in runs:
            r = m["robot"]
            pooled.setdefault(r["bottle"], []).append(r["controllers"]["mosaic"]["successes"])
        print("\npooled over the checkpoints: " + ", ".join(
            f"{b} {sum(v)}/{len(v) * args.episodes}" for b, v in pooled.items()))
        return
    tables([json.loads((Path(folder) / "metrics.json").read_text()) for folder in argv])


if __name__ == "__main__":
    main(sys.argv[1:])
