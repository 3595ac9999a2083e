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
    from torchmosaic import config, tasks

    tasks.register_task("cart", "tests.tasks.toy_task:TASK")
    yield tasks.get_task("cart")
    tasks._REGISTERED.pop("cart", None)
    config._REGISTERED_TASKS.discard("cart")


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
