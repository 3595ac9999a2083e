"""A task is a plug-in: a third one (tests/tasks/toy_task.py, a cart on two springs) runs
through the same app as the bottle and LASA, with nothing of it in torchmosaic/."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def cart():
    from torchmosaic import _config, tasks
    from torchmosaic._hydra import register_configs

    tasks.register_task("cart", "tests.tasks.toy_task:TASK")
    yield tasks.get_task("cart")
    tasks._REGISTERED.pop("cart", None)
    _config._REGISTERED_TASKS.discard("cart")
    register_configs()          # Hydra's schema without the cart's node again


def _compose(overrides):
    from hydra import compose, initialize_config_dir

    from torchmosaic._hydra import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=overrides)


def test_the_shipped_tasks_and_an_unknown_one():
    from torchmosaic.config import ConfigError, known_tasks, validate
    from torchmosaic.tasks import TaskNotFoundError, get_task, task_names

    assert {"bottle", "lasa"} <= set(task_names()) == set(known_tasks())
    with pytest.raises(TaskNotFoundError, match=r"no task 'cart'; the known tasks are"):
        get_task("cart")
    cfg = _compose(["task.name=cart"])
    with pytest.raises(ConfigError) as info:          # not registered: the config refuses it
        validate(cfg)
    assert info.value.key == "task.name"


def test_a_task_owns_its_config_node(cart):
    """The cart's own node, declared by its plug-in alone: it composes, converts to its
    dataclass, is checked by the plug-in with the key named, catches typos with the nearest
    key, and is described in --help; no task's node is in the shared config."""
    from tests.tasks.toy_task import CartConfig
    from torchmosaic import config
    from torchmosaic._hydra import config_help

    cfg = _compose(["task.name=cart", "cart.episodes=4"])
    plain = config.to_dataclass(config.validate(cfg))
    assert plain.cart == CartConfig(episodes=4)
    assert plain.data.rate == 100.0 and plain.lasa.rate == 25.0   # the shipped tasks' nodes
    with pytest.raises(config.ConfigError) as info:
        config.validate(_compose(["task.name=cart", "cart.episodes=1"]))
    assert info.value.key == "cart.episodes" and "integer >= 2" in str(info.value)
    with pytest.raises(config.ConfigError) as info:
        config.check_override_keys(["cart.epsodes=4"], set())
    assert info.value.fix == "cart.episodes=4"
    assert config.key_descriptions()["cart.stiff"] == "Stiffness (N/m) of the stiff spring."
    assert "    cart.episodes = 6\n        Demonstrations per spring" in config_help(
        "torchmosaic.train")
    shared = {f.name for f in __import__("dataclasses").fields(config.AppConfig)}
    assert not shared & {"data", "bottle", "robot", "lasa", "cart"}


def test_two_tasks_cannot_claim_one_node():
    from torchmosaic import _config, config, tasks
    from torchmosaic.tasks import TaskPlugin

    class Clash(TaskPlugin):
        name = "clash"
        config_nodes = {"data": dict}

    tasks.register_task("clash", f"{__name__}:_CLASH")
    globals()["_CLASH"] = Clash()
    try:
        with pytest.raises(ValueError, match="task 'clash' declares the config node 'data', "
                                             "which is task 'bottle''s"):
            config.config_schema()
    finally:
        tasks._REGISTERED.pop("clash", None)
        _config._REGISTERED_TASKS.discard("clash")
        del globals()["_CLASH"]
    config.config_schema()


@pytest.mark.slow
def test_a_third_task_trains_through_the_app(cart, tmp_path):
    """The app trains the cart task from its plug-in alone: two modules, one per spring,
    the generic metrics and figures, a checkpoint of its channels; evaluate refuses it (it
    has no evaluation hook) with the tasks that have one."""
    from torchmosaic.checkpoint import load_controllers
    from torchmosaic.config import ConfigError
    from torchmosaic.evaluate import evaluate
    from torchmosaic.train import train

    overrides = ["task.name=cart", "cluster.threshold=auto", "model.selection=bic",
                 "model.forward_candidates=[1,2,4]", "model.inverse_candidates=[1,2,4]",
                 "model.single_candidates=[2,4,8]", "logger.progress=false"]
    cfg = _compose(overrides)
    run = tmp_path / "run"
    objective = train(cfg, run_dir=run)
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["n_modules"] == 2
    assert sorted((c["labels"], c["size"]) for c in metrics["clusters"]) == [
        (["soft"], 6), (["stiff"], 6)]
    assert metrics["heldout_module_accuracy"]["mosaic"] == 1.0
    assert objective == pytest.approx(metrics["heldout_rmse"]["mosaic"])
    assert set(metrics["heldout_rmse_force"]) == {"mosaic", "single", "hard_switch"}
    assert metrics["springs"] == ["soft", "stiff"]          # the task's own metrics
    assert metrics["episodes_per_spring"] == 6              # ... and its own config node
    assert metrics["robot"] is None and "robot" not in metrics["stage_seconds"]
    for name in ("dtw_heatmap", "dendrogram"):
        assert (run / f"{name}.png").stat().st_size > 1000
    controllers = load_controllers(run / "checkpoint.pt")
    task = controllers["mosaic"].task
    assert (task.state_names, task.action_names) == (("x", "v"), ("force",))
    s, a = cart.load(None).episodes[0]
    action, lam = controllers["mosaic"].step(s[1], s[0], a[0])
    assert action.shape == (1,) and torch.isclose(lam.sum(), torch.tensor(1.0, dtype=lam.dtype))

    with pytest.raises(ConfigError) as info:
        evaluate(_compose([*overrides, f"checkpoint={run / 'checkpoint.pt'}"]),
                 run_dir=tmp_path / "evaluate")
    assert info.value.key == "task.name"
    assert "no evaluation hook" in str(info.value) and "'bottle', 'lasa'" in str(info.value)
    assert not (tmp_path / "evaluate").exists()
