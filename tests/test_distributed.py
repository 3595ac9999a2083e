"""The pairwise matrix in tiles, in process and on a local 2-worker Dask cluster (issue 19)."""

from __future__ import annotations

import importlib
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

from torchmosaic.config import ClusterConfig, ConfigError
from torchmosaic.pipeline import discover_modules
from torchmosaic.task import Task

# the package exports a function named dtw, which shadows the submodule attribute
tdtw = importlib.import_module("torchmosaic.dtw")


def _series(n=23, seed=0):
    gen = torch.Generator().manual_seed(seed)
    lengths = torch.randint(20, 41, (n,), generator=gen)
    return [torch.randn(int(t), 3, generator=gen, dtype=torch.float64).cumsum(0) * 0.1
            for t in lengths]


def test_tiles_cover_the_upper_triangle_once():
    for n, size in ((1, 4), (7, 3), (23, 5), (16, 16), (17, 256)):
        seen = torch.zeros(n, n, dtype=torch.long)
        for r0, r1, c0, c1 in tdtw.pairwise_tiles(n, size):
            assert r0 <= c0 and r1 - r0 <= size and c1 - c0 <= size
            seen[r0:r1, c0:c1] += 1
        assert torch.equal(torch.triu(seen), torch.triu(torch.ones(n, n, dtype=torch.long)))


@pytest.mark.parametrize("method", ["divergence", "soft", "dtw"])
@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_any_tiling_and_executor_gives_the_one_tile_matrix(method, backend):
    if backend == "cpp" and not tdtw.kernel_available():
        pytest.skip("C++ kernel not available")
    series = _series(n=9 if backend == "torch" else 23)
    whole = tdtw.pairwise(series, method=method, backend=backend, tile_size=len(series))
    tiled = tdtw.pairwise(series, method=method, backend=backend, tile_size=4)
    with ThreadPoolExecutor(2) as pool:
        threaded = tdtw.pairwise(series, method=method, backend=backend, tile_size=3,
                                 executor=pool)
    torch.testing.assert_close(tiled, whole, rtol=0, atol=1e-12)
    torch.testing.assert_close(threaded, whole, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="tile_size"):
        tdtw.pairwise(series, tile_size=0)


def test_local_dask_cluster_gives_the_in_process_matrix():
    distributed = pytest.importorskip("distributed")
    from torchmosaic.distributed import dask_executor

    series = _series()
    local = tdtw.pairwise(series)

    class TilesDone(distributed.diagnostics.plugin.SchedulerPlugin):
        def __init__(self):
            self.done = {}

        def transition(self, key, start, finish, *args, **kwargs):
            if finish == "memory" and str(key).startswith("_run_tile"):
                self.done[key] = kwargs.get("worker")

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        seen = TilesDone()
        cluster.scheduler.add_plugin(seen)
        with dask_executor(cluster.scheduler_address) as executor:
            remote = tdtw.pairwise(series, tile_size=5, executor=executor)
        assert len(cluster.scheduler.workers) == 2
    assert len(seen.done) == len(tdtw.pairwise_tiles(len(series), 5)) == 15  # ran there
    torch.testing.assert_close(remote, local, rtol=0, atol=1e-12)


def test_bad_scheduler_address_is_a_config_error_naming_the_key(monkeypatch):
    pytest.importorskip("distributed")
    import torchmosaic.distributed

    # Dask retries a refused connection until the timeout: 1 s here instead of 10 s
    monkeypatch.setattr(torchmosaic.distributed, "SCHEDULER_TIMEOUT", 1.0)
    episodes = [(s[:, :2], s[:, 2:]) for s in _series(n=4)]
    task = Task("reach", ("x", "y"), ("vx",))
    cluster = ClusterConfig(threshold=1.0, backend="dask",
                            scheduler_address="tcp://127.0.0.1:9")
    with pytest.raises(ConfigError, match="cluster.scheduler_address") as error:
        discover_modules(episodes, task, cluster)
    assert error.value.key == "cluster.scheduler_address"
    assert "127.0.0.1:9" in str(error.value) and "within 1 s" in str(error.value)


def test_missing_dask_is_a_config_error_naming_the_install(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_distributed(name, *args, **kwargs):
        if name == "distributed" or name.startswith("distributed."):
            raise ImportError("No module named 'distributed'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_distributed)
    episodes = [(s[:, :2], s[:, 2:]) for s in _series(n=4)]
    cluster = ClusterConfig(threshold=1.0, backend="dask")
    with pytest.raises(ConfigError, match=r"torchmosaic\[distributed\]") as error:
        discover_modules(episodes, Task("reach", ("x", "y"), ("vx",)), cluster)
    assert error.value.key == "cluster.backend"
