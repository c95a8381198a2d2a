from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from cdmodels.data import FrameIndex
from cdmodels.errors import ConfigError
from cdmodels.teacher.data import ScanTargetPairs, collate_pairs, scan_view_target
from cdmodels.teacher.encoders import subsample_scan
from cdmodels.teacher.model import TeacherConfig
from cdmodels.teacher.partial_scan import sequence_partial_scan
from cdmodels.teacher.scaffolds import ScaffoldConfig, ScaffoldError
from cdmodels.teacher.train import load_teacher_config
from gtrefine.datasets.semantickitti import DatasetError, Sequence
from gtrefine.io.shards import FrameStore, shard_name, write_shard


@pytest.fixture(scope="module")
def config(teacher_data) -> TeacherConfig:
    return load_teacher_config(teacher_data / "tiny.toml")


def pairs(teacher_data, config, variant="v2", sequence="00", **options) -> ScanTargetPairs:
    index = FrameIndex(teacher_data / "gt", variant, (sequence,))
    return ScanTargetPairs(index, teacher_data / "kitti", config, seed=0, **options)


def nearest(points: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points[:, None].astype(np.float64) - cloud[None], axis=-1).min(axis=1)


def test_items_pair_each_frames_own_scan_with_its_target(teacher_data, config):
    dataset = pairs(teacher_data, config)
    assert len(dataset) == 4 and dataset.index.items == [("00", f) for f in range(4)]
    item = dataset[2]
    assert item["sequence"] == "00" and item["frame"] == 2
    sequence = Sequence(teacher_data / "kitti", "00", require_poses=False)
    expected_scan = subsample_scan(sequence_partial_scan(sequence, 2, config.scan), config.encoder)
    np.testing.assert_array_equal(item["scan"].numpy(), expected_scan)
    target = item["target"].numpy()
    assert len(target) == config.scaffold.max_points
    store = FrameStore(teacher_data / "gt" / "v2" / "00")
    assert nearest(target, store.read(2)).max() < 0.05 * np.sqrt(
        3
    )  # voxel centroids of frame 2's target
    assert np.median(nearest(target, store.read(1))) > 0.1  # and not of another frame's
    ((kind, view),) = item["views"].items()
    assert kind == "target"
    torch.testing.assert_close(view["scaffold"], item["target"])
    torch.testing.assert_close(view["x0"], item["target"])
    assert view["noise"].shape == view["scaffold"].shape and 0 <= view["t"] < 1000


def test_draws_follow_seed_epoch_and_frame_only(teacher_data, config):
    dataset = pairs(teacher_data, config)
    first, again = dataset[1], pairs(teacher_data, config)[1]
    torch.testing.assert_close(first["views"]["target"]["noise"], again["views"]["target"]["noise"])
    dataset.set_epoch(1)
    other = dataset[1]
    assert other["views"]["target"]["t"] != first["views"]["target"]["t"] or not torch.equal(
        other["views"]["target"]["noise"], first["views"]["target"]["noise"]
    )
    assert not torch.equal(other["target"], first["target"])  # another 600-point cut of the frame
    validation = pairs(teacher_data, config, kinds=("target",), fixed_epoch=0)
    validation.set_epoch(5)
    torch.testing.assert_close(
        validation[1]["views"]["target"]["noise"], first["views"]["target"]["noise"]
    )
    # a second view does not move the first one's draws
    both = pairs(teacher_data, config, kinds=("target", "scan"), fixed_epoch=0)[1]
    torch.testing.assert_close(both["views"]["target"]["noise"], first["views"]["target"]["noise"])
    assert both["views"]["target"]["t"] == first["views"]["target"]["t"]


def test_scan_views_come_from_the_scan_alone_and_back_to_their_nearest_target_point(
    teacher_data, config
):
    config = dataclasses.replace(
        config, scaffold=dataclasses.replace(config.scaffold, scan_target="nearest")
    )
    item = pairs(teacher_data, config, scaffold_mix=1.0)[0]
    ((kind, view),) = item["views"].items()
    assert kind == "scan"
    scaffold, x0, target = view["scaffold"].numpy(), view["x0"].numpy(), item["target"].numpy()
    assert (np.linalg.norm(scaffold, axis=1) <= config.scaffold.crop_radius).all()
    # Another reference for the same scan (v1 instead of v2) gives the same scaffold, other x0.
    other = pairs(teacher_data, config, variant="v1", scaffold_mix=1.0)[0]["views"]["scan"]
    np.testing.assert_array_equal(other["scaffold"].numpy(), scaffold)
    assert not np.array_equal(other["x0"].numpy(), x0)
    fixed = [
        pairs(teacher_data, config, variant=v, kinds=("scan",), fixed_epoch=0)[0]["views"]["scan"][
            "scaffold"
        ]
        for v in ("v1", "v2")
    ]  # validation / evaluation
    np.testing.assert_array_equal(fixed[0].numpy(), fixed[1].numpy())
    brute = target[np.linalg.norm(scaffold[:, None] - target[None], axis=-1).argmin(axis=1)]
    np.testing.assert_array_equal(x0, brute)
    scan = sequence_partial_scan(
        Sequence(teacher_data / "kitti", "00", require_poses=False), 0, config.scan
    )
    assert (
        nearest(scaffold, scan).max() < 6 * config.scaffold.scan_jitter
    )  # jittered copies of scan points
    mixed = pairs(teacher_data, config, scaffold_mix=0.5)
    kinds = []
    for epoch in range(4):
        mixed.set_epoch(epoch)
        kinds += [next(iter(mixed[i]["views"])) for i in range(len(mixed))]
    assert {"scan", "target"} == set(kinds)
    batch = collate_pairs([mixed[0], mixed[1]])
    assert batch["frame"] == [0, 1] and len(batch["scan"]) == 2 and len(batch["views"]) == 2


def test_chamfer_scan_views_aim_at_the_target_in_the_evaluation_volume(teacher_data, config):
    assert config.scaffold.scan_target == "chamfer"  # the default
    config = dataclasses.replace(
        config, scaffold=dataclasses.replace(config.scaffold, crop_radius=6.0)
    )
    dataset = pairs(teacher_data, config, scaffold_mix=1.0)
    drawn = []
    for epoch in range(6):
        dataset.set_epoch(epoch)
        for i in range(len(dataset)):
            item = dataset[i]
            view = item["views"]["scan"]
            assert view["loss"] == "chamfer"
            target = item["target"].numpy()
            inside = target[np.sqrt((target.astype(np.float64) ** 2).sum(axis=1)) <= 6.0]
            assert 0 < len(inside) < len(target)  # the crop bites on this street
            np.testing.assert_array_equal(view["x0"].numpy(), inside)
            drawn.append(view["t"])
    # noised as inference noises it: never above inference_t, and spread below it
    assert max(drawn) <= config.diffusion.inference_t and len(set(drawn)) > 10
    target_view = pairs(teacher_data, config)[0]["views"]["target"]
    assert target_view["loss"] == "eps"


def test_pairing_errors_say_what_is_wrong(teacher_data, config, tmp_path):
    with pytest.raises(ConfigError, match="no SemanticKITTI root: pass --root"):
        ScanTargetPairs(FrameIndex(teacher_data / "gt", "v2", ("00",)), "", config, seed=0)
    with pytest.raises(DatasetError, match=r"sequences/00/velodyne: sequence folder not found"):
        ScanTargetPairs(
            FrameIndex(teacher_data / "gt", "v2", ("00",)), tmp_path / "nothing", config, seed=0
        )
    with pytest.raises(
        FileNotFoundError, match=r"split needs sequence folder\(s\) 00.*present: none"
    ):
        FrameIndex(teacher_data / "gt", "v3", ("00",))
    gt = tmp_path / "gt"
    store = FrameStore(teacher_data / "gt" / "v2" / "00")
    write_shard(gt / "v2" / "00" / shard_name(0, 6), [(f, store.read(f % 4)) for f in range(6)])
    with pytest.raises(
        DatasetError, match=r"frames 4, 5 have no scan in .*velodyne \(4 scans, 000000 .. 000003\)"
    ):
        ScanTargetPairs(FrameIndex(gt, "v2", ("00",)), teacher_data / "kitti", config, seed=0)
    shutil.rmtree(gt / "v2" / "00")
    write_shard(gt / "v2" / "00" / shard_name(0, 4), [(f, store.read(f)) for f in range(4)])
    (gt / "v2" / "00" / "manifest.json").write_text(json.dumps({"inputs": {"scans": 40}}))
    with pytest.raises(
        DatasetError, match=r"was built from 40 scans \(manifest.json\), but .* holds 4"
    ):
        ScanTargetPairs(FrameIndex(gt, "v2", ("00",)), teacher_data / "kitti", config, seed=0)
    with pytest.raises(ValueError, match="choose one of target, scan"):
        pairs(teacher_data, config, kinds=("mixed",))


def test_a_chamfer_scan_view_needs_a_target_inside_the_evaluation_volume():
    sizes = ScaffoldConfig(crop_radius=5.0)
    scaffold = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=np.float32)
    far = np.array([[6.0, 0.0, 0.0], [0.0, 0.0, -5.5]], dtype=np.float32)  # both beyond 5 m
    with pytest.raises(ScaffoldError, match="inside the evaluation volume"):
        scan_view_target(scaffold, far, sizes)
    near = np.concatenate([far, [[3.0, 4.0, 0.0]]]).astype(np.float32)  # exactly 5 m: inside
    x0, loss = scan_view_target(scaffold, near, sizes)
    assert loss == "chamfer"
    np.testing.assert_array_equal(x0, [[3.0, 4.0, 0.0]])
    x0, loss = scan_view_target(scaffold, near, dataclasses.replace(sizes, scan_target="nearest"))
    assert loss == "eps"
    np.testing.assert_array_equal(x0, [[3.0, 4.0, 0.0], [3.0, 4.0, 0.0]])
