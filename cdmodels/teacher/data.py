"""The teacher's data: each frame's partial scan paired with its gtrefine target, noised from a
scaffold.

For a frame f of sequence s:

- the *partial scan* is scan f of ``ROOT/sequences/s`` (SemanticKITTI layout, read by
  ``gtrefine.datasets.semantickitti.Sequence``) prepared by ``cdmodels.teacher.partial_scan`` (ego
  car and moving classes
  out, 3D sphere of ``[scan] max_range``), in its own LiDAR frame, metres;
- the *target* is frame f of ``DATA/<variant>/s`` (gtrefine output, v1, v2 or v3, read by
  ``gtrefine.io.shards.FrameStore``), in the same anchor LiDAR frame, voxel-deduplicated at
  ``[scaffold] voxel_size`` and cut to ``[scaffold] max_points`` (20,000) by a seeded choice:
  the target scaffold, the x0 of training and the reference of evaluation;
- a *view* per scaffold: the scaffold the noise is added to, x0 (what it should come back to), the
  noise eps, the timestep t (uniform over 0 .. T-1) and the loss (``eps`` or ``chamfer``).
  ``target``: scaffold = x0 = the target, eps-MSE. ``scan``: the scan scaffold (the partial scan
  alone, cropped to the ``[scaffold] crop_radius`` sphere) and, by ``[scaffold] scan_target``,
  either each point's nearest target point (``nearest``, eps-MSE) or the target in the evaluation
  volume with the Chamfer loss on the predicted x0 (``chamfer``, t uniform over 0 ..
  ``inference_t``; ``cdmodels.teacher.scaffolds``). Training draws its jitter per frame and
  epoch; validation and evaluation (``fixed_epoch``) build it with ``[scaffold] seed``, exactly
  as ``cdmodels complete`` does.

Every draw comes from ``frame_rng(seed, epoch, sequence, frame, stream)``, one stream for each thing
drawn, so an item does not depend on order, worker or rank, and the validation split (epoch pinned
to 0) sees the same targets, scaffolds, t and eps in every epoch and every run. Nothing is read
before an item is asked for, one frame at a time.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Subset

from cdmodels.data import (
    TRAIN_SEQUENCES,
    VAL_SEQUENCES,
    EpochSeededFrames,
    FrameIndex,
    check_splits,
    frame_rng,
    spread_frames,
)
from cdmodels.errors import ConfigError
from cdmodels.nn.subsample import seeded_cut
from cdmodels.nn.subsample import voxel_downsample as target_voxels
from cdmodels.teacher.encoders import subsample_scan
from cdmodels.teacher.frame_cache import FrameCache, settings_key
from cdmodels.teacher.model import TeacherConfig
from cdmodels.teacher.partial_scan import sequence_partial_scan
from cdmodels.teacher.scaffolds import (
    SCAFFOLDS,
    ScaffoldConfig,
    ScaffoldError,
    build_scaffold,
    evaluation_volume,
    in_evaluation_volume,
    scaffold_targets,
    scan_scaffold,
    target_scaffold,
)
from gtrefine.api import DatasetError, OutputError, Sequence

# One random stream for each thing drawn of a frame.
MIX_STREAM, TARGET_STREAM, SCAFFOLD_STREAM = 0, 1, 2
VIEW_STREAMS = {"target": 3, "scan": 4}


@dataclass(frozen=True)
class TeacherDataConfig:
    root: str = ""  # gtrefine output folder (holds <variant>/<seq>/); --data sets it
    kitti_root: str = ""  # SemanticKITTI root (holds sequences/<seq>/velodyne); --root sets it
    variant: str = (
        "v2"  # the ground truth trained on: v1, v2, v3 (a gtrefine build name); --gt sets it
    )
    train_sequences: tuple[str, ...] = TRAIN_SEQUENCES
    val_sequences: tuple[str, ...] = VAL_SEQUENCES
    # Share of training frames noised from their scan scaffold instead of their target scaffold
    # (the mixed-scaffold fine-tune; docs/teacher.md). 0: the paper's training.
    scaffold_mix: float = 0.0
    val_frames: int = 0  # validate on this many frames spread evenly over the split; 0: all of them
    seed: int = 0
    num_workers: int = 2  # DataLoader worker processes; 0 reads in the training process
    # Folder for the per-frame arrays that are the same every epoch
    # (cdmodels/teacher/frame_cache.py); "": none, every epoch reads and voxelizes its frames again.
    cache_dir: str = ""

    def __post_init__(self) -> None:
        if not 0.0 <= self.scaffold_mix <= 1.0:
            raise ConfigError(f"data.scaffold_mix = {self.scaffold_mix}: a share, in [0, 1]")
        if self.num_workers < 0 or self.val_frames < 0:
            raise ConfigError(
                f"data.num_workers = {self.num_workers}, data.val_frames = {self.val_frames}: must "
                "be >= 0"
            )
        check_splits(self.train_sequences, self.val_sequences)
        if not self.variant:
            raise ConfigError(
                "data.variant is empty: name the ground truth (v1, v2 or v3); --gt sets it"
            )


def stream_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(2**63))


def scan_view_target(
    scaffold: np.ndarray, reference: np.ndarray, config: ScaffoldConfig
) -> tuple[np.ndarray, str]:
    """(x0, loss) of a scan view by ``[scaffold] scan_target``: the reference in the evaluation
    volume and the Chamfer loss, or each scaffold point's nearest reference point and the eps-loss.
    """
    if config.scan_target == "nearest":
        return scaffold_targets(scaffold, reference), "eps"
    inside = in_evaluation_volume(reference, config)
    if len(inside) == 0:
        raise ScaffoldError(
            f"no target point lies inside the evaluation volume ({evaluation_volume(config)}): "
            "the Chamfer loss of a scan view needs one"
        )
    return inside, "chamfer"


def frame_views(
    scan: np.ndarray,
    target: np.ndarray,
    kinds: tuple[str, ...],
    config: TeacherConfig,
    rng: Any,
    user_scaffold: bool = False,
    prepared: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """The arrays of one frame: the encoder's scan, the target (reference) and one view per kind.

    ``scan`` (K, 3) is the prepared partial scan, ``target`` (N, 3) the built frame, ``rng(stream)``
    the frame's generator of a stream. ``user_scaffold``: the scan scaffold a user gets from
    ``cdmodels complete`` for this scan (``[scaffold] seed``), else one jittered per frame and
    epoch.
    Float32 numpy out; ``t`` an int. ``prepared`` (the frame cache's arrays) holds the target
    already voxelized and the encoder's scan, which are then not computed again.
    """
    sizes = dataclasses.replace(config.scaffold, seed=stream_seed(rng(TARGET_STREAM)))
    if prepared is None:
        reference = target_scaffold(target, sizes)
    else:
        cut = seeded_cut(prepared["target_voxels"], sizes.max_points, sizes.seed)
        reference = cut.astype(np.float32)
    views = {}
    for kind in kinds:
        if kind == "target":
            scaffold, x0 = reference, reference
        elif kind == "scan":
            if user_scaffold:
                scaffold = build_scaffold(
                    "scan", scan, None, config.scaffold
                )  # the reference plays no part
            else:
                scaffold = scan_scaffold(
                    scan,
                    dataclasses.replace(config.scaffold, seed=stream_seed(rng(SCAFFOLD_STREAM))),
                )
        else:
            raise ScaffoldError(f"scaffold {kind!r}: choose one of {', '.join(SCAFFOLDS)}")
        loss = "eps"
        if kind == "scan":
            x0, loss = scan_view_target(scaffold, reference, config.scaffold)
        draw = rng(VIEW_STREAMS[kind])
        # A Chamfer-trained scan view is noised as inference noises it: to at most inference_t.
        highest = (
            config.diffusion.inference_t + 1 if loss == "chamfer" else config.diffusion.timesteps
        )
        t = int(draw.integers(highest))
        noise = draw.standard_normal(scaffold.shape, dtype=np.float32)
        views[kind] = {"scaffold": scaffold, "x0": x0, "noise": noise, "t": t, "loss": loss}
    if prepared is None:
        encoder_scan = subsample_scan(scan, config.encoder)
    else:
        encoder_scan = np.array(prepared["encoder_scan"])
    return {"scan": encoder_scan, "target": reference, "views": views}


def _manifest_scans(folder: Path) -> int | None:
    path = folder / "manifest.json"
    if not path.is_file():
        return None
    try:
        return int(json.loads(path.read_text())["inputs"]["scans"])
    except (ValueError, KeyError, TypeError):
        raise OutputError(
            f"{path}: not a gtrefine manifest (no inputs.scans); rebuild the sequence with gtrefine"
        ) from None


def open_sequences(index: FrameIndex, kitti_root: str | Path) -> dict[str, Sequence]:
    """The SemanticKITTI sequences of the index's ground truth, checked to hold its frames'
    scans."""
    if not str(kitti_root):
        raise ConfigError(
            "no SemanticKITTI root: pass --root ROOT (holding sequences/<seq>/velodyne) or set "
            "data.kitti_root"
        )
    sequences = {}
    for name in index.sequences:
        sequence = Sequence(kitti_root, name, require_poses=False)
        folder = index.root / index.variant / name
        built_from = _manifest_scans(folder)
        if built_from is not None and built_from != len(sequence):
            raise DatasetError(
                f"{folder} was built from {built_from} scans (manifest.json), but "
                f"{sequence.path / 'velodyne'} "
                f"holds {len(sequence)}: the ground truth and the scans do not belong together. "
                "Pass the --root "
                "the ground truth was built from"
            )
        index.stores[name].check_inputs(
            sequence
        )  # the same scans too, where the build recorded their digest
        beyond = [frame for frame in index.stores[name].frames if frame >= len(sequence)]
        if beyond:
            raise DatasetError(
                f"{folder}: frames "
                f"{', '.join(map(str, beyond[:10]))}{' ...' if len(beyond) > 10 else ''} have no "
                "scan "
                f"in {sequence.path / 'velodyne'} ({len(sequence)} scans, 000000 .. "
                f"{len(sequence) - 1:06d}); "
                "pass the --root the ground truth was built from"
            )
        sequences[name] = sequence
    return sequences


class ScanTargetPairs(EpochSeededFrames):
    """Item i: ``{"sequence", "frame", "scan": (M, 3), "target": (N, 3), "views": {kind: view}}``,
    tensors in metres; a view is ``{"scaffold": (S, 3), "x0": (S or R, 3), "noise": (S, 3), "t":
    int, "loss": "eps" or "chamfer"}``.

    ``kinds`` None: one view a frame, ``scan`` with probability ``scaffold_mix``, else ``target``
    (training). A tuple: those views of every frame (validation, evaluation). ``fixed_epoch`` pins
    the draws.
    """

    def __init__(
        self,
        index: FrameIndex,
        kitti_root: str | Path,
        config: TeacherConfig,
        seed: int,
        scaffold_mix: float = 0.0,
        kinds: tuple[str, ...] | None = None,
        fixed_epoch: int | None = None,
        cache_dir: str | Path = "",
    ):
        for kind in kinds or ():
            if kind not in SCAFFOLDS:
                raise ScaffoldError(f"scaffold {kind!r}: choose one of {', '.join(SCAFFOLDS)}")
        super().__init__(index, seed, fixed_epoch)
        self.sequences = open_sequences(index, kitti_root)
        self.config = config
        self.scaffold_mix = scaffold_mix
        self.kinds = kinds
        key = settings_key(config.scan, config.encoder, config.scaffold.voxel_size)
        self.cache = FrameCache(cache_dir, key) if str(cache_dir) else None

    def _frame_arrays(self, i: int) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray] | None]:
        """(target, partial scan, the cache's arrays or None) of item i."""
        sequence, frame = self.index.items[i]
        if self.cache is None:
            scan = sequence_partial_scan(self.sequences[sequence], frame, self.config.scan)
            return self.index.read(i), scan, None

        def compute() -> dict[str, np.ndarray]:
            target = self.index.read(i)
            scan = sequence_partial_scan(self.sequences[sequence], frame, self.config.scan)
            # float32 once the cells are found: the cut only picks rows, as casting after it
            voxel = self.config.scaffold.voxel_size
            voxels = (
                target_voxels(target[:, :3], voxel).astype(np.float32) if len(target) else target
            )
            encoder_scan = subsample_scan(scan, self.config.encoder) if len(scan) else scan
            return {"target_voxels": voxels, "partial_scan": scan, "encoder_scan": encoder_scan}

        sources = [
            self.index.stores[sequence].path_of(frame),
            self.sequences[sequence].scan_paths[frame],
        ]
        arrays = self.cache.arrays(sequence, frame, sources, compute)
        return arrays["target_voxels"], np.asarray(arrays["partial_scan"]), arrays

    def __getitem__(self, i: int) -> dict[str, Any]:
        sequence, frame = self.index.items[i]

        def rng(stream: int) -> np.random.Generator:
            return frame_rng(self.seed, self.epoch, sequence, frame, stream)

        target, scan, prepared = self._frame_arrays(i)
        if len(target) == 0:
            raise DatasetError(
                f"{self.index.describe(i)}: the frame has no points; rebuild it with gtrefine"
            )
        where = f"{self.sequences[sequence].scan_paths[frame]} with {self.index.describe(i)}"
        if len(scan) == 0:
            raise DatasetError(
                f"{where}: no scan point is left within {self.config.scan.min_range} .. "
                f"{self.config.scan.max_range} m of the sensor"
            )
        kinds = self.kinds
        if kinds is None:
            kinds = (
                ("scan",)
                if self.scaffold_mix > 0 and rng(MIX_STREAM).random() < self.scaffold_mix
                else ("target",)
            )
        try:
            arrays = frame_views(
                scan,
                target,
                kinds,
                self.config,
                rng,
                user_scaffold=self.fixed_epoch is not None,
                prepared=prepared,
            )
        except ScaffoldError as error:
            raise ValueError(f"{where}: {error}") from None
        views = {
            kind: {
                key: torch.from_numpy(value) if isinstance(value, np.ndarray) else value
                for key, value in view.items()
            }
            for kind, view in arrays["views"].items()
        }
        return {
            "sequence": sequence,
            "frame": frame,
            "scan": torch.from_numpy(arrays["scan"]),
            "target": torch.from_numpy(arrays["target"]),
            "views": views,
        }


def collate_pairs(items: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """A batch as lists, one entry a frame: clouds differ in size, so nothing is stacked."""
    return {key: [item[key] for item in items] for key in items[0]}


def pair_splits(
    data: TeacherDataConfig, config: TeacherConfig, allow_partial: bool = False
) -> tuple[ScanTargetPairs, Dataset | None]:
    """The train split (drawn anew each epoch, scaffolds mixed by ``scaffold_mix``) and the
    validation
    split (epoch 0 every time; the target view, and the scan view too when the training mixes;
    ``val_frames`` of its frames when set)."""
    train = ScanTargetPairs(
        FrameIndex(data.root, data.variant, data.train_sequences, "train", allow_partial),
        data.kitti_root,
        config,
        data.seed,
        data.scaffold_mix,
        cache_dir=data.cache_dir,
    )
    if not data.val_sequences:
        return train, None
    kinds = ("target", "scan") if data.scaffold_mix > 0 else ("target",)
    val = ScanTargetPairs(
        FrameIndex(data.root, data.variant, data.val_sequences, "val", allow_partial),
        data.kitti_root,
        config,
        data.seed,
        kinds=kinds,
        fixed_epoch=0,
        cache_dir=data.cache_dir,
    )
    if data.val_frames:
        return train, Subset(val, spread_frames(data.val_frames, len(val)).tolist())
    return train, val
