"""Compose and instantiate every config group; every invalid value fails naming its key."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

import torchmosaic.train  # noqa: F401  (registers the schemas in the ConfigStore)
from torchmosaic.config import Config, ConfigError, validate
from torchmosaic.data.bottle import load_bottle
from torchmosaic.robot.config import RobotConfig

CONF = Path(__file__).resolve().parent.parent / "conf"


def _compose(overrides=(), hydra=False):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra)


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


GROUPS = ["data", "cluster", "model", "mixer", "robot", "bottle", "logger"]


@pytest.mark.parametrize("group, option",
                         [(g, o) for g in GROUPS for o in _options(g)])
def test_every_group_option_composes_and_instantiates(group, option):
    overrides = [f"{group}={option}"]
    if (group, option) in (("data", "recorded"), ("data", "rosbag")):
        overrides.append("data.folder=/some/recordings")
    cfg = _compose(overrides)
    validate(cfg)
    obj = OmegaConf.to_object(cfg)
    assert isinstance(obj, Config)
    assert isinstance(obj.robot, RobotConfig)
    if group == "bottle":
        # the bottle group is the same bottle torchmosaic.data.bottle loads without Hydra
        # and every field of it: a field the file leaves out is Bottle's default, not b4's
        assert obj.bottle == load_bottle(option) and obj.bottle.name == option


def test_default_bottle_is_b4():
    assert _compose().bottle.name == "b4"


@pytest.mark.parametrize("exp", ["b1", "b4", "b5", "b6"])
def test_experiments_select_the_evaluation_bottle(exp):
    cfg = _compose([f"+exp={exp}"])
    validate(cfg)
    assert cfg.bottle.name == exp
    assert cfg.bottle.seal_torque == load_bottle(exp).seal_torque


def test_hparams_search_is_optuna_with_in_memory_storage():
    cfg = _compose(["hparams_search=mosaic_optuna"], hydra=True)
    sweeper = cfg.hydra.sweeper
    assert "optuna" in sweeper._target_.lower()
    assert sweeper.storage is None
    assert sweeper.direction == "minimize"
    assert "mixer.smoothing" in sweeper.params
    assert cfg.objective == "heldout_rmse.mosaic"


@pytest.mark.parametrize("launcher, target", [
    ("slurm", "SlurmLauncher"), ("local", "LocalLauncher"), ("parallel", "JoblibLauncher"),
    ("joblib", "JoblibLauncher")])
def test_launcher_configs_compose(launcher, target):
    cfg = _compose([f"hydra/launcher={launcher}"], hydra=True)
    assert cfg.hydra.launcher._target_.endswith(target)


def test_run_and_sweep_dirs_are_under_outputs():
    cfg = _compose(hydra=True)
    assert cfg.hydra.run.dir.startswith("outputs/")
    assert cfg.hydra.sweep.dir.startswith("outputs/multirun")


def test_typo_fails_at_composition():
    with pytest.raises(ConfigCompositionException):
        _compose(["mixer.smoothin=0.5"])
    with pytest.raises(ConfigCompositionException):
        _compose(["cluster.gamma=abc"])


INVALID = [
    ("cluster.gamma=0", "cluster.gamma", "> 0"),
    ("cluster.gamma=-0.1", "cluster.gamma", "> 0"),
    ("cluster.margin=-0.1", "cluster.margin", ">= 0"),
    ("cluster.threshold=0", "cluster.threshold", "> 0"),
    ("cluster.method=euclid", "cluster.method", "one of"),
    ("cluster.normalize=length", "cluster.normalize", "one of"),
    ("cluster.algorithm=ward", "cluster.algorithm", "one of"),
    ("cluster.band=0", "cluster.band", "integer >= 1"),
    ("cluster.reference=mean", "cluster.reference", "one of"),
    ("cluster.barycenter_gamma=0", "cluster.barycenter_gamma", "> 0"),
    ("cluster.barycenter_max_iter=0", "cluster.barycenter_max_iter", "integer >= 1"),
    ("mixer.smoothing=1.0", "mixer.smoothing", "[0, 1)"),
    ("mixer.smoothing=-0.1", "mixer.smoothing", "[0, 1)"),
    ("mixer.responsibility=posterior", "mixer.responsibility", "one of"),
    ("mixer.filter_domain=posterior", "mixer.filter_domain", "one of"),
    ("mixer.desired=oracle", "mixer.desired", "one of"),
    ("robot.control_rate_hz=50", "robot.control_rate_hz", "data.rate"),
    ("model.reg_covar=0", "model.reg_covar", "> 0"),
    ("model.inverse_reg_per_demo=-1", "model.inverse_reg_per_demo", ">= 0"),
    ("model.forward_reg_per_demo=-1", "model.forward_reg_per_demo", ">= 0"),
    ("model.forward_candidates=[]", "model.forward_candidates", "non-empty"),
    ("model.inverse_candidates=[0,2]", "model.inverse_candidates", "integers >= 1"),
    ("model.single_candidates=[]", "model.single_candidates", "non-empty"),
    ("model.max_iter=0", "model.max_iter", "integer >= 1"),
    ("model.tol=-1", "model.tol", ">= 0"),
    ("model.n_init=0", "model.n_init", "integer >= 1"),
    ("model.training=sgd", "model.training", "one of"),
    ("model.selection=cv", "model.selection", "one of"),
    ("model.gradient_steps=0", "model.gradient_steps", "integer >= 1"),
    ("model.gradient_lr=0", "model.gradient_lr", "> 0"),
    ("model.gradient_batch=0", "model.gradient_batch", "integer >= 1"),
    ("data.source=cloud", "data.source", "one of"),
    ("data.source=folder", "data.folder", "required"),
    ("data.setups=[]", "data.setups", "at least one"),
    ("data.repetitions=1", "data.repetitions", "integer >= 2"),
    ("data.n_cycles=0", "data.n_cycles", "integer >= 1"),
    ("data.rate=0", "data.rate", "> 0"),
    ("data.cutoff_hz=60", "data.cutoff_hz", "Nyquist"),
    ("data.heldout_repetitions=[4]", "data.heldout_repetitions", "repetitions in 1..3"),
    ("data.heldout_repetitions=[1,2,3]", "data.heldout_repetitions", "at least one"),
    ("data.on_error=ignore", "data.on_error", "one of"),
    ("episodes=-1", "episodes", "integer >= 1"),
    ("episodes=0", "episodes", "integer >= 1"),
    ("data.feature_scale=minmax", "data.feature_scale", "one of"),
    ("objective=''", "objective", "dotted"),
    ("bottle.seal_torque=-1", "bottle.seal_torque", "positive"),
    ("bottle.open_angle=0", "bottle.open_angle", "positive"),
    ("bottle.seal_drag=2", "bottle.seal_drag", "[0, 1]"),
    ("bottle.kinetic_torque=2", "bottle", "kinetic_torque <= restiction_torque"),
    ("robot.physics_dt=0.1", "robot", "physics_dt"),
    ("robot.cap=c9", "robot", "robot.cap"),
]


@pytest.mark.parametrize("override, key, problem", INVALID, ids=[i[0] for i in INVALID])
def test_invalid_value_names_its_key(override, key, problem):
    cfg = _compose([override])
    with pytest.raises(ConfigError) as info:
        validate(cfg)
    message = str(info.value)
    assert repr(key) in message or key in message
    assert problem in message


def test_train_validates_before_doing_anything(tmp_path):
    cfg = _compose(["mixer.smoothing=1.5", f"data.cache_dir={tmp_path}/cache"])
    with pytest.raises(ConfigError, match="mixer.smoothing"):
        torchmosaic.train.train(cfg, run_dir=tmp_path / "run")
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()


def test_train_refuses_a_checkpoint_and_names_evaluate(tmp_path):
    """``train checkpoint=X`` used to ignore X and retrain (issue 21): now a config error
    that names the app that evaluates a checkpoint, before anything runs."""
    checkpoint = tmp_path / "model.pt"
    cfg = _compose([f"checkpoint={checkpoint}", f"data.cache_dir={tmp_path}/cache"])
    validate(cfg)                         # the key is valid: evaluate and play read it
    with pytest.raises(ConfigError) as info:
        torchmosaic.train.train(cfg, run_dir=tmp_path / "run")
    assert info.value.key == "checkpoint"
    assert "never reads a checkpoint" in str(info.value)
    assert info.value.fix.startswith(f"python -m torchmosaic.evaluate checkpoint={checkpoint}")
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()
    described = Config.__doc__.split("checkpoint : str or None", 1)[1].split(" : ", 1)[0]
    assert "refuses it" in described and "instead of training" not in described


@pytest.mark.parametrize("override, nearest", [
    ("+mixer.smothing=0.5", "mixer.smoothing"),       # what Hydra suggests for the typo
    ("+data.on_eror=skip", "data.on_error"),
    ("+robot.max_grp=40", "robot.max_grip"),
    ("+sed=3", "seed"),
])
def test_keys_added_with_plus_are_rejected_with_the_nearest_key(override, nearest):
    cfg = _compose([override])            # Hydra composes it without a word
    with pytest.raises(ConfigError, match="unknown config key") as info:
        validate(cfg)
    assert info.value.key == override[1:].split("=")[0]
    assert f"did you mean {nearest}?" in str(info.value)
    assert info.value.fix == f"{nearest}={override.split('=')[1]}"


def test_group_options_are_checked_before_composition():
    """``+exp=lasaa`` is one config error listing conf/exp/*.yaml, not Hydra's exit 1."""
    from torchmosaic.cli import check_group_choices

    check_group_choices(["-m", "+exp=b4,lasa", "model=fast", "task=lasa",
                         "hparams_search=null", "hydra/launcher=parallel",
                         "+exp=choice(b4,b5)", "mixer.smoothing=0.5"])
    experiments = ", ".join(_options("exp"))
    for argv, key, fix in [(["+exp=lasaa"], "exp", "+exp=lasa"),
                           (["-m", "+exp=b4,b55"], "exp", "+exp=b5"),
                           (["task=lassa"], "task", "task=lasa")]:
        with pytest.raises(ConfigError) as info:
            check_group_choices(argv)
        assert info.value.key == key and info.value.fix == fix
        if key == "exp":
            assert f"The known experiments (conf/exp/*.yaml): {experiments}" in str(info.value)
    check_group_choices(["+exp=lasaa", "--config-dir", "elsewhere"])   # left to Hydra


def test_override_keys_are_checked_before_composition():
    from torchmosaic.cli import config_groups
    from torchmosaic.config import check_override_keys

    groups = config_groups()
    assert {"exp", "hydra/launcher", "model"} <= groups
    # known keys, group choices, hydra keys and flags pass
    check_override_keys(["-m", "+exp=b4", "model=fast", "hydra/launcher=parallel",
                         "hydra.run.dir=x", "mixer.smoothing=0.5,0.8", "--cfg", "job",
                         "~logger.progress", "data.setups=[b1c3]"], groups)
    with pytest.raises(ConfigError, match="did you mean mixer.smoothing") as info:
        check_override_keys(["mixer.smothing=0.5"], groups)
    assert info.value.fix == "mixer.smoothing=0.5"


# ---- one source for each value (issue 20, part 3) -------------------------------------------

def _schema_default(parts: list[str], schema: type = Config):
    """The schema class's own default at a dotted key: (True, value), or (False, None) for a
    field without one. A nested group descends by its type, so the bottle group's default is
    :class:`~torchmosaic.data.bottle.Bottle`'s, not the default bottle's."""
    import dataclasses
    import typing

    f = {f.name: f for f in dataclasses.fields(schema)}[parts[0]]
    sub = typing.get_type_hints(schema)[parts[0]]
    if dataclasses.is_dataclass(sub) and len(parts) > 1:
        return _schema_default(parts[1:], sub)
    if f.default is not dataclasses.MISSING:
        return True, f.default
    if f.default_factory is not dataclasses.MISSING:
        return True, f.default_factory()
    return False, None


def _repeated_values(conf: Path) -> list[str]:
    """``file: key`` for every value in a config file that repeats the schema's default."""
    import json

    import yaml

    repeated = []
    for path in sorted(conf.rglob("*.yaml")):
        group = path.relative_to(conf).parts[0]
        if group in ("hydra", "hparams_search"):      # Hydra's own nodes, the sweep's pins
            continue
        text = path.read_text()
        data = yaml.safe_load(text) or {}
        data.pop("defaults", None)
        glob = path.name == "config.yaml" or text.startswith("# @package _global_")

        def walk(node, parts, where):
            known, default = _schema_default(parts)
            if isinstance(node, dict) and not isinstance(default, dict):
                for name, value in node.items():
                    walk(value, parts + [str(name)], where)
            elif known and node != "???" and json.dumps(node, sort_keys=True) == json.dumps(
                    default, sort_keys=True):
                repeated.append(f"{where}: {'.'.join(parts)}")

        for name, value in data.items():
            walk(value, ([] if glob else [group]) + [str(name)], path.relative_to(conf))
    return repeated


def test_config_files_hold_only_what_differs_from_the_schema():
    """The schema's dataclasses hold the defaults; a YAML value that repeats one would be a
    second source that can drift (docs/configuration.md)."""
    assert _repeated_values(CONF) == []


def test_the_default_composition_is_the_schema():
    """Composing the default config adds nothing to the schema's defaults (its bottle is b4,
    loaded from conf/bottle/b4.yaml)."""
    composed = OmegaConf.to_container(_compose(), resolve=True)
    schema = OmegaConf.to_container(OmegaConf.structured(Config()), resolve=True)
    assert composed == schema


#: str options that take free text (paths, names, addresses), so no list of choices
FREE_TEXT = {"checkpoint", "objective", "data.folder", "data.setups", "data.cache_dir",
             "cluster.scheduler_address", "robot.model_path", "bottle.name",
             "bottle.description", "lasa.shapes"}


def test_every_str_option_declares_its_choices():
    import typing

    from torchmosaic.config import option_choices, schema_fields

    stringy = {key for key, f in schema_fields().items()
               if "str" in str(f.type) and "dict" not in str(f.type)}
    assert stringy - FREE_TEXT == set(option_choices()), \
        "a str option without metadata['choices'] (or one that should be in FREE_TEXT)"
    for key, (options, default) in option_choices().items():
        assert isinstance(options, tuple) and options and all(isinstance(o, str)
                                                              for o in options), key
        assert set(default if isinstance(default, list) else [default]) <= set(options), key
    assert typing.get_type_hints(Config)["bottle"].__name__ == "Bottle"


def test_the_code_checks_the_same_declaration_as_validate():
    """One tuple per option: the field's metadata is the object the using module checks."""
    from torchmosaic import cluster, dtw
    from torchmosaic.config import option_choices
    from torchmosaic.data import recording
    from torchmosaic.mosaic import mixer, models
    from torchmosaic.robot import config as robot_config

    owners = {
        "data.format": recording.FORMATS, "data.on_error": recording.ON_ERROR,
        "cluster.method": dtw.METHODS, "cluster.normalize": dtw.NORMALIZATIONS,
        "cluster.algorithm": cluster.ALGORITHMS,
        "model.inverse_inputs": models.INVERSE_INPUTS,
        "mixer.filter_domain": mixer.FILTER_DOMAINS,
        "mixer.responsibility": mixer.RESPONSIBILITIES, "mixer.desired": mixer.DESIRED,
        "robot.cap": robot_config.CAP_NAMES,
        "robot.previous_action": robot_config.PREVIOUS_ACTIONS,
        "robot.controllers": robot_config.CONTROLLERS,
    }
    choices = option_choices()
    for key, owned in owners.items():
        assert choices[key][0] is owned, f"{key}: validate reads another list than the code"
    # the using code rejects a value outside its tuple, and says which values it allows
    checks = {
        "cluster.method": lambda v: dtw.pairwise([torch.zeros(3, 1)] * 2, method=v),
        "cluster.normalize": lambda v: dtw.pairwise([torch.zeros(3, 1)] * 2, normalize=v),
        "cluster.algorithm": lambda v: cluster.agglomerative(torch.zeros(2, 2), 1.0, method=v),
        "data.on_error": lambda v: recording.read_dataset("nowhere", on_error=v),
        "robot.cap": lambda v: RobotConfig(cap=v),
        "robot.previous_action": lambda v: RobotConfig(previous_action=v),
        "robot.controllers": lambda v: RobotConfig(controllers=[v]),
    }
    for key, check in checks.items():
        with pytest.raises(ValueError) as info:
            check("nothing-of-the-kind")
        message = str(info.value)
        assert all(option in message for option in choices[key][0]), (key, message)
    # and validate's message names the key, the choices and the default as the fix
    cfg = _compose(["mixer.filter_domain=posterior"])
    with pytest.raises(ConfigError) as info:
        validate(cfg)
    assert str(list(mixer.FILTER_DOMAINS)) in str(info.value)
    assert info.value.fix == "set mixer.filter_domain=log_likelihood"


@pytest.mark.parametrize("old, new", [("task.shapes=[Angle]", "lasa.shapes=[Angle]"),
                                      ("task.rate=10", "lasa.rate=10"),
                                      ("mixer.compensation_torque=0.3",
                                       "mixer.action_offset=[0.3,0]")])
def test_a_moved_key_names_its_new_place(old, new):
    from torchmosaic.cli import config_groups
    from torchmosaic.config import check_override_keys

    with pytest.raises(ConfigError, match=f"is now {new.split('=')[0]}") as info:
        check_override_keys([old], config_groups())
    assert info.value.key == old.split("=")[0] and info.value.fix == new


def test_an_action_offset_of_the_wrong_length_names_the_channels(tmp_path):
    """mixer.action_offset is one value per action channel of the task: a bad list is a
    config error at validation (not numbers) or before any model is fitted (its length)."""
    from torchmosaic.config import Config
    from torchmosaic.pipeline import fit_modules
    from torchmosaic.tasks import learn_from_config
    from torchmosaic.tasks.bottle.config import DataConfig

    cfg = Config()
    cfg.mixer.action_offset = ["a"]
    with pytest.raises(ConfigError) as info:
        validate(cfg)
    assert info.value.key == "mixer.action_offset"
    cfg = Config(data=DataConfig(setups=["b1c3", "b4c3"], repetitions=2,
                                 heldout_repetitions=[2], n_cycles=2,
                                 cache_dir=str(tmp_path)))
    cfg.mixer.action_offset = [0.1, 0.0, 0.0]
    validate(cfg)
    fitted = []
    with pytest.MonkeyPatch.context() as patch:
        import torchmosaic.pipeline as pipeline

        patch.setattr(pipeline, "fit_modules", lambda *a, **k: fitted.append(1) or
                      fit_modules(*a, **k))
        with pytest.raises(ConfigError, match=r"bottle' has 2 action channels "
                                              r"\['torque', 'grip'\]") as info:
            learn_from_config(cfg, progress=False)
    assert info.value.key == "mixer.action_offset" and info.value.fix == \
        "mixer.action_offset=[0,0]"
    assert not fitted


def test_help_lists_every_key_with_its_description_choices_and_default():
    """``--help`` is generated from the one source: the schema's docstrings, choices and
    the composed defaults (issue 20, part 3, item 5)."""
    from torchmosaic._hydra import config_help
    from torchmosaic.config import key_descriptions, option_choices, schema_keys

    text = config_help("torchmosaic.train", "the training app")
    described = key_descriptions()
    leaves = [k for k in schema_keys() if not any(o.startswith(k + ".") for o in schema_keys())]
    assert sorted(described) == sorted(leaves)
    lines = text.splitlines()
    for key in leaves:
        assert described[key], f"{key} has no docstring entry in its schema"
        at = next(i for i, line in enumerate(lines) if line.strip().startswith(f"{key} = "))
        assert described[key].split()[0] in lines[at + 1], key      # the description follows
        if key in option_choices():
            assert "{" + ", ".join(option_choices()[key][0]) + "}" in lines[at], key
    composed = _compose()
    for key, shown in [("mixer.smoothing", "0.8"), ("bottle.seal_torque", "3.0"),
                       ("robot.control_rate_hz", "${data.rate}"), ("data.folder", "null"),
                       ("robot.compensation", "true"), ("lasa.rate", "25.0")]:
        assert f"    {key} = {shown}" in text
        assert str(OmegaConf.select(composed, key)).lower() in (shown, "none", "100.0")
    for group, options in [("bottle=", "b1 b2 b3 b4* b5 b6"), ("+exp=", "b1 b4 b5 b6 lasa"),
                           ("task=", "bottle* lasa"), ("model=", "default* fast gradient")]:
        assert f"  {group:<18} {options}" in lines
    assert "--hydra-help" in text
