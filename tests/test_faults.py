"""Crashes and concurrency: kills at random moments, damaged caches, stale temporaries.

``test_random_kills_lose_nothing`` is the measurement behind README.md's "Reliability"
section: it kills a small training run (``kill -9``, or SIGTERM every other time) at random
moments over its stages, twice in each stage (12 kills over the two cases), and after each kill checks that every file
under the run folder parses or loads (each ``.hydra/*.yaml`` whole, the TensorBoard events
readable up to the last finished stage), that the next run succeeds and cleans up, and that
no earlier run lost a file.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests import _forkserver
from torchmosaic._io import (
    MIN_STALE_AGE,
    atomic_open,
    check_manifest,
    remove_stale_temporaries,
    write_manifest,
)

ROOT = Path(__file__).resolve().parent.parent
# a small run (BIC: one fit per candidate, not one per held-out fold); logger.figures is set
# per run (below)
SMALL = ["+exp=b4", "model=fast", "cluster.barycenter_max_iter=5", "robot.evaluate=false",
         "logger.progress=false", "logger.tensorboard=true",
         "data.setups=[b1c3,b4c3]", "data.repetitions=2", "data.heldout_repetitions=[2]",
         "data.n_cycles=2", "model.selection=bic", "model.forward_candidates=[2,3]",
         "model.inverse_candidates=[2,3]", "model.single_candidates=[2,3]",
         "cluster.reference=medoid"]
STAGES = ("data", "cluster", "model", "evaluate")


def _age(path: Path, seconds: float) -> None:
    past = time.time() - seconds
    os.utime(path, (past, past))


# ---- stale temporaries -----------------------------------------------------------------

def test_stale_temporaries_go_and_a_live_writers_stay(tmp_path):
    run = tmp_path / "outputs" / "2026-01-01" / "10-00-00-000001"
    run.mkdir(parents=True)
    dead = run / ".metrics.json.abc123.tmp"
    dead.write_text("{half")
    _age(dead, 60)
    young = run / ".checkpoint.pt.def456.tmp"    # just created: its writer may lock it next
    young.write_text("x")
    cache = tmp_path / "outputs" / ".cache"
    partial = cache / ".synthetic-0123abcd.k2j3h4"
    (partial / "b1c3_r1").mkdir(parents=True)
    _age(partial, 60)
    keep = run / "metrics.json"
    keep.write_text("{}")
    with atomic_open(run / "table2.md") as handle:   # a live writer holds its lock
        handle.write("| b4 |")
        live = next(run.glob(".table2.md.*.tmp"))
        _age(live, 60)
        removed = remove_stale_temporaries(tmp_path / "outputs")
        assert live.exists()
    assert sorted(removed) == sorted([dead, partial])
    assert young.exists() and keep.exists() and (run / "table2.md").read_text() == "| b4 |"
    _age(young, MIN_STALE_AGE + 1)
    assert remove_stale_temporaries(tmp_path / "outputs") == [young]


def test_a_damaged_cache_entry_is_rebuilt(tmp_path, caplog):
    from torchmosaic.tasks.bottle.config import DataConfig
    from torchmosaic.tasks.bottle.demonstrations import _synthesize_cached

    data = DataConfig(setups=["b1c3"], repetitions=2, cache_dir=str(tmp_path / "cache"))
    first, cache = _synthesize_cached(data, progress=False)
    assert check_manifest(cache) is None
    victim = cache / "b1c3_r1" / "ft.csv"
    victim.write_bytes(victim.read_bytes()[:1000])          # truncated, as by a full disk
    assert "b1c3_r1/ft.csv has 1000 bytes" in check_manifest(cache)
    with caplog.at_level("WARNING", logger="torchmosaic"):
        again, cache2 = _synthesize_cached(data, progress=False)
    assert cache2 == cache and check_manifest(cache) is None
    assert [r.equals(s) for r, s in zip(first, again)] == [True, True]
    warning = caplog.text
    assert "damaged" in warning and "can be deleted" in warning and str(cache.parent) in warning
    # an added file is damage too
    (cache / "stray.txt").write_text("x")
    assert check_manifest(cache) == "stray.txt is not in the manifest"


def test_manifest_round_trip(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.csv").write_text("1,2\n")
    write_manifest(tmp_path)
    assert check_manifest(tmp_path) is None
    (tmp_path / "a" / "x.csv").write_text("1,3\n")             # same size, other bytes
    assert check_manifest(tmp_path) == "a/x.csv differs from the manifest (SHA-256)"
    (tmp_path / "a" / "x.csv").unlink()
    assert check_manifest(tmp_path) == "a/x.csv is missing"


# ---- run folders -----------------------------------------------------------------------

def test_a_run_never_takes_over_another_runs_folder(tmp_path):
    from torchmosaic.config import ConfigError
    from torchmosaic.train import prepare_run_dir, release_run_dir

    run = prepare_run_dir(tmp_path / "run")
    try:
        # another run started into the same folder while the first is still running
        code = ("import sys; from torchmosaic.train import prepare_run_dir\n"
                f"prepare_run_dir({str(run)!r})\n")
        proc = _forkserver.run([sys.executable, "-c", code], timeout=120,
                               env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert proc.returncode == 1 and "is in use by another run" in proc.stderr
    finally:
        release_run_dir(run)
    assert not (run / ".lock").exists()
    (run / "metrics.json").write_text("{}")
    with pytest.raises(ConfigError, match="already holds another run's metrics.json"):
        prepare_run_dir(run)
    assert (run / "metrics.json").read_text() == "{}"


def test_run_folder_names_are_unique_within_a_second():
    text = (ROOT / "conf" / "hydra" / "default.yaml").read_text()
    config = yaml.safe_load(text)
    assert config["run"]["dir"].endswith("${now:%H-%M-%S-%f}")
    assert config["sweep"]["dir"].endswith("${now:%H-%M-%S-%f}")


def test_evaluate_figures_are_written_atomically(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from torchmosaic.evaluate import _save_png

    fig = Figure()
    fig.subplots().plot([0, 1])
    path = tmp_path / "trace_mosaic_0.png"

    def killed(self, handle, **kwargs):
        handle.write(b"\x89PNG partial")
        raise KeyboardInterrupt               # as a kill midway would stop it

    monkeypatch.setattr(Figure, "savefig", killed)
    with pytest.raises(KeyboardInterrupt):
        _save_png(fig, path)
    assert list(tmp_path.iterdir()) == []     # no 0-byte or partial PNG under the final name
    monkeypatch.undo()
    _save_png(fig, path)
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_hydra_config_copies_are_hydras_own_written_atomically(tmp_path, monkeypatch):
    """``.hydra/*.yaml`` come from :class:`ConfigCopies` (Hydra's own, non-atomic writer is
    off), with the bytes Hydra would write; a kill before the rename keeps the old copy."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from hydra.core.utils import _save_config
    from omegaconf import open_dict

    import torchmosaic._io
    from torchmosaic._hydra import ConfigCopies

    def job_config(smoothing):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose("config", overrides=["+exp=b4", f"mixer.smoothing={smoothing}"],
                          return_hydra_config=True)
        with open_dict(cfg):
            cfg.hydra.runtime.output_dir = str(tmp_path / "run")
        return cfg

    cfg = job_config(0.5)
    assert cfg.hydra.output_subdir is None                # Hydra writes no copies itself
    callbacks = {c["_target_"] for c in cfg.hydra.callbacks.values()}
    assert "torchmosaic._hydra.ConfigCopies" in callbacks
    monkeypatch.setattr(HydraConfig.instance(), "cfg", None)   # undone after the test
    HydraConfig.instance().set_config(cfg)
    ConfigCopies().on_job_start(config=cfg, task_function=None)
    # the same bytes as Hydra's writer (hydra.core.utils._save_config), given the same nodes
    reference = tmp_path / "reference"
    task_cfg = cfg.copy()
    with open_dict(task_cfg):
        del task_cfg["hydra"]
    _save_config(task_cfg, "config.yaml", reference)
    _save_config(HydraConfig.instance().cfg, "hydra.yaml", reference)
    _save_config(cfg.hydra.overrides.task, "overrides.yaml", reference)
    copies = tmp_path / "run" / ".hydra"
    for name in ("config.yaml", "hydra.yaml", "overrides.yaml"):
        assert (copies / name).read_bytes() == (reference / name).read_bytes(), name
    # a kill after writing, before the rename: the previous copy stays whole
    cfg = job_config(0.8)
    HydraConfig.instance().set_config(cfg)

    def killed(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(torchmosaic._io.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        ConfigCopies().on_job_start(config=cfg, task_function=None)
    assert yaml.safe_load((copies / "config.yaml").read_text())["mixer"]["smoothing"] == 0.5
    assert sorted(p.name for p in copies.iterdir()) == ["config.yaml", "hydra.yaml",
                                                         "overrides.yaml"]


def _scalars(folder: Path) -> dict[str, list[float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder)).Reload()
    return {tag: [e.value for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_sigterm_closes_the_tensorboard_writer_and_exits_143(tmp_path):
    import signal

    from torchmosaic.cli import tensorboard_writer

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as stop:
        with tensorboard_writer(tmp_path / "tb") as writer:
            writer.add_scalar("loss", 0.25, 0)       # held in the writer's queue
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)                             # the handler runs before this ends
    assert stop.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before  # the previous handler is back
    assert _scalars(tmp_path / "tb") == {"loss": [0.25]}
    # an earlier Python handler (submitit's, say) is called instead, and the run goes on
    calls = []
    signal.signal(signal.SIGTERM, lambda signum, frame: calls.append(signum))
    try:
        with tensorboard_writer(tmp_path / "tb2") as writer:
            writer.add_scalar("loss", 0.5, 0)
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.1)
            assert calls == [signal.SIGTERM]
            writer.add_scalar("loss", 0.75, 1)
        assert _scalars(tmp_path / "tb2") == {"loss": [0.5, 0.75]}
    finally:
        signal.signal(signal.SIGTERM, before)
    with tensorboard_writer(tmp_path / "off", enabled=False) as writer:
        assert writer is None
    assert not (tmp_path / "off").exists()


# ---- random kills ----------------------------------------------------------------------

def _check_file(path: Path) -> None:
    """Parse or load one file of a run folder; raise if it is damaged."""
    if path.name == ".lock":
        assert path.stat().st_size == 0, path
    elif path.suffix == ".json":
        json.loads(path.read_text(encoding="utf-8"))
    elif path.suffix == ".pt":
        from torchmosaic.checkpoint import load_checkpoint, load_controllers

        load_controllers(load_checkpoint(path), source=path)
    elif path.suffix == ".png":
        from PIL import Image

        with Image.open(path) as image:
            image.verify()
    elif path.suffix == ".yaml":
        yaml.safe_load(path.read_text(encoding="utf-8"))
    elif path.suffix in (".md", ".log"):
        path.read_text(encoding="utf-8")
    elif path.name.startswith("events.out.tfevents."):
        from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

        for _ in EventFileLoader(str(path)).Load():   # a truncated last record ends it
            pass
    else:
        raise AssertionError(f"unexpected file {path}")


def _check_hydra_copies(run: Path, reference: Path, same_overrides: bool) -> None:
    """Each ``.hydra`` copy the run left is whole (a kill may come before they are written:
    Hydra opens the log first). A run started as the reference run was has its config and
    overrides; any run has every top-level key of the reference's, and as many overrides."""
    for name in ("config.yaml", "overrides.yaml", "hydra.yaml"):
        path = run / ".hydra" / name
        if not path.exists():
            continue
        got = yaml.safe_load(path.read_text(encoding="utf-8"))
        want = yaml.safe_load((reference / ".hydra" / name).read_text(encoding="utf-8"))
        if name == "hydra.yaml":
            assert got["hydra"]["runtime"]["output_dir"] == str(run), path
            assert set(got["hydra"]) == set(want["hydra"]), path
        elif same_overrides:
            assert got == want, path
        else:
            assert isinstance(got, type(want)) and len(got) == len(want), path


def _finished_stages(run: Path) -> set[str]:
    """The stages the run's log says ended (a stage's TensorBoard events are flushed first),
    and ``save`` once metrics.json is there."""
    log = run / "train.log"
    text = log.read_text(encoding="utf-8") if log.exists() else ""
    done = set(re.findall(r"\] - stage (\w+) +[\d.]+ s$", text, flags=re.MULTILINE))
    return done | ({"save"} if (run / "metrics.json").exists() else set())


def _check_tensorboard(run: Path) -> None:
    """The event files read back with every stage that ended before the kill."""
    finished = _finished_stages(run)
    if finished:
        tags = set(_scalars(run / "tensorboard"))
        assert {f"stage_seconds/{name}" for name in finished} <= tags, (finished, tags)


def _check_run(run: Path, reference: Path | None = None, same_overrides: bool = True) -> int:
    """Check every file of a run folder (temporaries aside); return how many were checked."""
    checked = 0
    for path in sorted(p for p in run.rglob("*") if p.is_file()):
        if path.name.endswith(".tmp") and path.name.startswith("."):
            continue                        # a killed writer's temporary: removed next start
        _check_file(path)
        checked += 1
    if reference is not None:
        _check_hydra_copies(run, reference, same_overrides)
    _check_tensorboard(run)
    return checked


def _temporaries(*roots: Path) -> list[Path]:
    found = []
    for root in roots:
        found += [p for p in root.rglob(".*.tmp")]
        found += [p for p in root.glob(".synthetic-*")]
    return found


def _run_folders(outputs: Path) -> set[Path]:
    return {p.parent for p in outputs.rglob(".hydra")} if outputs.is_dir() else set()


def _start(cwd: Path, cache: Path, *extra: str):
    return _forkserver.popen([sys.executable, "-m", "torchmosaic.train", *SMALL, *extra,
                              f"data.cache_dir={cache}"], cwd=cwd,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})


def _finish(proc) -> None:
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]


#: stage -> the log line that ends the stage before it (None: the job has started)
_AFTER = {"data": None, "cluster": "stage data ", "model": "stage cluster ",
          "evaluate": "stage model ", "save": "stage evaluate "}


def _wait_for_stage(proc, stage: str, outputs: Path, cache: Path, before: set) -> Path | None:
    """Block until ``proc`` enters ``stage``; return its run folder (None if it ended)."""
    while proc.poll() is None:
        if stage == "cache":
            if list(cache.glob(".synthetic-*")):
                new = _run_folders(outputs) - before
                return next(iter(new)) if new else None
        else:
            new = _run_folders(outputs) - before
            log = next(iter(new)) / "train.log" if new else None
            if log is not None and log.exists():
                if _AFTER[stage] is None or _AFTER[stage] in log.read_text(encoding="utf-8"):
                    return next(iter(new))
        time.sleep(0.002)
    return None


def _fingerprint(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in run.rglob("*")
            if p.is_file() and p.name != ".lock" and not p.name.endswith(".tmp")}


@pytest.mark.slow(first=True)          # the longest tests: they bound the suite's wall time
@pytest.mark.parametrize("plan", [("cache", "data", "cluster"), ("model", "evaluate", "save")],
                         ids=["first_stages", "last_stages"])
def test_random_kills_lose_nothing(tmp_path, plan):
    """Two kills in each stage of ``plan``, one ``kill -9`` and one SIGTERM (the two halves
    of the run's stages are two cases, so that pytest-xdist runs them side by side).

    The runs killed write the figures where a kill can come while they are written (the
    save stage); the first stages come before any figure, so that case draws none."""
    outputs, cache = tmp_path / "outputs", tmp_path / "cache"
    rng = random.Random(13)
    figures = f"logger.figures={str('save' in plan).lower()}"
    # a reference run: fills the cache, and gives the length of each stage
    proc = _start(tmp_path, cache, figures)
    _finish(proc)
    completed = {run: _fingerprint(run) for run in _run_folders(outputs)}
    (reference,) = completed
    _check_run(reference)
    assert _finished_stages(reference) == {"data", "cluster", "model", "evaluate", "save"}
    seconds = json.loads((reference / "metrics.json").read_text())["stage_seconds"]
    length = {"cache": 0.05, **seconds}

    kills, attempts, stages, checked, signals = 0, 0, {}, 0, {"SIGKILL": 0, "SIGTERM": 0}
    while kills < 2 * len(plan) and attempts < 6 * len(plan):
        stage = plan[attempts % len(plan)]
        attempts += 1
        if stage == "cache":              # kill while the synthetic cache is being written
            shutil.rmtree(cache, ignore_errors=True)
        before = _run_folders(outputs)
        proc = _start(tmp_path, cache, figures)
        run = _wait_for_stage(proc, stage, outputs, cache, before)
        time.sleep(rng.uniform(0.0, length[stage]))   # a random moment inside the stage
        if proc.poll() is not None:       # it finished first: not a kill
            _finish(proc)
            completed.update({r: _fingerprint(r) for r in _run_folders(outputs) - before})
            continue
        sigterm = kills % 2 == 1
        if sigterm:        # closes the TensorBoard writer, then exits 143 (128 + SIGTERM)
            proc.terminate()
        else:
            proc.kill()
        code = proc.wait(timeout=600)
        killed_at = time.perf_counter()
        kills += 1
        signals["SIGTERM" if sigterm else "SIGKILL"] += 1
        stages[stage] = stages.get(stage, 0) + 1
        # before the writer exists SIGTERM still has its default action (-15)
        assert code in ((128 + signal.SIGTERM, -signal.SIGTERM) if sigterm
                        else (-signal.SIGKILL,)), (code, proc.stderr.read()[-3000:])
        if code == 128 + signal.SIGTERM and run is not None:
            assert not (run / ".lock").exists()       # the run let go of its folder
        # every file the killed run left parses or loads; every cache entry is whole
        if run is not None:
            checked += _check_run(run, reference)
        for entry in cache.glob("synthetic-*") if cache.is_dir() else []:
            assert check_manifest(entry) is None, entry
        # the next run succeeds and removes the killed run's temporaries (those older than
        # MIN_STALE_AGE: a younger one could belong to a writer that has not locked it yet)
        time.sleep(max(0.0, MIN_STALE_AGE - (time.perf_counter() - killed_at)))
        before = _run_folders(outputs)
        _finish(_start(tmp_path, cache, "logger.figures=false"))
        new_runs = _run_folders(outputs) - before
        assert len(new_runs) == 1
        for done in new_runs:
            checked += _check_run(done, reference, same_overrides=False)
            completed[done] = _fingerprint(done)
        assert _temporaries(outputs, cache) == []
        # no completed run lost or changed a file
        for done, files in completed.items():
            assert _fingerprint(done) == files, done
    lost = sum(1 for done, files in completed.items() for name in files
               if not (done / name).is_file())
    print(f"\nkills survived: {kills} of {attempts} attempts; by stage: {stages}; by signal: "
          f"{signals}; files checked: {checked}; completed runs: {len(completed)}; files "
          f"lost: {lost}")
    assert kills >= 2 * len(plan) and lost == 0
    assert signals["SIGKILL"] == signals["SIGTERM"] == len(plan), signals
    assert set(stages) == set(plan), stages      # every stage was hit
