"""The Hydra glue of the entry points (train, evaluate, play), in one place.

It registers the config schemas of :mod:`torchmosaic.config` in Hydra's ConfigStore
(``config_schema`` and ``<group>/<group>_schema``) when imported, names the config folder
for ``@hydra.main`` (the shipped ``conf/``, wherever the package is installed), and turns a
composed config into the plain arguments the library takes. Only the entry points and this
module import Hydra.

Two Hydra callbacks, configured in ``conf/hydra/default.yaml``, look after the run folders:
:class:`ConfigCopies` writes each job's ``.hydra/{config,hydra,overrides}.yaml`` atomically
(in place of Hydra's own copies, which a kill can leave half-written), and
:class:`FailedPoints` ends a sweep with the list of its failed points. :func:`job_errors` is
the entry points' ``user_errors``: in a sweep job a user error fails only that point.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from torchmosaic._config import _field_default
from torchmosaic._io import atomic_write_text
from torchmosaic._resources import CONF_DIR
from torchmosaic.cli import config_groups, summarize_failed_points, user_errors
from torchmosaic.config import ConfigError, config_schema, group_schemas, schema_field

__all__ = ["CONFIG_PATH", "CONFIG_NAME", "register_configs", "config_help", "hydra_run_dir",
           "robot_arguments", "sweep_job", "job_errors", "ConfigCopies", "FailedPoints",
           "check_override_types"]

#: ``config_path`` of every ``@hydra.main``: an absolute path, right in a checkout and in a
#: wheel install alike.
CONFIG_PATH = str(CONF_DIR)
CONFIG_NAME = "config"


def register_configs() -> None:
    """Register the dataclass schemas: ``config_schema`` (the shared nodes and every known
    task's, :func:`torchmosaic.config.config_schema`) and ``<group>/<group>_schema`` for each
    node that is a config group (a folder of ``conf/``). Call it again after
    :func:`torchmosaic.tasks.register_task` to compose the new task's nodes."""
    store = ConfigStore.instance()
    store.store(name="config_schema", node=config_schema())
    for group, schema in group_schemas().items():
        if (CONF_DIR / group).is_dir():
            store.store(group=group, name=f"{group}_schema", node=schema)


register_configs()


def config_help(app: str, summary: str = "") -> str:
    """The text of ``python -m <app> --help``: every config group with its options, and
    every key with its default, its allowed values and its one-line description.

    The descriptions are the schema dataclasses' docstrings
    (:func:`torchmosaic.config.key_descriptions`), the allowed values their
    ``metadata["choices"]`` (:func:`torchmosaic.config.option_choices`), and the defaults
    those of the composed default config (an interpolation such as ``${data.rate}`` as
    written). Hydra's own help stays at ``--hydra-help``.
    """
    import textwrap

    from hydra import compose, initialize_config_dir

    from torchmosaic.cli import config_groups, group_options
    from torchmosaic.config import key_descriptions, node_tasks, option_choices

    with initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
        cfg = compose(CONFIG_NAME, return_hydra_config=True)
    chosen = dict(cfg.hydra.runtime.choices)
    defaults = OmegaConf.to_container(cfg, resolve=False)
    lines = [f"{app}: {summary}".rstrip(": "), "",
             f"  python -m {app} [+exp=NAME] [GROUP=OPTION ...] [KEY=VALUE ...]",
             "  Hydra's own options: --hydra-help. How the values are set: "
             "docs/configuration.md.", "",
             "Config groups (GROUP=OPTION; * the default):"]
    for group in sorted(config_groups()):
        options = group_options(group)
        if not options or group == "hydra":
            continue
        marked = " ".join(f"{o}*" if chosen.get(group) == o else o for o in options)
        prefix = "+exp=" if group == "exp" else f"{group}="
        lines.append(f"  {prefix:<18} {marked}")
    lines += ["", "Keys (KEY=VALUE): default, {allowed values}, what it does:"]
    choices = option_choices()
    owners = node_tasks()
    node = None
    for key, text in key_descriptions().items():
        head = key.split(".")[0] if "." in key else ""
        if head != node:
            node = head
            option = f" ({head}={chosen[head]})" if head in chosen else ""
            owner = f", the {owners[head]} task's" if head in owners else ""
            lines.append(f"  {head or 'top level'}{option}{owner}")
        value = defaults
        for part in key.split("."):
            value = value[part]
        allowed = " {" + ", ".join(choices[key][0]) + "}" if key in choices else ""
        lines.append(f"    {key} = {_shown(value)}{allowed}")
        lines += textwrap.wrap(text, 92, initial_indent=" " * 8, subsequent_indent=" " * 8)
    return "\n".join(lines) + "\n"


def _shown(value: Any) -> str:
    """A default as typed on the command line (``null``, ``[a,b]``, ``{ft,mocap}``)."""
    if isinstance(value, dict):
        return "{" + ",".join(map(str, value)) + "}"
    if isinstance(value, list):
        return "[" + ",".join(_shown(v) for v in value) + "]"
    if value is None:
        return "null"
    return str(value).lower() if isinstance(value, bool) else str(value)


def hydra_run_dir() -> str | None:
    """The Hydra run folder of the current job, or None outside a Hydra job."""
    return HydraConfig.get().runtime.output_dir if HydraConfig.initialized() else None


def sweep_job() -> dict | None:
    """``{"job": number, "overrides": [...]}`` inside a sweep's job (``-m``), else None."""
    if not HydraConfig.initialized():
        return None
    hydra_cfg = HydraConfig.get()
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return None
    return {"job": int(hydra_cfg.job.num), "overrides": list(hydra_cfg.overrides.task)}


def job_errors(app: str):
    """:func:`torchmosaic.cli.user_errors` for the current Hydra job.

    A single run stops with the error's block and exit status 2 (3 for the robot's). A sweep's
    job records the error in its folder and returns: its entry point then returns None, which
    the sweepers take as "no objective" (optuna marks the trial failed), and the sweep goes on.
    """
    return user_errors(app, run_dir=hydra_run_dir(), sweep_job=sweep_job())


class ConfigCopies(Callback):
    """Write each job's ``config.yaml``, ``hydra.yaml`` and ``overrides.yaml`` atomically.

    They are the copies Hydra writes into ``<run folder>/.hydra`` (same content), but through
    :func:`torchmosaic._io.atomic_write_text`: a kill leaves the whole file or none, never a
    config that does not parse beside a complete metrics.json. Hydra's own copies are turned
    off (``hydra.output_subdir: null`` in ``conf/hydra/default.yaml``); this callback runs
    where the job runs (a joblib worker, a SLURM node), before the app's code.

    Parameters
    ----------
    subdir : str
        The folder inside the run folder, ``.hydra`` as Hydra names it.
    """

    def __init__(self, subdir: str = ".hydra") -> None:
        self.subdir = subdir

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        folder = Path(config.hydra.runtime.output_dir) / self.subdir
        task_cfg = copy.deepcopy(config)
        with read_write(task_cfg), open_dict(task_cfg):
            del task_cfg["hydra"]
        copies = {"config.yaml": task_cfg, "hydra.yaml": HydraConfig.instance().cfg,
                  "overrides.yaml": config.hydra.overrides.task}
        for name, node in copies.items():
            atomic_write_text(folder / name, OmegaConf.to_yaml(node))


class FailedPoints(Callback):
    """At the end of a sweep: ``failed.json`` at its root, a summary, a non-zero exit.

    Each failed point wrote its own record (:func:`job_errors`); this merges them
    (:func:`torchmosaic.cli.summarize_failed_points`) where the sweep was launched, and
    exits with status 2 (3 if a point failed in the robot stack) when any point failed.
    """

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        status = summarize_failed_points(config.hydra.sweep.dir,
                                         app=f"torchmosaic.{config.hydra.job.name}")
        if status:
            raise SystemExit(status)


def _plain(node):
    if isinstance(node, DictConfig):
        return OmegaConf.to_container(node, resolve=True)
    if dataclasses.is_dataclass(node):
        return dataclasses.asdict(node)
    return dict(node)


def robot_arguments(cfg) -> dict:
    """The keyword arguments of :func:`torchmosaic.robot.evaluation.run_robot_evaluation`
    (all but ``checkpoint``, ``run_dir`` and ``writer``) from a composed config
    (:func:`torchmosaic.robot.evaluation.robot_arguments` on its plain containers).

    Parameters
    ----------
    cfg : DictConfig or mapping
        Keys ``robot``, ``bottle``, ``episodes``, ``seed`` and ``render`` (``render=true``
        turns on ``robot.render``).

    Returns
    -------
    dict
        ``{"robot": RobotConfig, "bottle": Bottle, "episodes": int, "seed": int}``.
    """
    from torchmosaic.robot.evaluation import robot_arguments as plain_arguments

    get = cfg.get if hasattr(cfg, "get") else lambda key, default=None: getattr(cfg, key,
                                                                               default)
    config = {key: get(key) for key in ("robot", "bottle", "episodes", "seed", "render")}
    for key in ("robot", "bottle"):
        config[key] = _plain(config[key]) if config[key] is not None else None
    return plain_arguments({k: v for k, v in config.items() if v is not None})


def check_override_types(argv: list[str]) -> None:
    """Raise :class:`ConfigError` for an override whose value the schema's type refuses
    (``data.repetitions=abc``), before Hydra composes: one message naming the key, the kind
    of value it takes and the default, instead of OmegaConf's merge error (exit status 1).

    Plain values and the choices of a sweep (``data.seed=0,1,x``) are checked; other sweeps
    (``range(...)``), interpolations, Hydra's own keys and the entries of free-form mappings
    are left to Hydra and to :func:`torchmosaic.config.validate`. A syntax error is Hydra's
    to report.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf.errors import OmegaConfBaseException

    groups = config_groups()
    parser = None
    for arg in argv:
        if arg.startswith(("-", "~")) or "=" not in arg:
            continue
        key = arg.split("=", 1)[0].lstrip("+").split("@", 1)[0].strip()
        if not key or key.startswith("hydra") or key in groups or "/" in key:
            continue
        owner, found = schema_field(key)
        if owner is None:
            continue
        parser = parser or OverridesParser.create()
        try:
            override = parser.parse_overrides([arg])[0]
        except Exception:       # Hydra's own grammar: its message names the argument
            continue
        if override.is_sweep_override() and not override.is_choice_sweep():
            continue
        values = override.value().list if override.is_choice_sweep() else [override.value()]
        cfg, leaf = OmegaConf.structured(owner), found.name
        for value in values:
            if isinstance(value, str) and "${" in value:
                continue
            try:
                cfg[leaf] = value
            except OmegaConfBaseException:
                default = _field_default(found)
                shown = ("null" if default is None else str(default).lower()
                         if isinstance(default, bool) else str(default).replace(" ", ""))
                raise ConfigError(
                    f"{key} takes {_kind(owner, leaf)}; the command-line argument {arg!r} "
                    f"gives {value!r}", key=key, fix=f"{key}={shown}") from None


#: How a message names the kind of value a schema field takes.
_KINDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


def _kind(owner: type, leaf: str) -> str:
    """``"an integer"``, ``"a number or null"``, ``"a list of numbers, such as [1,2]"``."""
    import types
    import typing

    hint = typing.get_type_hints(owner).get(leaf)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    optional = (typing.get_origin(hint) in (typing.Union, types.UnionType)
                and len(args) < len(typing.get_args(hint)))
    base = args[0] if optional and len(args) == 1 else hint
    if typing.get_origin(base) is list:
        inner = (typing.get_args(base) or [None])[0]
        what = {int: "integers", float: "numbers", bool: "true/false values",
                str: "strings"}.get(inner, "values")
        kind = f"a list of {what}, such as [1,2]"
    else:
        kind = _KINDS.get(base, f"a {getattr(base, '__name__', base)}")
    return kind + (" or null" if optional else "")
