"""The training app: ``python -m torchmosaic.train +exp=b4``.

A thin Hydra wrapper around :func:`train`. It composes ``conf/config.yaml`` (schemas from
:mod:`torchmosaic.config`, registered in Hydra's ConfigStore by :mod:`torchmosaic._hydra`),
runs the learning half (:func:`torchmosaic.pipeline.learn`), and writes into the Hydra run
folder:

- ``checkpoint.pt`` (load with :func:`torchmosaic.checkpoint.load_checkpoint`);
- ``metrics.json`` (``n_modules``, ``clusters``, ``n_components``, ``heldout_rmse``,
  ``stage_seconds``, ``robot``, ...);
- the figures as PNGs and ``table2.md``;
- TensorBoard logs under ``tensorboard/`` (flushed at every stage boundary, with the
  stage's seconds as ``stage_seconds/<stage>``, and closed on SIGTERM).

If ``robot.evaluate`` is true it then calls
:func:`torchmosaic.robot.evaluation.run_robot_evaluation` (checkpoint, RobotConfig, bottle,
run folder) and stores the result under ``metrics["robot"]``. The app returns
``metrics[objective]`` so sweepers (``-m``, ``hparams_search=mosaic_optuna``) can optimize it.
A sweep point stopped by bad input returns None instead (recorded in its folder's
``failed.json``) and the sweep goes on; see :func:`torchmosaic._hydra.job_errors`.
"""

from __future__ import annotations

import logging
import math
import time
from datetime import datetime
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchmosaic._hydra import (
    CONFIG_NAME,
    CONFIG_PATH,
    config_help,
    hydra_run_dir,
    job_errors,
    register_configs,
    robot_arguments,
)
from torchmosaic._io import atomic_write_json, atomic_write_text
from torchmosaic._version import __version__
from torchmosaic.checkpoint import save_checkpoint
from torchmosaic.cli import preflight, prepare_run_dir, release_run_dir, tensorboard_writer
from torchmosaic.config import Config, ConfigError, validate
from torchmosaic.pipeline import LearningResult, learn
from torchmosaic.progress import bar

__all__ = ["train", "main", "register_configs", "metrics_from_result", "prepare_run_dir",
           "release_run_dir", "hydra_run_dir"]

log = logging.getLogger("torchmosaic")


def _lookup(metrics: dict, dotted: str):
    node = metrics
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise KeyError(f"objective={dotted!r} is not a key of metrics.json (top-level keys "
                           f"{sorted(metrics)}); set objective=heldout_rmse.mosaic")
        node = node[part]
    return node


def metrics_from_result(result: LearningResult) -> dict:
    """The metrics.json content of a learning run (without ``robot``)."""
    demos = result.demos
    labels = result.clustering.labels.tolist()
    clusters = []
    for j in range(result.clustering.n_clusters):
        members = [i for i, c in enumerate(labels) if c == j]
        clusters.append({
            "size": len(members),
            "labels": sorted({demos[i].label for i in members}),
            "segments": [f"{demos[i].label}_r{demos[i].repetition}" for i in members],
        })
    n_components = [{"forward": f["n_components"]["forward"],
                     "inverse": f["n_components"]["inverse"]} for f in result.module_fits]
    metrics = {
        "n_modules": result.clustering.n_clusters,
        "clusters": clusters,
        "n_components": n_components,
        "heldout_rmse": dict(result.heldout["rmse"]),
        "stage_seconds": dict(result.stage_seconds),
        "robot": None,
        "heldout_rmse_rollout": result.heldout["rmse_rollout"],
        "heldout_rmse_torque": result.heldout["rmse_torque"],
        "heldout_rmse_grip": result.heldout["rmse_grip"],
        "heldout_module_accuracy": result.heldout["module_accuracy"],
        "heldout_rmse_by_cluster": result.heldout["rmse_by_cluster"],
        "heldout_rmse_oracle": result.heldout["rmse_oracle"],
        "single_n_components": result.single_fit["n_components"],
        # the criterion that chose each model's number of Gaussians, and the choice
        "model_selection": {
            "criterion": result.selection,
            "modules": [{kind: {"criterion": f.get("selection", "bic"),
                                "n_components": f["n_components"][kind]}
                         for kind in ("forward", "inverse")} for f in result.module_fits],
            "single": {kind: {"criterion": result.single_fit.get("selection", "bic"),
                              "n_components": result.single_fit["n_components"][kind]}
                       for kind in ("forward", "inverse")},
        },
        "threshold": result.threshold,
        "clustering_passes": result.clustering.n_passes,
        "bic": [{kind: {str(k): v for k, v in curve.items()} for kind, curve in f["bic"].items()}
                for f in result.module_fits],
        "cycle_angle": result.cycle_angle,
        "n_segments": {"total": len(demos), "train": len(result.train_indices),
                       "heldout": len(result.heldout_indices)},
        "data_source": result.data_source,
    }
    if result.gradient is not None:
        metrics["gradient"] = {k: v for k, v in result.gradient.items() if k != "losses"}
    return metrics


def _figure7_recording(demos):
    """The aligned recording of Fig. 7: b4c3 repetition 1 (both phases distinct), else the
    first one; None when the demonstrations kept none."""
    aligned = list(getattr(demos, "aligned", []) or [])
    for rec in aligned:
        if rec.setup == "b4c3" and int(rec.repetition) == 1:
            return rec
    return aligned[0] if aligned else None


def _write_figures(result: LearningResult, run_dir: Path, writer) -> list[str]:
    """PNG figures and table2.md; the same figures go to TensorBoard."""
    from torchmosaic import figures  # here: matplotlib's import costs every start-up

    demos = result.demos
    labels = result.clustering.labels
    groups = figures.series_groups(demos.segments)
    held = [demos[i] for i in result.heldout_indices]
    with torch.no_grad():
        seq = result.heldout_sequences
        out = result.mosaic(seq.s_t, seq.s_prev, seq.a_prev, seq.s_next)
    lengths = seq.mask.sum(1).tolist()
    traces = [out.responsibilities[b, :n].numpy() for b, n in enumerate(lengths)]
    trace_names = [f"{s.label} r{s.repetition} (cluster {int(labels[i]) + 1})"
                   for s, i in zip(held, result.heldout_indices)]
    # spread the panels over the clusters
    order = sorted(range(len(traces)), key=lambda b: (b % 4, b))
    module_names = [m.name for m in result.mosaic.internal_models]
    makers = {
        "dtw_heatmap": lambda: figures.dtw_heatmap_figure(result.distances, labels, groups,
                                                          threshold=result.threshold),
        "dendrogram": lambda: figures.dendrogram_figure(result.clustering.to_linkage(), groups,
                                                        threshold=result.threshold),
        "bic": lambda: figures.bic_figure(
            [f["bic"] for f in result.module_fits],
            [name if f.get("selection", result.selection) == result.selection
             else f"{name} ({f['selection']}: one segment)"
             for name, f in zip(module_names, result.module_fits)],
            criterion=result.selection),
        "profiles": lambda: figures.profiles_figure(demos.segments, labels),
        "demonstration": lambda: figures.demonstration_figure(
            _figure7_recording(demos), n_cycles=max(s.cycle for s in demos.segments)),
        "responsibilities": lambda: figures.responsibility_figure(
            [traces[b] for b in order], [trace_names[b] for b in order], module_names),
    }
    if _figure7_recording(demos) is None:
        del makers["demonstration"]
    written = figures.write_figures(makers, run_dir, writer)
    table = figures.table2_markdown(demos.segments, labels)
    atomic_write_text(run_dir / "table2.md", "# Clustering result (layout of the paper's "
                      "Table 2)\n\n" + table)
    if writer is not None:
        writer.add_text("table2", table)
    written.append("table2.md")
    return written


def _log_tensorboard(writer, result: LearningResult, cfg: DictConfig, metrics: dict) -> None:
    for j, fit in enumerate(result.module_fits + [result.single_fit]):
        name = f"module{j + 1}" if j < len(result.module_fits) else "single"
        for kind in ("forward", "inverse"):
            for it, value in enumerate(fit["em"][kind]):
                writer.add_scalar(f"em_loglik/{name}/{kind}", value, it)
            for k, value in sorted(fit["bic"][kind].items()):
                writer.add_scalar(f"bic/{name}/{kind}", value, int(k))
    if result.gradient is not None:
        for step, loss in enumerate(result.gradient["losses"]):
            writer.add_scalar("loss/fine_tune", loss, step)
    for name, value in metrics["heldout_rmse"].items():
        writer.add_scalar(f"heldout_rmse/{name}", value, 0)
    writer.add_text("config", "```yaml\n" + OmegaConf.to_yaml(cfg, resolve=True) + "```")
    hparams = {
        "mixer.smoothing": cfg.mixer.smoothing,
        "mixer.filter_domain": cfg.mixer.filter_domain,
        "mixer.responsibility": cfg.mixer.responsibility,
        "mixer.compensation_torque": cfg.mixer.compensation_torque,
        "model.training": cfg.model.training,
        "model.reg_covar": cfg.model.reg_covar,
        "model.inverse_reg_per_demo": cfg.model.inverse_reg_per_demo,
        "model.forward_reg_per_demo": cfg.model.forward_reg_per_demo,
        "model.max_iter": cfg.model.max_iter,
        "cluster.gamma": cfg.cluster.gamma,
        "cluster.margin": cfg.cluster.margin,
        "data.seed": cfg.data.seed,
        "seed": cfg.seed,
        "bottle": cfg.bottle.name,
    }
    final = {f"hparam/heldout_rmse_{k}": v for k, v in metrics["heldout_rmse"].items()}
    final["hparam/n_modules"] = metrics["n_modules"]
    writer.add_hparams(hparams, final, run_name=".")


def _run_dir(run_dir) -> Path:
    if run_dir is not None:
        return Path(run_dir)
    if hydra_run_dir() is not None:
        return Path(hydra_run_dir())
    return Path("outputs") / datetime.now().strftime("%Y-%m-%d/%H-%M-%S-%f")


def train(cfg: DictConfig, run_dir: str | Path | None = None) -> float:
    """Run the training app on a composed config; return ``metrics[cfg.objective]``.

    Parameters
    ----------
    cfg : DictConfig
        A config composed from ``conf/config.yaml`` (or any mapping with its keys).
    run_dir : path, optional
        Where to write the outputs; default: the Hydra run folder.
    """
    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg) if not isinstance(cfg, dict) else OmegaConf.create(cfg)
    validate(cfg)
    if cfg.get("checkpoint") is not None:
        # evaluating belongs to torchmosaic.evaluate; training would silently ignore the key
        raise ConfigError(
            f"config key 'checkpoint': the training app trains new models and never reads a "
            f"checkpoint (got {cfg.checkpoint!r}); evaluate one with torchmosaic.evaluate",
            key="checkpoint",
            fix=f"python -m torchmosaic.evaluate checkpoint={cfg.checkpoint} (and the same "
                "+exp=...), or leave checkpoint unset to train")
    plain = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(Config), cfg))
    if plain.task.name == "bottle" and cfg.robot.evaluate:
        # MuJoCo imports, the scene compiles and steps, before any learning: a broken robot
        # stack stops the run in seconds, not after the learning half
        from torchmosaic.robot.preflight import check_robot_stack

        arguments = robot_arguments(cfg)
        check_robot_stack(arguments["robot"], arguments["bottle"])
    if plain.task.name == "lasa":
        # the same for LASA's files (validate does not import the loader)
        from torchmosaic.lasa import check_shapes

        check_shapes(plain.lasa)
    run_dir = prepare_run_dir(_run_dir(run_dir))
    try:
        with tensorboard_writer(run_dir / "tensorboard", cfg.logger.tensorboard) as writer:
            metrics = _RUNNERS[plain.task.name](cfg, plain, run_dir, writer)
    finally:
        release_run_dir(run_dir)
    objective = _lookup(metrics, cfg.objective)
    log.info("wrote %s (objective %s = %s)", run_dir, cfg.objective, objective)
    log.info("  metrics: %s", run_dir / "metrics.json")
    log.info("  checkpoint: %s", run_dir / "checkpoint.pt")
    if cfg.logger.figures:
        extra = "".join(f", {name}" for name in ("table2.md", "robot/*.png")
                        if (run_dir / name.split("/")[0]).exists())
        log.info("  plots: %s/*.png%s", run_dir, extra)
    if cfg.logger.tensorboard:
        log.info("  TensorBoard: tensorboard --logdir %s", run_dir / "tensorboard")
    value = float(objective)
    return value if math.isfinite(value) else float("inf")


def _stage_done(writer, name: str, seconds: float) -> None:
    """A stage boundary: its seconds go to TensorBoard, and what the writer holds is flushed
    (a kill later in the run loses none of it)."""
    if writer is not None:
        writer.add_scalar(f"stage_seconds/{name}", seconds, 0)
        writer.flush()


def _train_bottle(cfg: DictConfig, plain: Config, run_dir: Path, writer) -> dict:
    """The bottle task: :func:`~torchmosaic.pipeline.learn`, then the robot."""
    progress = bool(cfg.logger.progress)
    stages = ["data", "cluster", "model"] + (["gradient"] if cfg.model.training == "gradient"
                                             else []) + ["evaluate", "save"]
    if cfg.robot.evaluate:
        stages.append("robot")
    overall = bar(len(stages), enabled=progress, desc="torchmosaic.train", unit="stage")

    def stage_done(name: str, seconds: float) -> None:
        _stage_done(writer, name, seconds)
        overall.update(1)

    try:
        result = learn(plain, progress=progress, on_stage=stage_done)
        start = time.perf_counter()
        from torchmosaic.robot.evaluation import robot_reference

        metrics = metrics_from_result(result)
        config = OmegaConf.to_container(cfg, resolve=True)
        checkpoint_path = save_checkpoint(
            run_dir / "checkpoint.pt", mosaic=result.mosaic, single=result.single,
            config=config, cycle_angle=result.cycle_angle,
            cluster_labels=result.clustering.labels.clone(),
            robot_reference=robot_reference(result.demos, result.clustering.labels,
                                            result.train_indices, result.single, plain.cluster),
            segment_labels=[f"{s.label}_r{s.repetition}" for s in result.demos.segments],
            metrics={k: v for k, v in metrics.items() if k in ("n_modules", "heldout_rmse",
                                                                 "n_components")})
        if cfg.logger.figures:
            metrics["figures"] = _write_figures(result, run_dir, writer)
        metrics["stage_seconds"]["save"] = time.perf_counter() - start
        stage_done("save", metrics["stage_seconds"]["save"])
        atomic_write_json(run_dir / "metrics.json", metrics)   # the learning half is safe
        if cfg.robot.evaluate:
            start = time.perf_counter()
            from torchmosaic.robot.evaluation import run_robot_evaluation

            metrics["robot"] = run_robot_evaluation(checkpoint_path, run_dir=run_dir,
                                                    writer=writer, **robot_arguments(cfg))
            metrics["stage_seconds"]["robot"] = time.perf_counter() - start
            stage_done("robot", metrics["stage_seconds"]["robot"])
        metrics["versions"] = {"torchmosaic": __version__, "torch": torch.__version__}
        atomic_write_json(run_dir / "metrics.json", metrics)
        if writer is not None:
            _log_tensorboard(writer, result, cfg, metrics)
    finally:
        overall.close()
    return metrics


def _train_lasa(cfg: DictConfig, plain: Config, run_dir: Path, writer) -> dict:
    """The LASA task: its own stages (:mod:`torchmosaic.lasa`), no robot.

    Nothing goes to TensorBoard before its last stage; the stage seconds follow it.
    """
    from torchmosaic.lasa import train_lasa

    metrics = train_lasa(plain, run_dir, writer, progress=bool(cfg.logger.progress),
                         figures=bool(cfg.logger.figures))
    for name, seconds in metrics["stage_seconds"].items():
        _stage_done(writer, name, seconds)
    return metrics


#: ``task.name`` -> the stages that run it (config.TASKS lists the same names)
_RUNNERS = {"bottle": _train_bottle, "lasa": _train_lasa}


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> float | None:
    """Entry point of ``python -m torchmosaic.train``; None for a failed sweep point."""
    with job_errors("torchmosaic.train"):
        return train(cfg)
    return None


if __name__ == "__main__":
    preflight("torchmosaic.train", help_text=config_help)
    main()
