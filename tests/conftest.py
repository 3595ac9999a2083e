import os

os.environ.setdefault("MUJOCO_GL", "egl")
# Under pytest-xdist with a worker per core, each worker (and each run it starts) gets one
# intra-op thread: two workers of two threads each on two cores spin against each other.
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0) >= (os.cpu_count() or 1):
    os.environ.setdefault("OMP_NUM_THREADS", "1")


import contextlib  # noqa: E402
import fcntl  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


class ExplodingPolicy:
    """A policy whose every step raises: what a crash in the controller looks like."""

    n_modules = 0

    def reset(self):
        pass

    def step(self, *args):
        raise FloatingPointError("boom")


@pytest.fixture
def exploding_policy():
    return ExplodingPolicy()


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module's tests (``pytestmark =
    pytest.mark.usefixtures("one_thread")``): its tensors are small, so one thread is faster,
    and far faster when the CPU is shared with other jobs (oversubscribed OpenMP threads
    spin). The count is restored after the module."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---- random models ---------------------------------------------------------------------------

def make_random_gmm(k: int, d: int, rng, spread: float = 1.0):
    """A random ``k``-component Gaussian mixture in ``d`` dimensions, float64.

    Parameters
    ----------
    k, d : int
        Components and dimensions.
    rng : numpy.random.Generator, torch.Generator or int
        A numpy generator gives the parameters as numpy arrays, for tests that build their
        references (scipy, scikit-learn, gmr) from them: Dirichlet(2) weights, means
        N(0, spread^2), covariances A A^T + 0.1 I with A ~ N(0, 1) times a scale drawn from
        U(0.3, 1) per component. A torch generator (drawn from in turn) or a seed (a fresh
        generator) gives a ``GaussianMixture``: weights U(0.2, 1.2) normalised, means
        N(0, spread^2), covariances A A^T + 0.3 I with A ~ N(0, 0.16).
    spread : float
        The means' standard deviation.

    Returns
    -------
    (weights, means, covariances) : ndarray, shapes (k,), (k, d), (k, d, d)
        For a numpy generator.
    GaussianMixture
        For a torch generator or a seed.
    """
    import numpy as np
    import torch

    if isinstance(rng, np.random.Generator):
        weights = rng.dirichlet(np.full(k, 2.0))
        means = rng.normal(scale=spread, size=(k, d))
        a = rng.normal(size=(k, d, d)) * rng.uniform(0.3, 1.0, size=(k, 1, 1))
        return weights, means, a @ a.transpose(0, 2, 1) + 0.1 * np.eye(d)
    from torchmosaic.gmm import GaussianMixture

    g = rng if isinstance(rng, torch.Generator) else torch.Generator().manual_seed(int(rng))
    f64 = torch.float64
    weights = torch.rand(k, generator=g, dtype=f64) + 0.2
    means = torch.randn(k, d, generator=g, dtype=f64) * spread
    a = torch.randn(k, d, d, generator=g, dtype=f64) * 0.4
    cov = a @ a.mT + 0.3 * torch.eye(d, dtype=f64)      # (k, d, d)
    return GaussianMixture.from_parameters(weights / weights.sum(), means, cov)


@pytest.fixture(scope="session")
def random_gmm():
    """:func:`make_random_gmm`, for a test to call (``random_gmm(k, d, rng, spread)``)."""
    return make_random_gmm


# ---- what the whole session shares, across pytest-xdist's workers -------------------------

@pytest.fixture(scope="session")
def shared_folder(tmp_path_factory) -> Path:
    """A folder every worker of this session sees (pytest-xdist gives each worker its own
    base temp folder, under one parent; without xdist: the base temp folder)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def _locked(handle):
    fcntl.flock(handle, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(handle, fcntl.LOCK_UN)


def made_once(shared_folder: Path, name: str, make) -> Path:
    """``shared_folder / name``, made by ``make(folder)`` in one worker only (the others
    wait on a file lock: pytest-xdist's "Making session-scoped fixtures execute only
    once"). A failure is recorded, so every worker that needs the folder fails with it."""
    folder = shared_folder / name
    done, failed = folder / ".done", shared_folder / f"{name}.failed"
    with open(shared_folder / f"{name}.lock", "a") as lock, _locked(lock):
        if failed.exists():
            pytest.fail(f"{name} failed in another worker:\n{failed.read_text()}")
        if not done.exists():
            try:
                make(folder)
            except BaseException as error:
                failed.write_text(f"{type(error).__name__}: {error}")
                raise
            done.touch()
    return folder


@pytest.fixture(scope="session")
def shared_cache(shared_folder) -> Path:
    """One ``data.cache_dir`` for the session: each synthesized data set is made once (the
    cache is safe for concurrent runs: torchmosaic.pipeline._synthesize_cached)."""
    cache = shared_folder / "cache"
    cache.mkdir(exist_ok=True)
    return cache


#: The shared trained run: a small bottle model trained through the command line, with the
#: robot evaluation at its end (one episode of each controller on b1).
TRAINED_RUN_ARGS = [
    "+exp=b1", "model=fast", "cluster.barycenter_max_iter=2", "logger=quiet",
    "data.setups=[b1c3,b4c3]", "data.repetitions=2", "data.heldout_repetitions=[2]",
    "data.n_cycles=2", "model.forward_candidates=[2,3]", "model.inverse_candidates=[2,3]",
    "model.single_candidates=[2,3]", "episodes=1",
    "robot.controllers=[mosaic,single,hard_switch,ramp]", "robot.workers=1",
    "robot.max_cycles=5"]


@dataclass(frozen=True)
class TrainedRun:
    run: Path                  # the run folder (read it; never write into it)
    checkpoint: Path
    cache: Path                # its data.cache_dir, with the synthesized data set
    args: tuple[str, ...]      # the command line it was trained with

    @property
    def metrics(self) -> dict:
        return json.loads((self.run / "metrics.json").read_text())


@pytest.fixture(scope="session")
def trained_run(shared_folder, shared_cache) -> TrainedRun:
    """``python -m torchmosaic.train`` once per session (TRAINED_RUN_ARGS), for the tests
    that only read a trained run. A test whose subject is training keeps its own run."""
    from tests import _forkserver

    args = [*TRAINED_RUN_ARGS, f"data.cache_dir={shared_cache}"]

    def make(folder: Path):
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        env.pop("HYDRA_FULL_ERROR", None)
        proc = _forkserver.run([sys.executable, "-m", "torchmosaic.train", *args,
                                f"hydra.run.dir={folder / 'run'}"], cwd=shared_folder,
                               env=env, timeout=900)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]

    folder = made_once(shared_folder, "trained_run", make)
    return TrainedRun(run=folder / "run", checkpoint=folder / "run" / "checkpoint.pt",
                      cache=shared_cache, args=tuple(args))


# ---- the order: balance pytest-xdist's workers ----------------------------------------------

def pytest_collection_modifyitems(config, items):
    """Start the slow tests first, spread over the workers.

    ``--dist worksteal`` first hands each of the N workers one contiguous 1/N of the
    collection, then moves tests from the tail of the longest queue to an idle worker. So
    the order here is N chunks of that size, each starting with its share of the slow tests
    (``@pytest.mark.slow(first=True)`` before the others, the tests on the shared trained run
    in one chunk, since the others would wait for it), then its share of the rest in their
    collected order. One worker (no xdist): the collected order.
    """
    workers = int(getattr(config, "workerinput", {}).get("workercount", 1))
    if workers < 2 or len(items) < workers:
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    rest = [item for item in items if not item.get_closest_marker("slow")]
    slow.sort(key=lambda item: not item.get_closest_marker("slow").kwargs.get("first", False))
    chunks: list[list] = [[] for _ in range(workers)]
    shared = [item for item in slow if "trained_run" in getattr(item, "fixturenames", ())]
    for n, item in enumerate(item for item in slow if item not in shared):
        chunks[n % workers].append(item)
    min(chunks, key=len).extend(shared)
    # the sizes worksteal's first round sends: len(pending) // nodes_remaining
    sizes, left = [], len(items)
    for n in range(workers):
        sizes.append(left // (workers - n))
        left -= sizes[-1]
    for chunk, size in zip(chunks, sizes):
        while len(chunk) < size and rest:
            chunk.append(rest.pop(0))
    items[:] = [item for chunk in chunks for item in chunk] + rest


def _no_compiled_step(*args, **kwargs):
    return None


@pytest.fixture(params=["compiled", "numpy"])
def online_backend(request, monkeypatch):
    """Run a test of ``MosaicMixer.step`` on both of its paths: the compiled step
    (``csrc/online_step.cpp``) and the numpy one that stands in where it cannot be built.
    Yields the backend's name; mixers snapshot their models at their first step, so build
    them inside the test."""
    from torchmosaic.mosaic import online

    if request.param == "compiled":
        if online.step_extension() is None:
            pytest.skip("the C++ online step could not be built here")
    else:
        monkeypatch.setattr(online, "_compiled_step", _no_compiled_step)
    return request.param


def online_backends(monkeypatch, *mixers):
    """Iterate over the paths of ``MosaicMixer.step`` inside one test (for tests whose setup
    costs more than their steps): yields "compiled" (where the C++ step is built) and then
    "numpy", each time with the ``mixers``' snapshots dropped, so that their next
    ``reset()`` or step takes one on that path."""
    from torchmosaic.mosaic import online

    compiled = online._compiled_step
    names = (["compiled"] if online.step_extension() is not None else []) + ["numpy"]
    for name in names:
        monkeypatch.setattr(online, "_compiled_step",
                            compiled if name == "compiled" else _no_compiled_step)
        for mixer in mixers:
            mixer._fast = None
        yield name
