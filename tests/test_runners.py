from __future__ import annotations

import os

import pytest

from gtrefine.pipeline.runners import local_runner, make_runner, threads_per_task


def _square_and_pid(value: int) -> tuple[int, int]:
    return value * value, os.getpid()


def test_the_local_runner_returns_every_task_under_its_label():
    tasks = [(f"chunk {i}", (i,)) for i in range(6)]
    results = dict(local_runner(2)(_square_and_pid, tasks))
    assert {label: square for label, (square, _) in results.items()} == {
        f"chunk {i}": i * i for i in range(6)
    }
    assert {pid for _, pid in results.values()} != {os.getpid()}  # the work ran in other processes


def test_threads_are_shared_out_and_bad_backends_refused():
    assert threads_per_task("dask", 8) == 1
    assert threads_per_task("local", 1) == len(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match="backend 'spark'"):
        make_runner("spark", 2)
    with pytest.raises(ValueError, match="--scheduler needs --backend dask"):
        make_runner("local", 2, "tcp://127.0.0.1:8786")
