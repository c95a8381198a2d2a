"""Dataset readers, one module a dataset, chosen by name (``--dataset``): ``semantickitti`` (the
default) and ``folder`` (a user's own recording). A reader is a class with the ``LidarSequence``
protocol (``base.py``); a new dataset is one module and one line in ``DATASETS``."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from gtrefine.datasets.base import LidarSequence
from gtrefine.datasets.folder import FolderSequence
from gtrefine.datasets.semantickitti import Sequence as SemanticKittiSequence
from gtrefine.datasets.semantickitti import normalize_sequence
from gtrefine.errors import DatasetError
from gtrefine.io.names import plain_name

DATASETS: dict[str, type] = {"semantickitti": SemanticKittiSequence, "folder": FolderSequence}
DEFAULT_DATASET = "semantickitti"


def open_sequence(
    root: str | os.PathLike,
    seq: str,
    poses_file: str | os.PathLike | None = None,
    *,
    dataset: str = DEFAULT_DATASET,
    require_poses: bool = True,
) -> LidarSequence:
    """Sequence ``seq`` of the dataset at ``root``; ``poses_file`` replaces its own poses."""
    if dataset not in DATASETS:
        raise DatasetError(f"--dataset {dataset!r}: choose one of {', '.join(DATASETS)}")
    return DATASETS[dataset](root, seq, poses_file, require_poses=require_poses)


@dataclass(frozen=True)
class SequenceSource:
    """Where a sequence is, as plain values: what a worker process is handed to open it itself."""

    root: str
    seq: str
    poses_file: str | None = None
    dataset: str = DEFAULT_DATASET
    require_poses: bool = True

    def open(self) -> LidarSequence:
        return open_sequence(
            self.root,
            self.seq,
            self.poses_file,
            dataset=self.dataset,
            require_poses=self.require_poses,
        )


def sequence_name(seq: str | int, dataset: str | None = None) -> str:
    """The folder name of a sequence, never a path: SemanticKITTI's two digits (``8`` -> ``08``);
    for
    the folder dataset the name as given; for a build's output (``dataset`` None) two digits for a
    number, else the name. Separators, ``.`` and ``..`` are refused, so a ``--seq`` value never
    leads out of a folder."""
    text = str(seq).strip()
    if dataset == DEFAULT_DATASET or (dataset is None and text.isdigit()):
        return normalize_sequence(text)
    if not text or text in (".", "..") or "/" in text or "\\" in text or text != Path(text).name:
        raise DatasetError(
            f"--seq {seq!r}: a sequence is a plain folder name (no '/', not '.' or '..')"
        )
    return plain_name(
        text, "--seq", DatasetError
    )  # it names output folders: checked before any work
