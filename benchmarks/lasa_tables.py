"""Markdown tables (docs/lasa.md) from the metrics.json of LASA runs.

Run ``python -m torchmosaic.train +exp=lasa hydra.run.dir=<dir>`` (optionally with
``lasa.shapes=[...]``), then ``python benchmarks/lasa_tables.py <dir> [<dir> ...]``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

NAMES = ("mosaic", "single", "single_pooled", "hard_switch", "own_module", "gmr_policy")


def table(metrics: dict) -> str:
    head = (f"Pool {', '.join(metrics['shapes'])}: {metrics['n_demos']} demonstrations, "
            f"{metrics['n_patterns']} patterns -> {metrics['n_modules']} modules "
            f"(threshold {metrics['threshold']:.3g}, {metrics['threshold_rule']}), "
            f"ARI {metrics['ari']:.3f}\n\n")
    rows = ["| held-out demo | " + " | ".join(f"SEA {n}" for n in NAMES) + " | "
            + " | ".join(f"DTW {n}" for n in NAMES) + " | own module share |",
            "|---" * (2 * len(NAMES) + 2) + "|"]
    for e in metrics["heldout"]:
        rows.append(f"| {e['demo']} | " + " | ".join(f"{e['sea'][n]:.0f}" for n in NAMES)
                    + " | " + " | ".join(f"{e['dtw'][n]:.2f}" for n in NAMES)
                    + f" | {e['own_module_share']:.2f} |")
    rows.append("| **mean** | " + " | ".join(f"**{metrics['sea_mean'][n]:.0f}**" for n in NAMES)
                + " | " + " | ".join(f"**{metrics['dtw_mean'][n]:.2f}**" for n in NAMES)
                + " | |")
    seconds = sum(v for v in metrics["stage_seconds"].values())
    return head + "\n".join(rows) + f"\n\n(stages {seconds:.0f} s)\n"


def main(argv):
    for folder in argv:
        print(table(json.loads((Path(folder) / "metrics.json").read_text())))


if __name__ == "__main__":
    main(sys.argv[1:])
