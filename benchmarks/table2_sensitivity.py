"""How much of Table 2 is calibration: the clustering chain under other bottle parameters.

The synthetic demonstrator's bottle parameters are partly sourced and partly calibrated so
that the clustering reproduces the paper's Table 2 (docs/calibration.md lists which is
which). This script runs the chain the clustering sees (synthesize -> preprocess ->
path-normalized soft-DTW divergence -> the threshold rule -> Algorithm 1; no GMMs, no
robot) on several data seeds for:

- ``defaults``: the bottles of ``conf/bottle/*.yaml``;
- ``sourced``: every parameter that has a sourced or suggested value set to it
  (shared/reference/bottle-cap-physics.md, "Suggested simulator defaults": seals 0.6 /
  1.2 / 2.0 / 4.0 N·m, kinetic torque 0.35 x seal, b4 0.25 x, re-stiction 1.3 x kinetic),
  the unsourced ones (seal drag, its release angle, b4's slope) left at their defaults;
- single sourced values: b1's seal at the low end of the sourced removal range (0.54 N·m),
  b4's kinetic torque at 0.25 x seal, no seal drag;
- each calibrated parameter at 0.8 x and 1.2 x its value, all else at the defaults (a
  kinetic torque moves its bottle's re-stiction torque with it, which keeps the 1.3 x rule;
  ``seal_drag`` stops at its upper bound 1);
- ``defaults, zscore``: the default bottles with ``data.feature_scale=zscore``.

For each it prints how many seeds give Table 2 exactly (3 clusters, ARI 1 against the
table's membership), the mean and smallest adjusted Rand index against Table 2, and the
numbers of clusters found. It is a study, not a speed benchmark.

Usage::

    python benchmarks/table2_sensitivity.py                 # seeds 0-4, about 5 minutes
    python benchmarks/table2_sensitivity.py --seeds 0,1 --only defaults,sourced
    python benchmarks/table2_sensitivity.py --json sensitivity.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

#: The bottle parameters calibrated so that the chain gives Table 2 (docs/calibration.md).
CALIBRATED = [
    ("b1", "seal_torque"), ("b1", "kinetic_torque"),
    ("b2", "kinetic_torque"),
    ("b3", "seal_torque"), ("b3", "kinetic_torque"),
    ("b4", "seal_torque"), ("b4", "kinetic_torque"), ("b4", "kinetic_slope"),
    ("all", "seal_drag"), ("all", "seal_release_angle"),
]
TRAINED = ("b1", "b2", "b3", "b4")
_SOURCED_SEAL = {"b1": 0.6, "b2": 1.2, "b3": 2.0, "b4": 4.0}


def table2_labels(demos) -> torch.Tensor:
    """The paper's Table 2 from the setup and phase of each segment, shape (N,)."""
    out = []
    for s in demos:
        if s.setup == "b4c3" and s.phase == 1:
            out.append(0)  # phase I of the adhesive bottle
        elif (s.phase == 1 and s.bottle != "b1") or (s.setup == "b4c3" and s.phase == 2):
            out.append(1)  # phase I of b2/b3, phase II of b4
        else:
            out.append(2)  # phase I of b1, phase II of b1-b3
    return torch.tensor(out)


def _defaults() -> dict:
    from torchmosaic.data.bottle import load_bottle

    return {name: load_bottle(name) for name in TRAINED}


def _scaled(bottle, field: str, factor: float):
    value = getattr(bottle, field) * factor
    if field == "seal_drag":
        return bottle.replace(seal_drag=min(value, 1.0))
    if field == "kinetic_torque":
        ratio = bottle.restiction_torque / bottle.kinetic_torque
        restiction = min(value * ratio, bottle.seal_torque)
        return bottle.replace(kinetic_torque=value, restiction_torque=restiction)
    if field == "seal_torque":
        return bottle.replace(seal_torque=max(value, bottle.restiction_torque))
    return bottle.replace(**{field: value})


def scenarios() -> dict[str, tuple[dict, str]]:
    """Name -> (bottles by name, feature scale)."""
    base = _defaults()
    out: dict[str, tuple[dict, str]] = {"defaults": (base, "physical")}
    sourced = {}
    for name, bottle in base.items():
        seal = _SOURCED_SEAL[name]
        kinetic = (0.25 if name == "b4" else 0.35) * seal
        sourced[name] = bottle.replace(seal_torque=seal, kinetic_torque=kinetic,
                                       restiction_torque=1.3 * kinetic)
    out["sourced"] = (sourced, "physical")
    out["b1.seal_torque=0.54"] = ({**base, "b1": base["b1"].replace(seal_torque=0.54)},
                                  "physical")
    b4 = base["b4"]
    kinetic = 0.25 * b4.seal_torque
    out["b4.kinetic_torque=0.25 x seal"] = (
        {**base, "b4": b4.replace(kinetic_torque=kinetic,
                                  restiction_torque=kinetic * b4.restiction_torque
                                  / b4.kinetic_torque)}, "physical")
    out["seal_drag=0"] = ({k: b.replace(seal_drag=0.0) for k, b in base.items()}, "physical")
    for bottle_name, field in CALIBRATED:
        for factor in (0.8, 1.2):
            names = TRAINED if bottle_name == "all" else (bottle_name,)
            changed = {**base, **{n: _scaled(base[n], field, factor) for n in names}}
            out[f"{bottle_name}.{field} x{factor}"] = (changed, "physical")
    out["defaults, zscore"] = (base, "zscore")
    return out


def run_chain(bottles: dict, feature_scale: str, seed: int) -> dict:
    """Synthesize, preprocess, cluster; return the ARI against Table 2 and the clusters."""
    from torchmosaic.cluster import adjusted_rand_index
    from torchmosaic.config import ClusterConfig
    from torchmosaic.data import preprocess, synthesize
    from torchmosaic.pipeline import discover_modules
    from torchmosaic.tasks.bottle.demonstrations import zscore_feature_scale

    demos = preprocess(synthesize(seed=seed, bottles=bottles))
    if feature_scale == "zscore":
        demos.feature_scale = zscore_feature_scale(demos)
    _, threshold, clustering = discover_modules(demos.episodes(), demos.task, ClusterConfig(),
                                                groups=demos.groups(),
                                                scale=demos.feature_scale)
    ari = adjusted_rand_index(clustering.labels, table2_labels(demos))
    sizes = sorted(torch.bincount(clustering.labels).tolist(), reverse=True)
    return {"ari": ari, "n_clusters": clustering.n_clusters, "sizes": sizes,
            "threshold": threshold,
            "table2": clustering.n_clusters == 3 and abs(ari - 1.0) < 1e-9}


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2,3,4", help="data seeds")
    parser.add_argument("--only", default="", help="comma-separated scenario names (default: all)")
    parser.add_argument("--json", type=Path, help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    seeds = _ints(args.seeds)
    todo = scenarios()
    if args.only:
        wanted = [n.strip() for n in args.only.split(",")]
        unknown = [n for n in wanted if n not in todo]
        if unknown:
            parser.error(f"--only: unknown scenario(s) {unknown}; known: {list(todo)}")
        todo = {n: todo[n] for n in wanted}
    print(f"| scenario | Table 2 reproduced | ARI vs Table 2, mean (min) | clusters per seed "
          f"(seeds {','.join(map(str, seeds))}) |")
    print("|---|---|---|---|")
    results = {}
    for name, (bottles, scale) in todo.items():
        start = time.perf_counter()
        runs = [run_chain(bottles, scale, seed) for seed in seeds]
        results[name] = {"runs": runs, "seconds": time.perf_counter() - start,
                         "bottles": {k: vars(b) for k, b in bottles.items()},
                         "feature_scale": scale}
        aris = [r["ari"] for r in runs]
        hits = sum(r["table2"] for r in runs)
        print(f"| {name} | {hits} of {len(runs)} | {sum(aris) / len(aris):.3f} "
              f"({min(aris):.3f}) | {', '.join(str(r['n_clusters']) for r in runs)} |",
              flush=True)
    if args.json:
        from torchmosaic._io import atomic_write_json

        atomic_write_json(args.json, {"seeds": seeds, "scenarios": results})
        print(f"wrote {args.json}")
    return results


if __name__ == "__main__":
    main()
