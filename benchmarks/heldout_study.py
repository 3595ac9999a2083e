"""Held-out action error of MOSAIC against the single GMM over several runs.

One run of ``python -m torchmosaic.train`` gives one held-out comparison, and both its
numbers move with the EM seed and the data seed by more than their difference. This script
repeats the learning half (no robot) over EM seeds and data seeds and prints, per run:

- the teacher-forced one-step RMSE (``heldout_rmse``) of ``mosaic``, ``single`` and
  ``hard_switch``, and the ``oracle``: each held-out segment given its own cluster's inverse
  model, the error MOSAIC would reach with perfect responsibilities;
- the rollout RMSE (``heldout_rmse_rollout``: own previous commands fed back);
- the per-cluster teacher-forced RMSE of mosaic, single and the oracle;
- the log-likelihood per sample of the held-out repetition under its own cluster's forward
  and inverse GMMs (``loglik``), and the numbers of Gaussians chosen;

then how many runs each controller beats the single GMM. It is a study, not a speed
benchmark: no peer library takes part.

Usage::

    python benchmarks/heldout_study.py                         # default model, 12 runs
    python benchmarks/heldout_study.py --overrides model=fast  # the test suite's settings
    python benchmarks/heldout_study.py --seeds 0,1 --data-seeds "" --json study.json
    python benchmarks/heldout_study.py --overrides model.selection=heldout   # one criterion
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def _num(value) -> str:
    return "  -   " if value is None else f"{value:.4f}"


def run_once(overrides: list[str]) -> dict:
    """The learning half with ``overrides``; returns the held-out numbers."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from torchmosaic._hydra import register_configs
    from torchmosaic.config import Config, validate
    from torchmosaic.tasks import learn_from_config as learn

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+exp=b4", "robot.evaluate=false", *overrides])
    validate(cfg)
    plain = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(Config), cfg))
    result = learn(plain, progress=False)
    held = result.heldout
    loglik = heldout_log_likelihood(result)
    return {"overrides": overrides,
            # with one module, perfect responsibilities are the mixer itself
            "teacher": {**held["rmse"], "oracle": held["rmse_oracle"].get("mosaic",
                                                                        held["rmse"]["mosaic"])},
            "rollout": dict(held["rmse_rollout"]),
            "by_cluster": held["rmse_by_cluster"],
            "cluster_sizes": [int((result.clustering.labels == j).sum())
                              for j in range(result.clustering.n_clusters)],
            "loglik": loglik,
            "n_components": [f["n_components"] for f in result.module_fits],
            "single_n_components": result.single_fit["n_components"]}


def heldout_log_likelihood(result) -> dict:
    """Log-likelihood per sample of the held-out repetition under the fitted GMMs.

    Each held-out segment is scored by its own cluster's forward and inverse model
    (physical units, ``log_prob`` of the rows of ``forward_data`` / ``inverse_data``).
    Returns ``per_module`` (a list of {"forward", "inverse"} means per sample, None for a
    cluster without held-out segments) and ``pooled`` (over every held-out row).
    """
    import torch

    demos, labels = result.demos, result.clustering.labels
    per_module, sums, counts = [], {"forward": 0.0, "inverse": 0.0}, {"forward": 0, "inverse": 0}
    for j, module in enumerate(result.mosaic.internal_models):
        members = [i for i in result.heldout_indices if int(labels[i]) == j]
        if not members:
            per_module.append(None)
            continue
        entry = {}
        with torch.no_grad():
            for kind, model, rows in (
                    ("forward", module.forward_model, demos.forward_data(members)),
                    ("inverse", module.inverse_model, demos.inverse_data(members))):
                values = model.log_prob(rows)
                entry[kind] = float(values.mean())
                sums[kind] += float(values.sum())
                counts[kind] += values.numel()
        per_module.append(entry)
    return {"per_module": per_module,
            "pooled": {k: sums[k] / max(counts[k], 1) for k in sums}}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2,3,4,5,6", help="EM seeds (data seed 0)")
    parser.add_argument("--data-seeds", default="1,2,3,4,5", help="data seeds (EM seed 0)")
    parser.add_argument("--overrides", nargs="*", default=[],
                        help="extra Hydra overrides for every run, e.g. model=fast")
    parser.add_argument("--json", type=Path, help="also write the runs to this JSON file")
    args = parser.parse_args(argv)
    logging.getLogger("torchmosaic").setLevel(logging.WARNING)

    grid = [[f"seed={s}"] for s in _ints(args.seeds)]
    grid += [[f"data.seed={d}"] for d in _ints(args.data_seeds)]
    runs = []
    header = (f"{'run':13s} {'mosaic':>7s} {'single':>7s} {'hard':>7s} {'oracle':>7s} | "
              f"{'roll M':>7s} {'roll S':>7s} | per cluster: mosaic / single / oracle")
    print(header)
    for extra in grid:
        start = time.perf_counter()
        run = run_once([*args.overrides, *extra])
        run["seconds"] = time.perf_counter() - start
        runs.append(run)
        t, r, c = run["teacher"], run["rollout"], run["by_cluster"]
        oracle = c.get("mosaic_oracle", c["mosaic"])
        clusters = "  ".join(
            f"c{j + 1}({n}) {_num(c['mosaic'][j])}/{_num(c['single'][j])}/{_num(oracle[j])}"
            for j, n in enumerate(run["cluster_sizes"]))
        ll = run["loglik"]["pooled"]
        ks = " ".join(f"{f['forward']}/{f['inverse']}" for f in run["n_components"])
        print(f"{' '.join(extra):13s} {t['mosaic']:7.4f} {t['single']:7.4f} "
              f"{t['hard_switch']:7.4f} {t['oracle']:7.4f} | {r['mosaic']:7.3f} "
              f"{r['single']:7.3f} | {clusters} | loglik fwd {ll['forward']:.3f} "
              f"inv {ll['inverse']:.3f} | K {ks}   ({run['seconds']:.0f} s)", flush=True)

    n = len(runs)
    summary = {
        "teacher_below_single": {k: sum(x["teacher"][k] < x["teacher"]["single"] for x in runs)
                                 for k in ("mosaic", "hard_switch", "oracle")},
        "rollout_below_single": {k: sum(x["rollout"][k] < x["rollout"]["single"] for x in runs)
                                 for k in ("mosaic", "hard_switch")},
        "runs": n,
        "heldout_loglik_mean": {k: sum(x["loglik"]["pooled"][k] for x in runs) / n
                                for k in ("forward", "inverse")},
    }
    print(f"\nbelow the single GMM in {n} runs: teacher-forced "
          + ", ".join(f"{k} {v}/{n}" for k, v in summary["teacher_below_single"].items())
          + "; rollout " + ", ".join(f"{k} {v}/{n}"
                                     for k, v in summary["rollout_below_single"].items()))
    print("held-out log-likelihood per sample (held-out repetitions, own cluster's models), mean "
          "over runs: " + ", ".join(f"{k} {v:.4f}" for k, v in summary["heldout_loglik_mean"].items()))
    if args.json:
        from torchmosaic._io import atomic_write_json

        atomic_write_json(args.json, {"summary": summary, "runs": runs})
        print(f"wrote {args.json}")
    return summary


if __name__ == "__main__":
    main()
