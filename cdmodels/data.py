"""Training data from gtrefine output: ``DATA/<variant>/<seq>/`` folders read through
``FrameStore``.

``FrameIndex`` lists the (sequence, frame) items of a split without reading any points; a dataset
reads one frame (one Parquet row group or NPZ file) per item, so no sequence is ever held in
memory. Points are sampled per frame with a generator seeded by (seed, epoch, sequence, frame):
the same epoch gives the same points in any order, on any worker or rank. Datasets with a
``set_epoch(epoch)`` method are told the epoch by the training loop.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from cdmodels.errors import ConfigError, DatasetError, MissingSequences
from gtrefine.api import FrameStore, plain_name

TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
VAL_SEQUENCES = ("08",)


@dataclass(frozen=True)
class DataConfig:
    root: str = ""  # gtrefine output folder (holds <variant>/<seq>/); --data sets it
    variant: str = "v2"
    train_sequences: tuple[str, ...] = TRAIN_SEQUENCES
    val_sequences: tuple[str, ...] = VAL_SEQUENCES
    num_points: int = (
        20000  # points sampled per frame (with replacement only when a frame has fewer)
    )
    seed: int = 0
    num_workers: int = 2  # DataLoader worker processes; 0 reads in the training process
    # Training frames turned by a random angle about the sensor's vertical axis (a street seen
    # heading any way); validation frames are never turned.
    rotate: bool = False

    def __post_init__(self) -> None:
        if self.num_points < 1:
            raise ConfigError(f"data.num_points = {self.num_points}: must be >= 1")
        if self.num_workers < 0:
            raise ConfigError(f"data.num_workers = {self.num_workers}: must be >= 0")
        check_splits(self.train_sequences, self.val_sequences)


def check_splits(train: tuple[str, ...], val: tuple[str, ...]) -> None:
    """Refuses an empty or repeated training split and a validation split that shares a sequence
    with it: a model is judged on streets it has not seen."""
    if not train:
        raise ConfigError("data.train_sequences is empty: name at least one sequence folder")
    for name, split in (("train_sequences", train), ("val_sequences", val)):
        repeated = sorted({seq for seq in split if split.count(seq) > 1})
        if repeated:
            raise ConfigError(
                f"data.{name} names {', '.join(repeated)} more than once: name each sequence once"
            )
    shared = sorted(set(train) & set(val))
    if shared:
        raise ConfigError(
            f"data.val_sequences shares {', '.join(shared)} with data.train_sequences: the "
            "held-out split must hold sequences the model is not trained on (gtrefine "
            "synth-corpus builds separate training and validation streets)"
        )


class FrameIndex:
    """The frames of some sequences of one variant, in (sequence, frame) order; reads one frame on
    demand."""

    def __init__(
        self,
        root: str | Path,
        variant: str,
        sequences: tuple[str, ...],
        split: str = "data",
        allow_partial: bool = False,
    ):
        if not str(root):
            raise ConfigError(
                "no data folder: pass --data OUT (the gtrefine output folder) or set data.root"
            )
        self.root = Path(root)
        # Folder names from a config or a checkpoint: plain names only, never paths.
        self.variant = plain_name(variant, "data.variant", ConfigError)
        self.sequences = tuple(
            plain_name(seq, f"data.{split}_sequences", ConfigError) for seq in sequences
        )
        twice = sorted({seq for seq in self.sequences if self.sequences.count(seq) > 1})
        if twice:  # every frame of it would be read twice an epoch, silently weighting it double
            raise ConfigError(
                f"data.{split}_sequences lists {', '.join(twice)} more than once; name each "
                "sequence once"
            )
        missing = [seq for seq in self.sequences if not (self.root / variant / seq).is_dir()]
        if missing:
            present = sorted(p.name for p in (self.root / variant).glob("*") if p.is_dir())
            raise MissingSequences(
                f"{self.root / variant}: the {split} split needs sequence folder(s) "
                f"{', '.join(missing)}, "
                f"which are not there (present: {', '.join(present) or 'none'}). Build them with "
                "gtrefine, "
                f"or choose other sequences with data.{split}_sequences in the config."
            )
        self.stores = {
            seq: FrameStore(self.root / variant / seq, allow_partial) for seq in self.sequences
        }
        empty = [seq for seq, store in self.stores.items() if len(store) == 0]
        if empty:
            raise MissingSequences(
                f"{self.root / variant}: sequence folder(s) {', '.join(empty)} hold no frames "
                "(expected frames_*.parquet or NNNNNN.npz files from gtrefine)"
            )
        self.items = [(seq, frame) for seq in self.sequences for frame in self.stores[seq].frames]

    def __len__(self) -> int:
        return len(self.items)

    def read(self, index: int) -> np.ndarray:
        sequence, frame = self.items[index]
        return self.stores[sequence].read(frame)

    def describe(self, index: int) -> str:
        sequence, frame = self.items[index]
        return f"{self.root / self.variant / sequence} frame {frame}"


def reference_view(folder: str | Path) -> str:
    """What a built ground-truth folder covers, from its manifest: 360 degrees, or the camera
    frustum only (then a 360-degree scan and its reference do not share a volume)."""
    path = Path(folder) / "manifest.json"
    try:
        scan = json.loads(path.read_text())["config"]["scan"]
    except (OSError, ValueError, KeyError, TypeError):
        return "unknown (no gtrefine manifest with a [scan] config)"
    if scan.get("use_frustum", True):
        return (
            "camera frustum only (built with [scan] use_frustum = true): the 360-degree scan "
            "sees more than the reference holds"
        )
    return "360 degrees (built with [scan] use_frustum = false, as LiDiff's maps are)"


def frame_rng(
    seed: int, epoch: int, sequence: str, frame: int, *streams: int
) -> np.random.Generator:
    """The generator of one frame in one epoch: independent of order, worker and rank.

    ``streams`` name independent draws of the same frame (one for each thing drawn), so that one
    draw does not shift when another is added or left out."""
    return np.random.default_rng([seed, epoch, zlib.crc32(sequence.encode()), frame, *streams])


def spread_frames(count: int, available: int) -> np.ndarray:
    """``count`` item indices spread evenly over ``available`` items (all of them when there are
    fewer)."""
    if count >= available:
        return np.arange(available)
    return np.unique(np.linspace(0, available - 1, count).round().astype(int))


def rotate_about_z(points: np.ndarray, angle: float) -> np.ndarray:
    """(N, 3) points turned by ``angle`` radians about the z axis through the origin (the sensor),
    counter-clockwise seen from above."""
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=points.dtype)
    return points @ rotation.T


def sample_points(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` points of (N, 3): without replacement when N >= count, else all N plus random
    repeats."""
    n = len(points)
    if n >= count:
        chosen = rng.choice(n, size=count, replace=False)
    else:
        chosen = np.concatenate([rng.permutation(n), rng.integers(0, n, size=count - n)])
    return points[chosen]


class EpochSeededFrames(Dataset):
    """Frames of a ``FrameIndex`` whose random draws follow (seed, epoch, sequence, frame).

    The training loop calls ``set_epoch`` before each epoch; ``fixed_epoch`` pins the draws
    (validation sees the same points every epoch).
    """

    def __init__(self, index: FrameIndex, seed: int, fixed_epoch: int | None = None):
        self.index = index
        self.seed = seed
        self.fixed_epoch = fixed_epoch
        self.epoch = 0 if fixed_epoch is None else fixed_epoch

    def set_epoch(self, epoch: int) -> None:
        if self.fixed_epoch is None:
            self.epoch = epoch

    def __len__(self) -> int:
        return len(self.index)


class PointCloudDataset(EpochSeededFrames):
    """Item i: ``{"points": (num_points, 3) float32 tensor in metres, "sequence": str, "frame":
    int}``; with ``rotate``, turned about the sensor's z axis by an angle drawn for (seed, epoch,
    sequence, frame)."""

    def __init__(
        self,
        index: FrameIndex,
        num_points: int,
        seed: int,
        fixed_epoch: int | None = None,
        rotate: bool = False,
    ):
        super().__init__(index, seed, fixed_epoch)
        self.num_points = num_points
        self.rotate = rotate

    def __getitem__(self, i: int) -> dict[str, Any]:
        sequence, frame = self.index.items[i]
        points = self.index.read(i)
        if len(points) == 0:
            raise DatasetError(
                f"{self.index.describe(i)}: the frame has no points; rebuild it with gtrefine"
            )
        rng = frame_rng(self.seed, self.epoch, sequence, frame)
        sampled = sample_points(points, self.num_points, rng)
        if self.rotate:
            angle = frame_rng(self.seed, self.epoch, sequence, frame, 1).uniform(0.0, 2 * np.pi)
            sampled = rotate_about_z(sampled, angle)
        return {
            "points": torch.from_numpy(np.ascontiguousarray(sampled, dtype=np.float32)),
            "sequence": sequence,
            "frame": frame,
        }


def collate_frames(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stacks tensors of equal shape into a batch (B, ...); other values become lists."""
    batch: dict[str, Any] = {}
    for key in items[0]:
        values = [item[key] for item in items]
        batch[key] = torch.stack(values) if isinstance(values[0], torch.Tensor) else values
    return batch


def split_datasets(
    config: DataConfig, allow_partial: bool = False
) -> tuple[PointCloudDataset, PointCloudDataset | None]:
    """The train split (sampled anew each epoch) and the validation split (fixed points), if it
    names sequences;
    ``allow_partial`` reads builds whose manifest is not complete (``--allow-partial``)."""
    train = PointCloudDataset(
        FrameIndex(config.root, config.variant, config.train_sequences, "train", allow_partial),
        config.num_points,
        config.seed,
        rotate=config.rotate,
    )
    val = None
    if config.val_sequences:
        val = PointCloudDataset(
            FrameIndex(config.root, config.variant, config.val_sequences, "val", allow_partial),
            config.num_points,
            config.seed,
            fixed_epoch=0,
        )
    return train, val
