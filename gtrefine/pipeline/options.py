"""The run options of a job: how it runs, as opposed to what it computes (the config sections).

A ``RunOptions`` is built once (by the command line, or by a caller of ``SequenceBuild`` and
``PoseRefinement``), validated then, and handed down unchanged; no job reads a process-wide
switch. Unlike the config, run options may change between an interrupted run and its resume:
``--workers 8`` resumes a build started with ``--workers 2`` and ends with the same bytes. The
exceptions, which a resume refuses to mix, are the output ``fmt`` and the inputs they name
(``root``, ``poses_file``, ``dataset``), checked against the manifest by ``pipeline.job``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from typing import Any

from gtrefine.datasets import DEFAULT_DATASET
from gtrefine.errors import OptionError
from gtrefine.io.shards import FORMATS
from gtrefine.pipeline.runners import BACKENDS

DEFAULT_OUT = "out/gtrefine"


def parse_frame_range(text: str | None) -> range | None:
    """``START:STOP`` (half-open, either side may be empty; ``N`` alone is frame N) to a range;
    None (all frames) for an empty text. An open STOP is 2**31 - 1, cut to the sequence by
    :func:`frames_within`."""
    if text is None or not str(text).strip():
        return None
    start_text, sep, stop_text = str(text).strip().partition(":")
    try:
        start = int(start_text) if start_text else 0
        stop = (int(stop_text) if stop_text else 2**31 - 1) if sep else start + 1
    except ValueError:
        raise OptionError(f"--frames {text!r}: expected START:STOP, for example 0:100") from None
    if not 0 <= start < stop:
        raise OptionError(f"--frames {text!r}: START must be >= 0 and below STOP")
    return range(start, stop)


def frames_within(frames: range | None, count: int) -> range:
    """The frames asked for (all of them for None) within a sequence of ``count`` frames; a range
    reaching past its end is an ``OptionError`` when it was written with an explicit STOP."""
    if frames is None:
        return range(count)
    stop = count if frames.stop == 2**31 - 1 else frames.stop
    if not frames.start < stop <= count:
        end = "" if frames.stop == 2**31 - 1 else str(frames.stop)
        raise OptionError(f"--frames {frames.start}:{end}: the sequence has frames 0..{count - 1}")
    return range(frames.start, stop)


@dataclass(frozen=True)
class RunOptions:
    """How one gtrefine job runs. Every field has the command line's default.

    ``root``/``dataset``: where the sequences are read (``--root``, ``--dataset``); ``seq``: the
    sequence of the job (a command over several makes one copy each, :meth:`replace`); ``out``: the
    output root; ``workers``, ``backend`` (``local`` or ``dask``) and ``scheduler`` (a Dask
    address): where chunks run; ``fmt``: ``parquet`` or ``npz`` frame files; ``frames``: the
    anchors (``START:STOP`` text or a range; None for all); ``name``: the build's folder under
    ``out`` (default: the variant); ``poses_file``: poses replacing the sequence's own;
    ``method``: the pose refinement's method (None: graph, on estimated poses without poses.txt);
    ``accept_smeared_poses``: a build goes on although its estimated poses failed the smear check
    (recorded in its manifest); ``progress``: progress bars on stderr; ``allow_partial``: readers
    accept builds whose
    manifest is not complete; ``trusted_checkpoints``: files a reader may load weights from
    although no checkpoint names them (cdmodels' ``--sonata-checkpoint``).
    """

    root: str | None = None
    seq: str | None = None
    dataset: str = DEFAULT_DATASET
    out: str = DEFAULT_OUT
    workers: int = 1
    backend: str = "local"
    scheduler: str | None = None
    fmt: str = "parquet"
    frames: range | None = None
    name: str | None = None
    poses_file: str | None = None
    method: str | None = None
    accept_smeared_poses: bool = False
    progress: bool = True
    allow_partial: bool = False
    trusted_checkpoints: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if isinstance(self.frames, str):
            object.__setattr__(self, "frames", parse_frame_range(self.frames))
        for key in ("root", "out", "poses_file"):
            value = getattr(self, key)
            if isinstance(value, os.PathLike):
                object.__setattr__(self, key, os.fspath(value))
        object.__setattr__(
            self, "trusted_checkpoints", tuple(str(p) for p in self.trusted_checkpoints)
        )
        if self.fmt not in FORMATS:
            raise OptionError(f"--format {self.fmt!r}: choose one of {', '.join(FORMATS)}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise OptionError(f"--workers {self.workers}: must be >= 1")
        if self.backend not in BACKENDS:
            raise OptionError(f"--backend {self.backend!r}: choose one of {', '.join(BACKENDS)}")
        if self.scheduler is not None and self.backend != "dask":
            raise OptionError("--scheduler needs --backend dask")

    def replace(self, **changes: Any) -> RunOptions:
        """A copy with ``changes`` (validated again), e.g. the poses a v3 build refines first."""
        return replace(self, **changes)

    def backend_description(self) -> str:
        """What the manifests record as the backend: ``local``, ``dask`` or ``dask at ADDRESS``."""
        return self.backend if self.scheduler is None else f"dask at {self.scheduler}"
