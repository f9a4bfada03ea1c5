"""The per-log work of ``analyze`` on a Dask distributed cluster (``--scheduler``).

Each log is analysed by :func:`camplat_ident.pipeline._analyze_one` on a worker, exactly as
``--jobs`` does it in local processes, so the results are bit for bit those of a serial run;
the segments and configurations are then put together in the calling process. ``local``
starts a local cluster of ``jobs`` single-threaded worker processes; any other value is the
address of a running scheduler (``tcp://host:8786``), whose workers must be able to read the
logs (shared paths, or fsspec URLs: :mod:`camplat_ident.io.remote`). Needs the ``fleet``
extra: ``pip install 'camplat-ident[fleet]'``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from camplat_ident.errors import OptionError

CONNECT_TIMEOUT_S = 20.0  # how long to wait for a scheduler before giving up


class SchedulerError(OptionError):
    """The Dask scheduler cannot be used (not installed, not reachable)."""


def map_logs(
    work: Callable[..., Any],
    logs: Sequence[Path | str],
    options: Any,
    scheduler: str,
    jobs: int,
    say: Callable[[str], None],
) -> list[Any]:
    """``[work(log, options) for log in logs]``, computed on the cluster, in order."""
    import importlib

    try:  # (untyped: Any)
        distributed: Any = importlib.import_module("distributed")
    except ImportError as err:
        msg = (
            f"--scheduler {scheduler}: needs dask.distributed; install it with "
            "pip install 'camplat-ident[fleet]'"
        )
        raise SchedulerError(msg) from err
    cluster = None
    try:
        if scheduler == "local":
            cluster = distributed.LocalCluster(
                n_workers=max(1, jobs),
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            )
            client = distributed.Client(cluster)
        else:
            client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as err:
        if cluster is not None:
            cluster.close()
        msg = f"--scheduler {scheduler}: cannot reach the scheduler ({err})"
        raise SchedulerError(msg) from err
    try:
        say(f"analysing {len(logs)} logs on the Dask cluster at {client.scheduler.address}")
        futures = client.map(work, list(logs), [options] * len(logs), pure=False)
        return list(client.gather(futures))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
