"""Where chunk tasks run: a local process pool (joblib) or a Dask cluster.

A runner takes a task function and a list of ``(label, arguments)`` pairs and yields
``(label, result)`` as tasks finish, in any order (the label says which task it was: a chunk of
anchors, a run of scans). Tasks write their frames to the shared output folder themselves, so a
Dask cluster needs the dataset and the output folder at the same paths on every machine.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable, Iterator
from typing import Any

from gtrefine.errors import OptionError

BACKENDS = ("local", "dask")
Task = tuple[Any, tuple]
Runner = Callable[[Callable[..., Any], list[Task]], Iterator[tuple[Any, Any]]]


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, e.g. under taskset or a batch
    scheduler)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # platforms without sched_getaffinity
        return max(1, os.cpu_count() or 1)


def threads_per_task(backend: str, workers: int) -> int:
    """Threads each task may use so that ``workers`` parallel tasks do not oversubscribe the cores.

    Local: ``cores // workers`` (joblib gives each process the same limit for BLAS and OpenMP).
    Dask: one thread a task; run dask workers with as many single-threaded slots as cores
    (distributed already limits BLAS and OpenMP to one thread per worker process).
    """
    if backend == "dask":
        return 1
    return max(1, usable_cores() // workers)


def parent_gone(parent: tuple[str, int] | None) -> bool:
    """True when the run's main process (``(host, pid)``) has died: its workers stop then."""
    if parent is None:
        return False
    host, pid = parent
    if host != socket.gethostname():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def main_process() -> tuple[str, int]:
    return socket.gethostname(), os.getpid()


def _watch(parent: tuple[str, int], interval_s: float) -> None:
    while not parent_gone(parent):
        threading.Event().wait(interval_s)
    os._exit(1)  # the main process is gone: nobody reads what this worker would compute or write


def watch_parent(parent: tuple[str, int] | None, interval_s: float = 1.0) -> None:
    """In a worker process: a daemon thread that ends the process once ``parent`` has died, busy or
    idle, whatever the backend (joblib/loky, Dask), so that no worker outlives its run. Once per
    process."""
    if parent is None or parent == main_process():
        return
    name = f"gtrefine-watch-{parent[0]}-{parent[1]}"
    if any(thread.name == name for thread in threading.enumerate()):
        return
    threading.Thread(target=_watch, args=(parent, interval_s), name=name, daemon=True).start()


def _labelled(
    function: Callable[..., Any],
    label: Any,
    arguments: tuple,
    parent: tuple[str, int] | None = None,
) -> tuple[Any, Any]:
    watch_parent(parent)
    return label, function(*arguments)


def local_runner(workers: int) -> Runner:
    def run(function: Callable[..., Any], tasks: list[Task]) -> Iterator[tuple[Any, Any]]:
        from joblib import Parallel, delayed

        parent = main_process()
        yield from Parallel(n_jobs=workers, return_as="generator_unordered")(
            delayed(_labelled)(function, label, arguments, parent) for label, arguments in tasks
        )

    return run


def dask_runner(workers: int, scheduler: str | None = None) -> Runner:
    """Runs on the Dask cluster at ``scheduler`` (``tcp://HOST:PORT``), or on a local cluster of
    ``workers`` single-threaded processes on 127.0.0.1 that lives for the duration of the run."""

    def run(function: Callable[..., Any], tasks: list[Task]) -> Iterator[tuple[Any, Any]]:
        try:
            from distributed import Client, LocalCluster, as_completed
        except ImportError:
            raise OptionError(
                "--backend dask needs the 'distributed' package: pip install 'clouddiffusion[dask]'"
            ) from None
        cluster = None
        if scheduler is None:
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                silence_logs=40,
            )
        client = Client(cluster if cluster is not None else scheduler, timeout="30s")
        try:
            parent = main_process()
            futures = [
                client.submit(_labelled, function, label, arguments, parent, pure=False)
                for label, arguments in tasks
            ]
            for future in as_completed(futures):
                yield future.result()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

    return run


def make_runner(backend: str, workers: int, scheduler: str | None = None) -> Runner:
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}: choose one of {', '.join(BACKENDS)}")
    if scheduler is not None and backend != "dask":
        raise ValueError("--scheduler needs --backend dask")
    return dask_runner(workers, scheduler) if backend == "dask" else local_runner(workers)
