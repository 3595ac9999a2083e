"""Tasks as plug-ins: what a task gives the training app, and the tasks by name.

The learning half (:func:`torchmosaic.pipeline.learn`) is the same for every task. A task
says only what is its own (:class:`TaskPlugin`):

- its episodes and their channels: :meth:`TaskPlugin.load` returns an
  :class:`~torchmosaic.pipeline.EpisodeSet` (the ``(states, actions)`` episodes, the
  training/held-out split, the same-setup groups and the folds), and ``task`` is the
  :class:`~torchmosaic.task.Task` of their channels;
- its metrics, figures and checkpoint entries (:meth:`~TaskPlugin.metrics`,
  :meth:`~TaskPlugin.figures`, :meth:`~TaskPlugin.extras`);
- an optional evaluation hook (``evaluation``, ``"module:function"``): the bottle's robot,
  LASA's online reproductions. ``python -m torchmosaic.evaluate`` runs it on a checkpoint.

The tasks that ship are :mod:`torchmosaic.tasks.bottle` (the paper's bottle caps) and
:mod:`torchmosaic.tasks.lasa` (LASA handwriting). A new task is a folder here with a
``TASK`` object, plus ``conf/task/<name>.yaml``; or any module, named with
:func:`register_task`. docs/tasks.md walks through one.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from pathlib import Path

from torchmosaic import pipeline
from torchmosaic.pipeline import EpisodeSet, LearningResult
from torchmosaic.task import Task

__all__ = ["TaskPlugin", "get_task", "register_task", "task_names", "task_hook",
           "learn_from_config", "TaskNotFoundError"]


class TaskNotFoundError(ValueError):
    """No task of that name; the message lists the known ones."""


class TaskPlugin:
    """What one task gives the training app; subclass it and override what applies.

    Attributes
    ----------
    name : str
        The task's name (``task.name`` in the config).
    task : Task
        The channels of its episodes.
    evaluation : str or None
        ``"module:function"`` of its evaluation hook, called as
        ``hook(checkpoint_path, config, run_dir=..., writer=...)`` with ``config`` the
        run's resolved config as plain containers; it returns a dict for metrics.json.
        None: the task has none.
    evaluation_key : str or None
        Where metrics.json stores what the hook returns (None: merged at the top level).
    evaluation_stage : str
        The stage's name in ``stage_seconds`` and the progress bar.
    viewer : str or None
        ``"module:function"`` of its interactive viewer (``python -m torchmosaic.play``);
        None: the task has none, and play says so.
    train_command : str
        The command that trains a checkpoint of this task, for messages.
    preflight : str or None
        ``"module:function"``, called as ``preflight(config)`` before any learning when the
        hook will run: a check that fails in seconds (the bottle's: MuJoCo imports and the
        scene steps).
    config_nodes : dict
        The nodes of the app's config that the task owns: ``{node: schema}``, each schema a
        dataclass (or a function returning an instance, for a default read from a file).
        :func:`torchmosaic.config.config_schema` adds them to the shared nodes, so their
        keys compose, show in ``--help`` and are checked like the shared ones; the
        documented fields of the schema's ``Parameters`` docstring are the help text. The
        bottle's are ``data``, ``bottle`` and ``robot``, LASA's ``lasa``.
    moved_keys : dict
        The task's keys that moved: ``{old key: (new key, why)}``, so an old command names
        the new key.
    """

    name: str = ""
    task: Task
    evaluation: str | None = None
    evaluation_key: str | None = None
    evaluation_stage: str = "evaluation"
    viewer: str | None = None
    train_command: str = "python -m torchmosaic.train"
    preflight: str | None = None
    config_nodes: dict = {}
    moved_keys: dict = {}

    def check_config(self, check) -> None:
        """Check the values of the task's own nodes; ``check`` is a
        :class:`~torchmosaic.config.ConfigChecks` of the composed config (its ``fail``,
        ``number``, ``positive`` and ``integer`` raise a :class:`~torchmosaic.config.ConfigError`
        naming the key). Called for every known task, whichever task runs; ``check.get(
        "task.name") == self.name`` says whether this one does."""

    def load(self, cfg, *, progress: bool = False) -> EpisodeSet:
        """The episodes of ``cfg`` (a validated plain config), split into training and
        held-out ones."""
        raise NotImplementedError(f"task {self.name!r} does not define load()")

    def extras(self, result: LearningResult, cfg, *, progress: bool = False) -> dict:
        """What the task fits or keeps beyond the modules (stored in the checkpoint)."""
        return {}

    def metrics(self, result: LearningResult, cfg) -> dict:
        """The task's own entries of metrics.json (beside the learning half's)."""
        return {}

    def figures(self, result: LearningResult, run_dir: Path, writer=None) -> list[str]:
        """The task's own figures, written into ``run_dir``; returns their file names."""
        return []

    def hparams(self, cfg) -> dict:
        """The task's entries of TensorBoard's hparams table (``cfg``: the composed config)."""
        return {}

    def log(self, writer, metrics: dict) -> None:
        """The task's own TensorBoard scalars, at the end of the run."""

    def evaluates(self, config: dict) -> bool:
        """Whether the app runs the evaluation hook after training (``config``: plain)."""
        return self.evaluation is not None


#: tasks registered by :func:`register_task`: name -> ``"module:attribute"``
_REGISTERED: dict[str, str] = {}


def register_task(name: str, target: str) -> None:
    """Make ``target`` (``"package.module:ATTRIBUTE"``, a :class:`TaskPlugin`) the task
    ``name``."""
    from torchmosaic import _config as config

    if ":" not in target:
        raise ValueError(f"register_task({name!r}, {target!r}): give 'module:attribute'")
    _REGISTERED[str(name)] = str(target)
    config._REGISTERED_TASKS.add(str(name))   # task.name may now name it


def task_names() -> list[str]:
    """The known tasks: the folders of this package and the registered ones."""
    here = [m.name for m in pkgutil.iter_modules(__path__) if m.ispkg]
    return sorted(set(here) | set(_REGISTERED))


def _resolve(target: str):
    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)


def get_task(name: str) -> TaskPlugin:
    """The task plug-in called ``name``.

    Raises
    ------
    TaskNotFoundError
        No such task; the message lists the known ones.
    """
    if name in _REGISTERED:
        plugin = _resolve(_REGISTERED[name])
    elif name in task_names():
        plugin = importlib.import_module(f"{__name__}.{name}").TASK
    else:
        raise TaskNotFoundError(f"no task {name!r}; the known tasks are {task_names()}")
    return plugin() if isinstance(plugin, type) else plugin


def learn_from_config(cfg, *, plugin: TaskPlugin | None = None, progress: bool = True,
                      on_stage: Callable[[str, float], None] | None = None) -> LearningResult:
    """The learning half of ``cfg.task.name`` on the episodes of ``cfg``: the task's
    :meth:`~TaskPlugin.load`, then :func:`torchmosaic.pipeline.learn`.

    Parameters
    ----------
    cfg : Config
        A validated config (dataclasses).
    plugin : TaskPlugin, optional
        The task (default: ``get_task(cfg.task.name)``).
    progress : bool
    on_stage : callable(name, seconds), optional
        Called after each stage (``data`` first).
    """
    import logging
    import time

    plugin = get_task(cfg.task.name) if plugin is None else plugin
    start = time.perf_counter()
    data = plugin.load(cfg, progress=progress)
    seconds = time.perf_counter() - start
    log = logging.getLogger("torchmosaic")
    log.info("data: %d episodes (%d train, %d held out)", len(data.episodes), len(data.train),
             len(data.heldout))
    if on_stage is not None:
        on_stage("data", seconds)
    log.info("stage %-8s %.2f s", "data", seconds)
    result = pipeline.learn(data, plugin.task, cfg, progress=progress, on_stage=on_stage)
    result.stage_seconds = {"data": seconds, **result.stage_seconds}
    return result


def task_hook(plugin: TaskPlugin, name: str) -> Callable | None:
    """The plug-in's hook ``name`` (``"evaluation"``, ``"preflight"`` or ``"viewer"``),
    imported from its ``"module:function"``; None if the task has none."""
    target = getattr(plugin, name)
    return None if target is None else _resolve(target)
