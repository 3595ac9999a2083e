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
    check_override_types,
    config_help,
    hydra_run_dir,
    job_errors,
    register_configs,
)
from torchmosaic._io import atomic_write_json
from torchmosaic._version import __version__
from torchmosaic.checkpoint import save_checkpoint
from torchmosaic.cli import preflight, prepare_run_dir, release_run_dir, tensorboard_writer
from torchmosaic.config import AppConfig, ConfigError, config_schema, validate
from torchmosaic.pipeline import LearningResult
from torchmosaic.progress import bar
from torchmosaic.tasks import TaskPlugin, get_task, learn_from_config, task_hook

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


def metrics_from_result(result: LearningResult, plugin: TaskPlugin | None = None,
                        cfg: AppConfig | None = None) -> dict:
    """The metrics.json content of a learning run (without the evaluation hook's), with the
    task's own entries (``plugin.metrics``) over the learning half's."""
    data = result.data
    labels = result.clustering.labels.tolist()
    members_named = _member_names(data)
    clusters = []
    for j in range(result.clustering.n_clusters):
        members = [i for i, c in enumerate(labels) if c == j]
        clusters.append({
            "size": len(members),
            "labels": sorted({data.labels[i] for i in members}) if data.labels else [],
            data.member_key: [members_named[i] for i in members],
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
        **{f"heldout_rmse_{name}": result.heldout[f"rmse_{name}"]
           for name in result.task.action_names},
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
        "n_segments": {"total": len(data.episodes), "train": len(data.train),
                       "heldout": len(data.heldout)},
        "data_source": data.source,
    }
    if result.gradient is not None:
        metrics["gradient"] = {k: v for k, v in result.gradient.items() if k != "losses"}
    if plugin is not None:
        metrics.update(plugin.metrics(result, cfg))
    return metrics


def _member_names(data) -> list[str]:
    """How metrics.json and the checkpoint name each episode."""
    return list(data.member_names or data.names or [str(i) for i in range(len(data.episodes))])


def _write_figures(result: LearningResult, run_dir: Path, writer, plugin: TaskPlugin
                   ) -> list[str]:
    """The heatmap and dendrogram of every task, then the task's own figures, as PNGs; the
    same figures go to TensorBoard."""
    from torchmosaic import figures  # here: matplotlib's import costs every start-up

    data = result.data
    groups = data.group_names or figures.series_groups(data.names or data.episodes)
    labels = result.clustering.labels
    written = figures.write_figures({
        "dtw_heatmap": lambda: figures.dtw_heatmap_figure(result.distances, labels, groups,
                                                          threshold=result.threshold),
        "dendrogram": lambda: figures.dendrogram_figure(result.clustering.to_linkage(), groups,
                                                        threshold=result.threshold),
    }, run_dir, writer)
    return written + plugin.figures(result, run_dir, writer)


def _log_tensorboard(writer, result: LearningResult, cfg: DictConfig, metrics: dict,
                     plugin: TaskPlugin) -> None:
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
        "mixer.action_offset": str(cfg.mixer.action_offset),
        "task": plugin.name,
        "model.training": cfg.model.training,
        "model.reg_covar": cfg.model.reg_covar,
        "model.inverse_reg_per_demo": cfg.model.inverse_reg_per_demo,
        "model.forward_reg_per_demo": cfg.model.forward_reg_per_demo,
        "model.max_iter": cfg.model.max_iter,
        "cluster.gamma": cfg.cluster.gamma,
        "cluster.margin": cfg.cluster.margin,
        "data.seed": cfg.data.seed,
        "seed": cfg.seed,
        **plugin.hparams(cfg),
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
    plain = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(config_schema()), cfg))
    plugin = get_task(plain.task.name)
    config = OmegaConf.to_container(cfg, resolve=True)
    check = task_hook(plugin, "preflight") if plugin.evaluates(config) else None
    if check is not None:
        # e.g. the bottle's: MuJoCo imports, the scene compiles and steps, before any
        # learning; a broken robot stack stops the run in seconds, not after the learning
        check(config)
    run_dir = prepare_run_dir(_run_dir(run_dir))
    try:
        with tensorboard_writer(run_dir / "tensorboard", cfg.logger.tensorboard) as writer:
            metrics = _run_task(cfg, plain, plugin, run_dir, writer)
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


def _run_task(cfg: DictConfig, plain: AppConfig, plugin: TaskPlugin, run_dir: Path,
              writer) -> dict:
    """Every task's stages: the task's data, :func:`~torchmosaic.pipeline.learn`, the
    checkpoint, metrics and figures, then the task's evaluation hook (if it runs)."""
    progress = bool(cfg.logger.progress)
    config = OmegaConf.to_container(cfg, resolve=True)
    hook = task_hook(plugin, "evaluation") if plugin.evaluates(config) else None
    hook_stage = getattr(plugin, "evaluation_stage", plugin.evaluation_key or "evaluation")
    stages = ["data", "cluster", "model"] + (["gradient"] if cfg.model.training == "gradient"
                                             else []) + ["evaluate", "save"]
    if hook is not None:
        stages.append(hook_stage)
    overall = bar(len(stages), enabled=progress, desc="torchmosaic.train", unit="stage")

    def stage_done(name: str, seconds: float) -> None:
        _stage_done(writer, name, seconds)
        overall.update(1)

    try:
        result = learn_from_config(plain, plugin=plugin, progress=progress,
                                   on_stage=stage_done)
        data = result.data
        start = time.perf_counter()
        extras = plugin.extras(result, plain, progress=progress)
        metrics = metrics_from_result(result, plugin, plain)
        checkpoint_path = save_checkpoint(
            run_dir / "checkpoint.pt", mosaic=result.mosaic, single=result.single,
            config=config, cluster_labels=result.clustering.labels.clone(),
            metrics={k: v for k, v in metrics.items() if k in ("n_modules", "heldout_rmse",
                                                                 "n_components")},
            **{"segment_labels": _member_names(data), **extras})
        if cfg.logger.figures:
            metrics["figures"] = _write_figures(result, run_dir, writer, plugin)
        metrics["stage_seconds"]["save"] = time.perf_counter() - start
        stage_done("save", metrics["stage_seconds"]["save"])
        atomic_write_json(run_dir / "metrics.json", metrics)   # the learning half is safe
        if hook is not None:
            start = time.perf_counter()
            evaluated = hook(checkpoint_path, config, run_dir=run_dir, writer=writer)
            if plugin.evaluation_key is not None:
                metrics[plugin.evaluation_key] = evaluated
            else:
                figures_written = evaluated.pop("figures", [])
                metrics.update(evaluated)
                if cfg.logger.figures:
                    metrics["figures"] = figures_written + metrics.get("figures", [])
            metrics["stage_seconds"][hook_stage] = time.perf_counter() - start
            stage_done(hook_stage, metrics["stage_seconds"][hook_stage])
        metrics["versions"] = {"torchmosaic": __version__, "torch": torch.__version__}
        atomic_write_json(run_dir / "metrics.json", metrics)
        if writer is not None:
            _log_tensorboard(writer, result, cfg, metrics, plugin)
            plugin.log(writer, metrics)
    finally:
        overall.close()
    return metrics


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> float | None:
    """Entry point of ``python -m torchmosaic.train``; None for a failed sweep point."""
    with job_errors("torchmosaic.train"):
        return train(cfg)
    return None


if __name__ == "__main__":
    preflight("torchmosaic.train", help_text=config_help, check_types=check_override_types)
    main()
