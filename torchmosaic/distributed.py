"""The pairwise DTW tiles on a Dask cluster (``cluster.backend=dask``; docs/distributed.md).

:func:`torchmosaic.dtw.pairwise` computes its matrix in independent tiles
(:func:`torchmosaic.dtw.pairwise_tiles`) and maps them over any
``concurrent.futures.Executor``. :func:`dask_executor` gives one that runs on Dask's
``distributed``: a scheduler at ``scheduler_address`` (started by ``dask scheduler``, or by
``dask-jobqueue`` on SLURM/PBS), or a ``LocalCluster`` on this machine when the address is
``None``. Dask, not Ray: it installs with pip alone, ships numpy/torch arrays between
processes without a separate object store, and ``dask-jobqueue`` starts workers through the
batch systems that hold most research clusters. Each worker needs torchmosaic (and builds
its own DTW kernel on first use, cached per machine).

Install: ``pip install "torchmosaic[distributed]"``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["DaskUnavailableError", "SchedulerUnreachableError", "dask_executor"]

_INSTALL = 'pip install "torchmosaic[distributed]"'


class DaskUnavailableError(ImportError):
    """``distributed`` is not installed; the message says what to install."""


class SchedulerUnreachableError(ConnectionError):
    """No Dask scheduler answers at the given address; the message names it."""

    def __init__(self, message: str, *, address: str):
        super().__init__(message)
        self.address = address


def _distributed():
    try:
        import distributed
    except ImportError as error:
        raise DaskUnavailableError(
            f"the Dask backend needs the 'distributed' package, which is not installed "
            f"({error}); install it with {_INSTALL}, or use the in-process backend"
        ) from None
    return distributed


#: seconds :func:`dask_executor` waits for a scheduler to answer, unless told otherwise
SCHEDULER_TIMEOUT = 10.0


@contextmanager
def dask_executor(scheduler_address: str | None = None, *, timeout: float | None = None,
                  **local_cluster) -> Iterator:
    """A ``concurrent.futures.Executor`` on a Dask cluster, for ``pairwise(executor=...)``.

    Parameters
    ----------
    scheduler_address : str, optional
        ``"tcp://host:8786"`` of a running scheduler; ``None`` starts a ``LocalCluster`` on
        this machine for the duration of the block (and closes it afterwards).
    timeout : float, optional
        Seconds to wait for the scheduler to answer (default :data:`SCHEDULER_TIMEOUT`).
    **local_cluster
        Arguments of ``distributed.LocalCluster`` (``n_workers``, ``processes``, ...), used
        only when ``scheduler_address`` is ``None``.

    Raises
    ------
    DaskUnavailableError
        ``distributed`` is not installed.
    SchedulerUnreachableError
        Nothing answers at ``scheduler_address`` within ``timeout``, or it is malformed.
    """
    distributed = _distributed()
    timeout = SCHEDULER_TIMEOUT if timeout is None else float(timeout)
    cluster = None
    if scheduler_address is None:
        cluster = distributed.LocalCluster(**local_cluster)
        address = cluster
    else:
        if not isinstance(scheduler_address, str) or not scheduler_address.strip():
            raise SchedulerUnreachableError(
                f"scheduler_address must be a Dask scheduler address such as "
                f"'tcp://host:8786', got {scheduler_address!r}", address=str(scheduler_address))
        address = scheduler_address
    try:
        try:
            client = distributed.Client(address, timeout=timeout)
        except (OSError, ValueError, TypeError) as error:
            raise SchedulerUnreachableError(
                f"no Dask scheduler answered at {scheduler_address!r} within {timeout:g} s "
                f"({type(error).__name__}: {error}); start one (dask scheduler, or "
                f"dask-jobqueue) and give its address, or leave the address empty for a "
                f"local cluster", address=str(scheduler_address)) from None
        try:
            yield client.get_executor(pure=False)
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
