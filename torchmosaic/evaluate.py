"""Evaluation of a checkpoint: ``python -m torchmosaic.evaluate checkpoint=PATH +exp=b4``.

Runs the evaluation hook of the checkpoint's task (:attr:`torchmosaic.tasks.TaskPlugin.
evaluation`) and writes ``metrics.json`` into the run folder: for LASA (``+exp=lasa``) the
online reproductions of the held-out demonstrations (SEA, DTW, the figures); for the bottle
(the default) the robot. A task without a hook is refused with the list of those that have
one.

The bottle's robot runs MOSAIC and the baselines (single module, hard switching, a fixed
torque ramp tuned on b2c3) on the same randomized episodes of the MuJoCo iiwa scene (paper
sec. 4.4-4.5) and writes, into the run folder:

- ``metrics.json`` with the ``robot`` key (see
  :func:`torchmosaic.robot.evaluation.run_robot_evaluation`, which does the work from plain
  arguments; this module is its Hydra wrapper);
- ``robot/episodes.json``: every episode's outcome and parameters;
- ``robot/trace_<controller>_<i>.png``: angle, true angle, torque, grip and
  responsibilities against time (the style of the paper's Figs. 10-13), and
  ``robot/comparison.png``; the same figures go to TensorBoard;
- ``robot/episode_<controller>_0.mp4`` when ``render=true`` (offscreen, ``MUJOCO_GL=egl``).

Any bottle field can be overridden: ``bottle.seal_torque=2.0``.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from torchmosaic._hydra import (
    CONFIG_NAME,
    CONFIG_PATH,
    check_override_types,
    config_help,
    hydra_run_dir,
    job_errors,
)
from torchmosaic._io import atomic_write_json
from torchmosaic.checkpoint import check_task, load_checkpoint, load_controllers
from torchmosaic.cli import preflight, prepare_run_dir, release_run_dir, tensorboard_writer
from torchmosaic.config import ConfigError, validate
from torchmosaic.robot.evaluation import (  # noqa: F401  (the library half, re-exported)
    DEFAULT_CYCLE_ANGLE,
    _save_png,
    bottle_record,
    check_bottle_task,
    run_human,
    run_robot_evaluation,
    summarize,
)
from torchmosaic.tasks import get_task, task_hook, task_names

__all__ = ["run_robot_evaluation", "summarize", "evaluate", "main"]

log = logging.getLogger("torchmosaic")


def evaluate(cfg: DictConfig, run_dir: str | Path | None = None) -> dict:
    """The CLI's work on a composed config: evaluate ``cfg.checkpoint`` with its task's
    evaluation hook, write metrics.json."""
    validate(cfg)
    if run_dir is None:
        run_dir = hydra_run_dir() or "outputs/evaluate"
    plugin = get_task(cfg.task.name)
    hook = task_hook(plugin, "evaluation")
    if hook is None:
        having = [name for name in task_names() if get_task(name).evaluation is not None]
        raise ConfigError(f"task.name={plugin.name}: this task has no evaluation hook; the "
                          f"tasks that have one are {having}", key="task.name",
                          fix=f"task.name={having[0]}" if having else None)
    config = OmegaConf.to_container(cfg, resolve=True)
    check = task_hook(plugin, "preflight")
    if check is not None:     # e.g. a broken robot stack stops here, in seconds
        check(config)
    source = cfg.get("checkpoint")
    checkpoint = None
    if source is not None:       # a bad checkpoint stops before the run folder gets files
        checkpoint = load_checkpoint(source)
        check_task(load_controllers(checkpoint, source=source), plugin.task, source,
                   fix=f"pass a checkpoint of a {plugin.name} run ({plugin.train_command})")
    elif plugin.evaluation_key is None:
        raise ConfigError(f"task.name={plugin.name}: its evaluation needs a checkpoint",
                          key="checkpoint", fix="checkpoint=<run folder>/checkpoint.pt")
    run_dir = prepare_run_dir(run_dir)
    try:
        with tensorboard_writer(run_dir / "tensorboard", cfg.logger.tensorboard) as writer:
            evaluated = hook(checkpoint, config, run_dir=run_dir, writer=writer)
    finally:
        release_run_dir(run_dir)
    metrics = {"checkpoint": None if source is None else str(source), "task": plugin.name}
    if plugin.evaluation_key is not None:
        metrics[plugin.evaluation_key] = evaluated
    else:
        metrics.update(evaluated)
    atomic_write_json(run_dir / "metrics.json", metrics)
    log.info("wrote %s", run_dir / "metrics.json")
    return metrics


def _objective(metrics: dict, dotted: str) -> float | None:
    node = metrics
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return float(node)


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> float | None:
    """Entry point of ``python -m torchmosaic.evaluate``; returns MOSAIC's success rate
    (None for a failed sweep point)."""
    with job_errors("torchmosaic.evaluate"):
        metrics = evaluate(cfg)
        if "robot" not in metrics:
            return None if cfg.get("objective") is None else _objective(metrics, cfg.objective)
        controllers = metrics["robot"]["controllers"]
        name = "mosaic" if "mosaic" in controllers else next(iter(controllers))
        value = controllers[name]["success_rate"]
        return float(value) if math.isfinite(value) else 0.0
    return None


if __name__ == "__main__":
    preflight("torchmosaic.evaluate", help_text=config_help, check_types=check_override_types)
    main()
