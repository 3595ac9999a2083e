"""Config schemas of the training app: plain dataclasses, one per config node.

Nothing here imports Hydra. :mod:`torchmosaic._hydra` registers these schemas in Hydra's
ConfigStore, so a typo in a key fails at composition; each entry point calls
:func:`validate` first thing, so a bad value (``cluster.gamma <= 0``, ``cluster.margin < 0``,
``mixer.smoothing`` outside ``[0, 1)``, ...) fails at start-up with a message naming the key.

The app's config has two kinds of nodes. The shared ones are defined here, for every task:
the top-level keys, ``cluster``, ``model``, ``mixer``, ``logger`` and ``task``
(:class:`AppConfig`). The others belong to a task: each plug-in declares its own in
``TaskPlugin.config_nodes`` and checks them in ``TaskPlugin.check_config``
(:mod:`torchmosaic.tasks`). The bottle owns ``data``, ``bottle`` and ``robot``
(:mod:`torchmosaic.tasks.bottle.config`), LASA owns ``lasa``
(:mod:`torchmosaic.tasks.lasa.config`). :func:`config_schema` puts the shared nodes and
those of every known task into one dataclass, ``Config``, the schema that Hydra composes
into and that :func:`validate` checks.

Config groups (``conf/<group>/*.yaml``): ``data``, ``cluster``, ``model``, ``mixer``,
``robot``, ``bottle``, ``logger``, ``task`` (``bottle`` or ``lasa``), ``exp`` (experiments,
``# @package _global_``) and ``hydra``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import field
from typing import Any

from torchmosaic._config import (
    AppConfig,
    ClusterConfig,
    ConfigChecks,
    ConfigError,
    LoggerConfig,
    MissingPathError,
    MixerConfig,
    ModelConfig,
    TaskConfig,
    _cli,
    _documented_fields,
    _field_default,
    _get,
    _one_line,
    _schemas,
    _sub_schema,
    known_tasks,
    nearest_key,
)
from torchmosaic.tasks import get_task

__all__ = [
    "ConfigError",
    "MissingPathError",
    "ConfigChecks",
    "ClusterConfig",
    "ModelConfig",
    "MixerConfig",
    "LoggerConfig",
    "TaskConfig",
    "AppConfig",
    "Config",  # noqa: F822 (built on first use, by __getattr__ below)
    "config_schema",
    "group_schemas",
    "node_tasks",
    "known_tasks",
    "validate",
    "check_known_keys",
    "check_override_keys",
    "schema_keys",
    "schema_fields",
    "option_choices",
    "key_descriptions",
    "nearest_key",
    "to_dataclass",
]


def _plugins() -> list:
    """The plug-in of every known task, in the order of :func:`known_tasks`."""
    return [get_task(name) for name in known_tasks()]


_SCHEMAS: dict[tuple, type] = {}


def config_schema() -> type:
    """The dataclass ``Config``: :class:`AppConfig`'s nodes and the nodes of every known task
    (each plug-in's ``config_nodes``), built once per set of known tasks.

    Raises
    ------
    ValueError
        Two tasks declare the same node, or a task declares a shared one.
    """
    names = known_tasks()
    if names in _SCHEMAS:
        return _SCHEMAS[names]
    owner = {f.name: "the shared config" for f in dataclasses.fields(AppConfig)}
    nodes = []
    for plugin in _plugins():
        for node, schema in dict(plugin.config_nodes).items():
            if node in owner:
                raise ValueError(f"task {plugin.name!r} declares the config node {node!r}, "
                                 f"which is {owner[node]}'s; give its node another name")
            owner[node] = f"task {plugin.name!r}"
            kind = schema if isinstance(schema, type) else type(schema())
            if not dataclasses.is_dataclass(kind):
                raise ValueError(f"task {plugin.name!r}: config node {node!r} must be a "
                                 f"dataclass (or a function returning one), got {schema!r}")
            nodes.append((node, kind, field(default_factory=schema)))
    schema = dataclasses.make_dataclass("Config", nodes, bases=(AppConfig,))
    schema.__task_nodes__ = {node: who.removeprefix("task ").strip("'")
                             for node, who in owner.items() if who.startswith("task ")}
    schema.__module__ = __name__
    schema.__doc__ = AppConfig.__doc__.replace(
        "the nodes every task shares.\n\n    :func:`config_schema` adds the nodes of the "
        "tasks to these (``Config``).", "the shared nodes and those of every known task.")
    _SCHEMAS[names] = schema
    return schema


def node_tasks() -> dict[str, str]:
    """``{node: task}``: which task owns each node of :func:`config_schema` that is not a
    shared one (``{"data": "bottle", ..., "lasa": "lasa"}``)."""
    return dict(config_schema().__task_nodes__)


def group_schemas() -> dict[str, type]:
    """``{node: schema}`` of every node of :func:`config_schema` (a config group's schema,
    for the ConfigStore)."""
    return {f.name: _sub_schema(f) for f in dataclasses.fields(config_schema())
            if _sub_schema(f) is not None}


def __getattr__(name: str) -> Any:
    # ``Config`` is built from the task plug-ins on first use (they import this module)
    if name == "Config":
        return config_schema()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def schema_fields(schema: type | None = None, prefix: str = "") -> dict[str, dataclasses.Field]:
    """Every leaf field of ``schema`` (default: :func:`config_schema`) by its dotted key
    (``"mixer.smoothing"``), in order."""
    schema = config_schema() if schema is None else schema
    leaves = {}
    for f in dataclasses.fields(schema):
        sub = _sub_schema(f)
        if sub is None:
            leaves[prefix + f.name] = f
        else:
            leaves.update(schema_fields(sub, f"{prefix}{f.name}."))
    return leaves


def option_choices(schema: type | None = None) -> dict[str, tuple[tuple, Any]]:
    """``{key: (allowed values, default)}`` of every option that declares its choices.

    The choices are the field's ``metadata["choices"]``: the very tuple that the code using
    the option checks (:data:`torchmosaic.mosaic.mixer.FILTER_DOMAINS`, ...), or a function
    that returns it when the choices can grow (``task.name``: :func:`known_tasks`). For a list
    option (``robot.controllers``) they are the allowed entries.
    """
    def resolved(choices):
        return tuple(choices()) if callable(choices) else choices

    return {key: (resolved(f.metadata["choices"]), _field_default(f))
            for key, f in schema_fields(schema).items() if "choices" in f.metadata}


def key_descriptions(schema: type | None = None) -> dict[str, str]:
    """``{dotted key: one-line description}`` of every leaf key of ``schema``, read from the
    dataclasses' docstrings (what ``python -m torchmosaic.train --help`` lists); a key whose
    field has no docstring entry gets ``""``."""
    described = {}
    for f_schema, prefix in _schemas(config_schema() if schema is None else schema):
        entries = _documented_fields(f_schema)
        for f in dataclasses.fields(f_schema):
            if _sub_schema(f) is None:
                text = entries.get(f.name, "")
                described[prefix + f.name] = _one_line(text) if text else ""
    return described


def validate(cfg: Any) -> Any:
    """Check the values of a composed config; raise :class:`ConfigError` naming the key.

    The shared nodes are checked here, each task's nodes by its plug-in's ``check_config``
    (every task's, so that a bad value fails whichever task runs).

    Parameters
    ----------
    cfg : Config, DictConfig or mapping
        The composed config.

    Returns
    -------
    cfg, unchanged.
    """
    check_known_keys(cfg)
    check = ConfigChecks(cfg)
    fail, number, positive, integer = check.fail, check.number, check.positive, check.integer

    for key, (options, default) in option_choices().items():
        value = _get(cfg, key)
        for item in (value if isinstance(value, (list, tuple)) or type(value).__name__ ==
                     "ListConfig" else [value]):
            if item not in options:
                fail(key, f"must be one of {list(options)}" if item is value else
                     f"has {item!r}, not one of {list(options)}", f"set {key}={_cli(default)}")

    def candidates(key: str) -> None:
        value = list(_get(cfg, key))
        if not value or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in value):
            fail(key, "must be a non-empty list of integers >= 1", f"set {key}=[2,4,8]")

    # cluster
    positive("cluster.gamma")
    if _get(cfg, "cluster.band") is not None:
        integer("cluster.band", 1)
    if number("cluster.margin") < 0:
        fail("cluster.margin", "must be >= 0", "set cluster.margin=0.10")
    if _get(cfg, "cluster.threshold") is not None and _get(cfg, "cluster.threshold") != "auto":
        if isinstance(_get(cfg, "cluster.threshold"), str):
            fail("cluster.threshold", "must be a positive number, auto, or null (the paper's "
                 "rule)", "set cluster.threshold=auto")
        positive("cluster.threshold")
    positive("cluster.barycenter_gamma")
    integer("cluster.barycenter_max_iter", 1)
    address = _get(cfg, "cluster.scheduler_address")
    if address is not None and (not isinstance(address, str) or not address.strip()):
        fail("cluster.scheduler_address", "must be a Dask scheduler address or null",
             "set cluster.scheduler_address=tcp://host:8786 (null: a local cluster)")
    integer("cluster.tile_size", 1)
    # model
    for key in ("model.forward_candidates", "model.inverse_candidates", "model.single_candidates"):
        candidates(key)
    integer("model.heldout_folds", 2)
    if _get(cfg, "model.selection_patience") is not None:
        integer("model.selection_patience", 1)
    integer("model.max_iter", 1)
    if number("model.tol") < 0:
        fail("model.tol", "must be >= 0", "set model.tol=1e-4")
    integer("model.n_init", 1)
    positive("model.reg_covar")
    for key in ("model.inverse_reg_per_demo", "model.forward_reg_per_demo"):
        if number(key) < 0:
            fail(key, "must be >= 0", f"set {key}=0 (off) or e.g. 0.02")
    integer("model.gradient_steps", 1)
    positive("model.gradient_lr")
    integer("model.gradient_batch", 1)
    # mixer
    smoothing = number("mixer.smoothing")
    if not 0.0 <= smoothing < 1.0:
        fail("mixer.smoothing", "the low-pass filter coefficient must lie in [0, 1)",
             "set mixer.smoothing=0.8 (0 disables the filter)")
    offset = _get(cfg, "mixer.action_offset")
    if offset is not None:
        values = [offset] if isinstance(offset, (int, float, str)) else list(offset)
        if not values or any(isinstance(v, bool) or not isinstance(v, (int, float))
                             or not math.isfinite(v) for v in values):
            fail("mixer.action_offset", "must be a list of finite numbers, one per action "
                 "channel (the bottle: [torque, grip])", "set mixer.action_offset=[0.1,0]")
    number("mixer.desired_velocity")
    # top level
    integer("episodes", 1)
    if not isinstance(_get(cfg, "objective"), str) or not _get(cfg, "objective"):
        fail("objective", "must be a dotted metrics.json key", "set objective=heldout_rmse.mosaic")
    # the tasks' own nodes
    for plugin in _plugins():
        plugin.check_config(check)
    return cfg


# ---- unknown keys -----------------------------------------------------------------------

def schema_keys(schema: type | None = None, prefix: str = "") -> list[str]:
    """Every dotted key of ``schema`` (default: :func:`config_schema`), nodes and leaves
    (``"mixer"``, ``"mixer.smoothing"``)."""
    schema = config_schema() if schema is None else schema
    keys = []
    for f in dataclasses.fields(schema):
        key = prefix + f.name
        keys.append(key)
        sub = _sub_schema(f)
        if sub is not None:
            keys.extend(schema_keys(sub, key + "."))
    return keys


#: keys that moved or went: old key -> (the key to set instead, why)
#: (a task's own are its plug-in's ``moved_keys``)
MOVED_KEYS = {
    "mixer.dt": ("data.rate", "the control period is derived from the one rate, 1 / data.rate "
                 "(1 / lasa.rate for task=lasa)"),
    "mixer.compensation_torque": ("mixer.action_offset", "the offset is one value per action "
                                  "channel of the task (the bottle: [torque, grip])"),
}


def _moved_keys() -> dict[str, tuple[str, str]]:
    moved = dict(MOVED_KEYS)
    for plugin in _plugins():
        moved.update(plugin.moved_keys)
    return moved


def _unknown_key_error(key: str, where: str, value: str | None = None) -> ConfigError:
    moved = _moved_keys()
    if key in moved:
        new, why = moved[key]
        if key == "mixer.dt":          # a period in s; the rate in Hz
            try:
                value = f"{1.0 / float(value):g}"
            except (TypeError, ValueError, ZeroDivisionError):
                value = None
        elif key == "mixer.compensation_torque" and value is not None:   # the torque channel
            value = f"[{value},0]"
        return ConfigError(f"config key {key!r} ({where}) is now {new}: {why}", key=key,
                           fix=f"{new}={'<value>' if value is None else value}")
    known = schema_keys()
    suggestion = nearest_key(key, known)
    parent = key.rpartition(".")[0]
    if suggestion is not None:
        hint = f"did you mean {suggestion}?"
        fix = f"{suggestion}={'<value>' if value is None else value}"
    else:
        siblings = sorted(k.rpartition(".")[2] for k in known if k.rpartition(".")[0] == parent)
        hint = (f"the keys of {parent or 'the top level'} are {siblings}" if siblings
                else f"remove {key}")
        fix = f"remove {key}"
    return ConfigError(f"unknown config key {key!r} ({where}): nothing reads it, so it would "
                       f"be saved and ignored; {hint}", key=key, fix=fix)


def check_known_keys(cfg: Any, schema: type | None = None, prefix: str = "") -> None:
    """Raise :class:`ConfigError` for a key of ``cfg`` that ``schema`` does not define.

    Keys added with ``+`` on the command line (``+mixer.smothing=0.5``) or by an ``exp``
    file end up in the composed config without failing composition; this catches them and
    names the nearest known key.

    Parameters
    ----------
    cfg : DictConfig or mapping
        The composed config (a dataclass instance cannot hold unknown keys and is skipped).
    """
    if not isinstance(cfg, Mapping):
        return
    schema = config_schema() if schema is None else schema
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for name in cfg.keys():
        key = prefix + str(name)
        if name not in fields:
            value = cfg[name]
            value = (str(value).lower() if isinstance(value, bool) else str(value)
                     if isinstance(value, (int, float, str)) else None)
            raise _unknown_key_error(key, "in the composed config", value)
        sub = _sub_schema(fields[name])
        if sub is not None:
            check_known_keys(cfg[name], sub, key + ".")


def check_override_keys(overrides: list[str], groups: set[str]) -> None:
    """Check the keys of command-line overrides against the schema, before Hydra runs.

    Hydra rejects ``mixer.smothing=0.5`` by suggesting ``+mixer.smothing=0.5``, which then
    adds a key nothing reads; this check names the nearest known key instead.

    Parameters
    ----------
    overrides : list of str
        Command-line arguments; flags (``-m``, ``--cfg``) and their values are skipped.
    groups : set of str
        Config group names (``data``, ``exp``, ``hydra/launcher``...): choosing one is fine.
    """
    known = set(schema_keys())
    # a leaf whose value is a free-form mapping (data.topics): its sub-keys are validate()'s
    mappings = tuple(k + "." for k in known if isinstance(_default(k), dict))
    for arg in overrides:
        if arg.startswith("-") or "=" not in arg and not arg.startswith("~"):
            continue
        key = arg.split("=", 1)[0].lstrip("~+").split("@", 1)[0].strip()
        if not key or key == "hydra" or key.startswith("hydra.") or key.startswith("hydra/") \
                or key in groups or "/" in key:
            continue
        if key not in known and not key.startswith(mappings):
            value = arg.split("=", 1)[1] if "=" in arg else None
            raise _unknown_key_error(key, f"from the command-line argument {arg!r}", value)


def schema_field(key: str) -> tuple[type | None, dataclasses.Field | None]:
    """The schema dataclass that declares the leaf ``key`` and the leaf's field, or ``(None,
    None)`` where ``key`` is no schema leaf (a free-form mapping's entry, an unknown key).
    Only the nodes on the key's path are built (their defaults tell a sub-schema)."""
    owner, parts = config_schema(), key.split(".")
    for i, part in enumerate(parts):
        found = {f.name: f for f in dataclasses.fields(owner)}.get(part)
        if found is None:
            return None, None
        if i == len(parts) - 1:
            return owner, found
        value = _field_default(found)
        if not dataclasses.is_dataclass(value):
            return None, None
        owner = type(value)
    return None, None


def _default(key: str) -> Any:
    """The schema's default of a dotted key (None where it is no schema leaf)."""
    _, found = schema_field(key)
    return None if found is None else _field_default(found)


def to_dataclass(cfg: Any, schema: type | None = None) -> Any:
    """Build the dataclass ``schema`` (default: :func:`config_schema`) from a (validated)
    mapping, recursively."""
    schema = config_schema() if schema is None else schema
    if isinstance(cfg, schema):
        return cfg
    kwargs = {}
    for f in dataclasses.fields(schema):
        value = cfg[f.name] if isinstance(cfg, Mapping) else getattr(cfg, f.name)
        if dataclasses.is_dataclass(f.default_factory() if f.default_factory is not
                                    dataclasses.MISSING else None):
            sub = f.default_factory().__class__
            value = to_dataclass(value, sub)
        elif isinstance(value, (list, tuple)) or type(value).__name__ == "ListConfig":
            value = list(value)
        kwargs[f.name] = value
    return schema(**kwargs)
