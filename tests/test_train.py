"""The training app end to end, and sweeps (basic multirun, joblib, submitit local, optuna)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

from tests import _forkserver
from torchmosaic.checkpoint import load_checkpoint, load_controllers
from torchmosaic.train import train

ROOT = Path(__file__).resolve().parent.parent
CONF = ROOT / "conf"
# a quick learning half: small BIC sweeps, short EM, short barycenters
FAST = ["model=fast", "cluster.barycenter_max_iter=5", "robot.evaluate=false",
        "logger.progress=false"]
# a tiny data set for the sweeps (they test the launchers, not the learning)
SMALL = FAST + ["data.setups=[b1c3,b4c3]", "data.repetitions=2", "data.heldout_repetitions=[2]",
                "data.n_cycles=2", "model.forward_candidates=[2,3]",
                "model.inverse_candidates=[2,3]", "model.single_candidates=[2,3]",
                "cluster.reference=medoid", "logger=quiet"]
# the sweeps' points: BIC (one fit per candidate instead of one per held-out fold)
SWEEP = SMALL + ["model.selection=bic"]

METRIC_KEYS = {"n_modules", "clusters", "n_components", "heldout_rmse", "stage_seconds", "robot"}


@pytest.fixture(scope="session")
def cache_dir(shared_cache):
    return shared_cache


def _compose(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides))


@pytest.fixture(scope="module")
def default_run(tmp_path_factory, cache_dir):
    """One app run on the default data (quick model settings), shared by the tests below."""
    cfg = _compose(["+exp=b4", *FAST, f"data.cache_dir={cache_dir}"])
    run = tmp_path_factory.mktemp("default_run")
    objective = train(cfg, run_dir=run)
    return run, objective


# calibration: 3 modules of 3 / 24 / 57 on the default data, Table 2 (docs/calibration.md)
@pytest.mark.calibration
@pytest.mark.slow
def test_end_to_end_default_data(default_run, cache_dir):
    run, objective = default_run
    metrics = json.loads((run / "metrics.json").read_text())
    assert METRIC_KEYS <= set(metrics)
    assert objective == metrics["heldout_rmse"]["mosaic"]
    # the paper's three strategies (Table 2)
    assert metrics["n_modules"] == 3
    assert sorted(c["size"] for c in metrics["clusters"]) == [3, 24, 57]
    assert len(metrics["n_components"]) == 3
    assert all(set(n) == {"forward", "inverse"} for n in metrics["n_components"])
    for key in ("heldout_rmse", "heldout_rmse_rollout"):
        assert set(metrics[key]) == {"mosaic", "single", "hard_switch"}
    by_cluster = metrics["heldout_rmse_by_cluster"]
    assert set(by_cluster) == {"mosaic", "single", "hard_switch", "mosaic_oracle"}
    assert all(len(v) == 3 and all(x > 0 for x in v) for v in by_cluster.values())
    assert set(metrics["heldout_rmse_oracle"]) == {"mosaic"}
    assert {"data", "cluster", "model", "evaluate", "save"} <= set(metrics["stage_seconds"])
    assert metrics["robot"] is None                      # robot.evaluate=false
    for name in ("dtw_heatmap", "dendrogram", "bic", "profiles", "demonstration",
                 "responsibilities"):
        assert (run / f"{name}.png").stat().st_size > 1000
    # the criterion and the chosen number of Gaussians of every model
    selection = metrics["model_selection"]
    config = load_checkpoint(run / "checkpoint.pt")["config"]
    assert selection["criterion"] == config["model"]["selection"]
    assert [{kind: m[kind]["n_components"] for kind in m} for m in selection["modules"]] \
        == metrics["n_components"]
    assert all(m[kind]["criterion"] == selection["criterion"]
               for m in selection["modules"] + [selection["single"]] for kind in m)
    for module, curves in zip(selection["modules"], metrics["bic"]):
        for kind, curve in curves.items():  # the chosen K is the curve's minimum
            assert int(min(curve, key=curve.get)) == module[kind]["n_components"]
    table = (run / "table2.md").read_text()
    assert "| b4 | I |" in table and "Cluster" in table
    events = list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert events
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logged = EventAccumulator(str(run / "tensorboard"), size_guidance={"images": 0}).Reload()
    assert {"figures/bic", "figures/dendrogram", "figures/demonstration"} \
        <= set(logged.Tags()["images"])
    # TensorBoard shows the saved PNG's own pixels (decoded by Pillow here), not a redraw
    import io

    from PIL import Image
    for name in ("bic", "dendrogram"):
        shown = Image.open(io.BytesIO(logged.Images(f"figures/{name}")[-1].encoded_image_string))
        saved = Image.open(run / f"{name}.png")
        assert shown.size == saved.size
        assert np.array_equal(np.asarray(shown.convert("RGB")), np.asarray(saved.convert("RGB")))
    # the checkpoint round-trips into the three controllers
    checkpoint = load_checkpoint(run / "checkpoint.pt")
    assert checkpoint["config"]["bottle"]["name"] == "b4"
    assert checkpoint["cycle_angle"] > 0
    controllers = load_controllers(run / "checkpoint.pt")
    assert controllers["mosaic"].n_modules == 3
    action, resp = controllers["mosaic"].step(0.0, 0.0, (0.0, 0.0))
    assert action.shape == (2,) and resp.shape == (3,) and torch.isfinite(action).all()
    # the synthesized set went into the cache, keyed by the data config's hash
    assert Path(metrics["data_source"]).parent == Path(cache_dir)
    assert Path(metrics["data_source"]).name.startswith("synthetic-")


# calibration: mosaic < single held-out RMSE, seed 0, on the data of docs/calibration.md
@pytest.mark.calibration
@pytest.mark.slow
def test_mosaic_heldout_rmse_below_single(tmp_path, cache_dir):
    """Teacher-forced one-step action RMSE on held-out repetition 3 (issue 5's check), with
    the paper's GMR in the inverse models (``model.inverse_inputs=all``), which that claim
    is about. The default gate on the states trades this one-step error for the closed
    loop (docs/results.md, "What the inverse model is conditioned on": below the single
    GMM's on 1 of 3 data seeds), so the check is not made for it.

    One run on one seed; benchmarks/heldout_study.py gives the spread over seeds (README.md,
    "Held-out action error")."""
    cfg = _compose(["+exp=b4", *FAST, f"data.cache_dir={cache_dir}",
                    "model.inverse_inputs=all"])
    train(cfg, run_dir=tmp_path / "run")
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["heldout_rmse"]["mosaic"] < metrics["heldout_rmse"]["single"]


def _run_app(args, tmp_path, timeout=600):
    env = {**os.environ, "HYDRA_FULL_ERROR": "1", "PYTHONPATH": str(ROOT)}
    proc = _forkserver.run([sys.executable, "-m", "torchmosaic.train", *args], cwd=tmp_path,
                           env=env, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return proc


def _sweep_metrics(sweep_dir: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(sweep_dir.glob("*/metrics.json"))]


@pytest.mark.slow
def test_small_multirun(tmp_path, cache_dir):
    sweep = tmp_path / "sweep"
    _run_app(["-m", "+exp=b4", *SWEEP, f"data.cache_dir={cache_dir}",
              f"hydra.sweep.dir={sweep}", "mixer.smoothing=0.5,0.8"], tmp_path)
    metrics = _sweep_metrics(sweep)
    assert len(metrics) == 2
    smoothing = sorted(yaml.safe_load((p / ".hydra" / "config.yaml").read_text())
                       ["mixer"]["smoothing"] for p in sweep.iterdir() if p.is_dir()
                       and not p.name.startswith("."))
    assert smoothing == [0.5, 0.8]
    assert all(METRIC_KEYS <= set(m) for m in metrics)


def _run_failing_sweep(args, tmp_path, timeout=600):
    """A sweep with a failed point: exit status 2, the summary, and no traceback."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("HYDRA_FULL_ERROR", None)
    proc = _forkserver.run([sys.executable, "-m", "torchmosaic.train", "-m", *args],
                           cwd=tmp_path, env=env, timeout=timeout)
    assert proc.returncode == 2, proc.stdout[-3000:] + proc.stderr[-5000:]
    assert "Traceback" not in proc.stderr and "Error executing job" not in proc.stderr
    return proc


@pytest.mark.slow
def test_a_sweep_goes_on_past_a_point_with_bad_input(tmp_path, cache_dir):
    """Point 0 has a value that only the run rejects (mixer.smoothing=1.5, a range check);
    point 1 still runs, and the sweep ends with the list of failed points and exit 2."""
    sweep = tmp_path / "sweep"
    proc = _run_failing_sweep(["+exp=b4", *SWEEP, f"data.cache_dir={cache_dir}",
                               f"hydra.sweep.dir={sweep}", "mixer.smoothing=1.5,0.5"],
                              tmp_path)
    metrics = _sweep_metrics(sweep)
    assert len(metrics) == 1 and METRIC_KEYS <= set(metrics[0])
    assert (sweep / "1" / "metrics.json").is_file() and not (sweep / "1" / "failed.json").exists()
    record = json.loads((sweep / "0" / "failed.json").read_text())
    assert record["job"] == 0 and "mixer.smoothing=1.5" in record["overrides"]
    assert "mixer.smoothing" in record["message"] and "got 1.5" in record["message"]
    config = yaml.safe_load((sweep / "0" / record["config"]).read_text())
    assert config["mixer"]["smoothing"] == 1.5                  # the failed point's config
    listing = json.loads((sweep / "failed.json").read_text())
    assert listing["points"] == 2
    assert [(f["job"], f["point"]) for f in listing["failed"]] == [(0, ["mixer.smoothing=1.5"])]
    assert "1 of 2 sweep points failed (exit status 2)" in proc.stderr
    assert "job 0: mixer.smoothing=1.5" in proc.stderr


@pytest.mark.slow
def test_a_parallel_sweep_lists_every_failed_point(tmp_path, cache_dir):
    """joblib runs the points in parallel processes: each records its own failure, and the
    sweep's end merges them (both points fail fast here, before any learning)."""
    sweep = tmp_path / "sweep"
    proc = _run_failing_sweep(["+exp=b4", *SWEEP, f"data.cache_dir={cache_dir}",
                               f"hydra.sweep.dir={sweep}", "hydra/launcher=parallel",
                               "mixer.smoothing=1.5,2.0"], tmp_path)
    listing = json.loads((sweep / "failed.json").read_text())
    assert [(f["job"], f["point"]) for f in listing["failed"]] \
        == [(0, ["mixer.smoothing=1.5"]), (1, ["mixer.smoothing=2.0"])]
    assert "2 of 2 sweep points failed" in proc.stderr


@pytest.mark.slow
def test_joblib_launcher(tmp_path, cache_dir):
    sweep = tmp_path / "sweep"
    _run_app(["-m", "+exp=b1", *SWEEP, f"data.cache_dir={cache_dir}",
              f"hydra.sweep.dir={sweep}", "hydra/launcher=parallel",
              "mixer.responsibility=joint,conditional"], tmp_path)
    assert len(_sweep_metrics(sweep)) == 2


@pytest.mark.slow
def test_submitit_local_launcher(tmp_path, cache_dir):
    sweep = tmp_path / "sweep"
    _run_app(["-m", "+exp=b4", *SWEEP, f"data.cache_dir={cache_dir}",
              f"hydra.sweep.dir={sweep}", "hydra/launcher=local",
              "hydra.launcher.timeout_min=10", "mixer.smoothing=0.3"], tmp_path)
    assert len(_sweep_metrics(sweep)) == 1
    assert list(sweep.glob(".submitit/*")) or list(sweep.rglob("*submitit*"))


@pytest.mark.slow
def test_optuna_search(tmp_path, cache_dir):
    sweep = tmp_path / "sweep"
    _run_app(["+exp=b4", *SWEEP, f"data.cache_dir={cache_dir}", "hparams_search=mosaic_optuna",
              f"hydra.sweep.dir={sweep}", "hydra.sweeper.n_trials=2",
              "hydra.sweeper.sampler.n_startup_trials=2"], tmp_path)
    metrics = _sweep_metrics(sweep)
    assert len(metrics) == 2
    best = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    values = [m["heldout_rmse"]["mosaic"] for m in metrics]
    assert best["best_value"] == pytest.approx(min(values))


@pytest.mark.slow
def test_gradient_training_on_a_recorded_folder(tmp_path, trained_run):
    """model.training=gradient reports whether fine-tuning improved the held-out error;
    data=recorded reads a folder of recordings (here the shared trained run's synthetic
    set, written to the cache by write_dataset in the documented format)."""
    tiny = [o for o in SWEEP if not o.startswith("logger")] + [
        "logger.tensorboard=true", "logger.figures=false", "logger.progress=false"]
    folder = Path(trained_run.metrics["data_source"])
    assert folder.parent == trained_run.cache and folder.name.startswith("synthetic-")
    run = tmp_path / "gradient"
    train(_compose(["+exp=b4", *tiny, "data=recorded", f"data.folder={folder}",
                    "model.training=gradient", "model.gradient_steps=4",
                    "model.gradient_batch=4"]), run_dir=run)
    metrics = json.loads((run / "metrics.json").read_text())
    gradient = metrics["gradient"]
    assert set(gradient) == {"heldout_rmse_before", "heldout_rmse_after", "improved",
                             "heldout_rmse_rollout_before", "heldout_rmse_rollout_after"}
    assert gradient["improved"] == (gradient["heldout_rmse_after"]
                                    < gradient["heldout_rmse_before"])
    assert gradient["heldout_rmse_after"] == pytest.approx(metrics["heldout_rmse"]["mosaic"])
    assert metrics["data_source"] == str(folder)
    assert "gradient" in metrics["stage_seconds"]
    # the same recordings give the same clustering as the synthetic run
    assert metrics["clusters"] == trained_run.metrics["clusters"]


@pytest.mark.slow
def test_heldout_study_script(tmp_path, cache_dir):
    """benchmarks/heldout_study.py runs, and its JSON agrees with its own per-run numbers."""
    out = tmp_path / "study.json"
    args = [sys.executable, str(ROOT / "benchmarks" / "heldout_study.py"), "--seeds", "0,1",
            "--data-seeds", "", "--json", str(out), "--overrides", *SMALL,
            f"data.cache_dir={cache_dir}"]
    done = _forkserver.run(args, timeout=600, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr[-2000:]
    study = json.loads(out.read_text())
    runs = study["runs"]
    assert [r["overrides"][-1] for r in runs] == ["seed=0", "seed=1"]
    wins = sum(r["teacher"]["mosaic"] < r["teacher"]["single"] for r in runs)
    assert study["summary"]["teacher_below_single"]["mosaic"] == wins
    assert study["summary"]["runs"] == 2
    assert "below the single GMM in 2 runs" in done.stdout


def test_every_task_has_a_plugin():
    """train() runs the plug-in of task.name: each name the config accepts has one, named
    as the config names it, with the channels of its episodes."""
    from torchmosaic.config import known_tasks
    from torchmosaic.tasks import TaskPlugin, get_task, task_names

    assert {"bottle", "lasa"} <= set(known_tasks()) == set(task_names())
    for name in known_tasks():
        plugin = get_task(name)
        assert isinstance(plugin, TaskPlugin) and plugin.name == name
        assert plugin.task.d_s >= 1 and plugin.task.d_a >= 1
