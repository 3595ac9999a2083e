"""The success-versus-seal curve: how far beyond its demonstrations each controller opens.

Usage::

    python benchmarks/seal_curve.py CHECKPOINT [CHECKPOINT ...] [--bottles b1,b4]
        [--episodes 10] [--out docs/images/seal_curve.png] [--json FILE]

For each trained bottle (b1, b4) the seal torque is set to 0.7-1.4 times its nominal value
(:data:`torchmosaic.robot.evaluation.SEAL_FACTORS`), exactly, and every controller (MOSAIC,
single, hard switching, the tuned ramp, the human) runs ``--episodes`` randomized episodes
per point. Several checkpoints (data seeds) are pooled: the rates are averaged over them
(the ramp and the human do not depend on the checkpoint, so they run with the first only).
Prints a markdown table and writes the figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAINED = ("b1", "b4")
LEARNED = ("mosaic", "single", "hard_switch")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--bottles", default="b1,b4")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--out", default=str(ROOT / "docs/images/seal_curve.png"))
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    bottles = args.bottles.split(",")
    if any(b not in TRAINED for b in bottles):
        raise SystemExit(f"only the trained bottles {TRAINED}: the unseen ones stay unseen")

    from torchmosaic.data.bottle import load_bottle
    from torchmosaic.robot.config import RobotConfig
    from torchmosaic.robot.evaluation import success_versus_seal

    curves = {}
    for bottle in bottles:
        pooled: dict[str, list[list[float]]] = {}
        result = None
        for i, path in enumerate(args.checkpoints):
            names = list(LEARNED) + (["ramp", "human"] if i == 0 else [])
            robot = dataclasses.replace(RobotConfig(), controllers=names)
            result = success_versus_seal(path, robot, bottle, episodes=args.episodes,
                                         progress=True)
            for name, rates in result["success"].items():
                pooled.setdefault(name, []).append(rates)
        curves[bottle] = {
            "seals": result["seals"], "factors": result["factors"],
            "nominal_seal": result["nominal_seal"], "episodes": args.episodes,
            "checkpoints": len(args.checkpoints),
            "success": {k: [sum(c) / len(c) for c in zip(*v)] for k, v in pooled.items()}}

    for bottle, c in curves.items():
        print(f"\n{bottle} (nominal seal {c['nominal_seal']:.2f} N·m, {c['episodes']} episodes "
              f"per point and controller, learned controllers pooled over "
              f"{c['checkpoints']} checkpoints)\n")
        print("| controller | " + " | ".join(f"{f:g}x ({s:.2f})" for f, s in
                                             zip(c["factors"], c["seals"])) + " |")
        print("|---|" + "---|" * len(c["factors"]))
        for name, rates in c["success"].items():
            print(f"| {name} | " + " | ".join(f"{100 * r:.0f} %" for r in rates) + " |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 3.6), squeeze=False)
    for ax, (bottle, c) in zip(axes[0], curves.items()):
        for name, rates in c["success"].items():
            ax.plot(c["factors"], [100 * r for r in rates], marker="o", label=name,
                    lw=2.5 if name == "mosaic" else 1.2)
        nominal = load_bottle(bottle)
        half = min(nominal.seal_spread_share * nominal.seal_torque,
                   nominal.seal_spread) / nominal.seal_torque
        ax.axvspan(1 - half, 1 + half, color="0.9", zorder=0, label="demonstrated spread")
        ax.set_title(f"{bottle}: success against the seal torque")
        ax.set_xlabel("seal torque / nominal")
        ax.set_ylabel("opened (%)")
        ax.set_ylim(-5, 105)
    axes[0][0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"\nwrote {args.out}")
    if args.json:
        Path(args.json).write_text(json.dumps(curves, indent=1))
    return curves


if __name__ == "__main__":
    main(sys.argv[1:])
