"""The candidate causes of the b4 stall, measured on the trained bottles only (issue 18).

Usage::

    python benchmarks/robot_ablation.py CHECKPOINT [CHECKPOINT ...] [--episodes 20]
        [--bottles b1,b4] [--variants default,inputs=all,...] [--out FILE.json]

Each CHECKPOINT is a ``python -m torchmosaic.train`` run's ``checkpoint.pt`` (one per data
seed). A variant changes the trained MOSAIC mixer without retraining (the EM fits do not
depend on these options):

- ``inputs=chain|state_gate|state|all``: what every inverse model's command is conditioned on
  (``model.inverse_inputs``; ``all`` is the paper's GMR);
- ``desired=progress|reference|constant``, ``responsibility=joint|conditional``,
  ``filter_domain=log_likelihood|responsibility``: the mixer's options;
- ``offset=X``: Algorithm 2 line 16's compensation torque, ``mixer.action_offset=[X,0]``
  (X N·m added to the commanded torque);
- ``smoothing=A``: the responsibility filter's coefficient (``mixer.smoothing``);
- ``damping=B``: the robot's, not the models': the wrist's rendered hand damping about the
  mixer's planned speed (``robot.rendered_damping``, N·m·s/rad). It applies to every
  mixer (MOSAIC here); the human is the demonstrator and does not change.

Several changes join with ``+`` (``inputs=all+desired=reference``). Only b1 and b4 (the
trained bottles) are accepted: the unseen bottles stay unseen for every choice made here
(``benchmarks/robot_table.py`` runs them once, at the end). The episodes are those of the
robot evaluation (seed 0, the demonstrator's spread), MOSAIC and the human on the same ones.
Prints one markdown row per (checkpoint, variant, bottle) and, with ``--out``, writes them
as JSON.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

TRAINED = ("b1", "b4")
MIXER_OPTIONS = ("desired", "responsibility", "filter_domain")


ROBOT_OPTIONS = {"damping": "rendered_damping"}


def robot_changes(variant: str) -> dict:
    """The RobotConfig fields that ``variant`` sets (its ``damping=`` part)."""
    changes = {}
    for change in variant.split("+"):
        key, _, value = change.partition("=")
        if key in ROBOT_OPTIONS:
            changes[ROBOT_OPTIONS[key]] = float(value)
    return changes


def variant_checkpoint(checkpoint: dict, variant: str) -> dict:
    """A copy of ``checkpoint`` whose MOSAIC mixer has the changes of ``variant``."""
    out = copy.deepcopy(checkpoint)
    if variant == "default":
        return out
    spec = out["controllers"]["mosaic"]["spec"]
    for change in variant.split("+"):
        key, _, value = change.partition("=")
        if key in ROBOT_OPTIONS:
            continue
        if key == "inputs":
            for module in spec["modules"]:
                module["inverse_inputs"] = value
        elif key in MIXER_OPTIONS:
            spec[key] = value
        elif key == "smoothing":
            spec["smoothing"] = float(value)
        elif key == "offset":
            d_a = spec["modules"][0]["d_a"]
            spec["action_offset"] = [float(value)] + [0.0] * (d_a - 1) if float(value) else None
        else:
            raise SystemExit(f"unknown variant key {key!r} in {variant!r}; use inputs=, "
                             f"offset=, smoothing=, damping= or one of {MIXER_OPTIONS}")
    return out


def row(label: str, bottle: str, robot: dict) -> dict:
    mosaic = robot["controllers"]["mosaic"]
    human = robot["controllers"].get("human", {})
    return {
        "run": label, "bottle": bottle, "episodes": robot["episodes"],
        "successes": mosaic["successes"], "peak_torque": mosaic.get("turning_peak_torque"),
        "mean_grip": mosaic.get("turning_mean_grip"),
        "grip_impulse": mosaic.get("turning_grip_impulse"),
        "out_of_data": mosaic.get("out_of_data_share"),
        "agreement": (mosaic.get("module_agreement") or {}).get("share"),
        "torque_tracking": (mosaic.get("tracking") or {}).get("torque"),
        "distance_to_human": mosaic.get("distance_to_human"),
        "cycles": mosaic.get("cycles_to_open"), "time_to_open": mosaic.get("time_to_open"),
        "human_time_to_open": human.get("time_to_open"),
        "human_successes": human.get("successes"),
        "human_mean_grip": human.get("turning_mean_grip"),
    }


def _fmt(value, digits=2, pct=False):
    if value is None:
        return "-"
    return f"{100 * value:.0f} %" if pct else f"{value:.{digits}f}"


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--bottles", default="b1,b4")
    parser.add_argument("--variants", default="default")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    bottles = args.bottles.split(",")
    unseen = [b for b in bottles if b not in TRAINED]
    if unseen:
        raise SystemExit(f"{unseen}: only the trained bottles {TRAINED} are run here; the "
                         "unseen ones are run once, at the end, by benchmarks/robot_table.py")

    import dataclasses

    from torchmosaic.checkpoint import load_checkpoint
    from torchmosaic.robot.config import RobotConfig
    from torchmosaic.robot.evaluation import run_robot_evaluation

    robot_cfg = dataclasses.replace(RobotConfig(), controllers=["mosaic", "human"],
                                    progress=False, trace_episodes=0)
    rows = []
    print("| checkpoint | variant | bottle | opened | peak torque (N·m) | mean grip (N) | "
          "grip impulse / cycle (N·s) | outside the data | module agreement | "
          "torque tracking | distance to the human | time to open (s) (human) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for path in args.checkpoints:
        base = load_checkpoint(path)
        for variant in args.variants.split(","):
            checkpoint = variant_checkpoint(base, variant)
            for bottle in bottles:
                with tempfile.TemporaryDirectory() as tmp:
                    cfg = dataclasses.replace(robot_cfg, **robot_changes(variant))
                    robot = run_robot_evaluation(checkpoint, cfg, bottle, tmp,
                                                 episodes=args.episodes, seed=0)
                r = row(f"{path} [{variant}]", bottle, robot)
                r.update(checkpoint=path, variant=variant)
                rows.append(r)
                print(f"| {Path(path).parent.name} | {variant} | {bottle} | "
                      f"{r['successes']}/{r['episodes']} | {_fmt(r['peak_torque'])} | "
                      f"{_fmt(r['mean_grip'], 0)} | {_fmt(r['grip_impulse'], 0)} | "
                      f"{_fmt(r['out_of_data'], pct=True)} | {_fmt(r['agreement'], pct=True)} | "
                      f"{_fmt(r['torque_tracking'], 3)} | {_fmt(r['distance_to_human'], 4)} | "
                      f"{_fmt(r['time_to_open'], 1)} ({_fmt(r['human_time_to_open'], 1)}) |",
                      flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
