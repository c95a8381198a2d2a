from __future__ import annotations

import numpy as np
import pytest
import torch

from cdmodels.config import load_tables
from cdmodels.data import (
    DataConfig,
    FrameIndex,
    PointCloudDataset,
    collate_frames,
    sample_points,
    split_datasets,
)
from cdmodels.errors import ConfigError
from cdmodels.teacher.data import TeacherDataConfig
from cdmodels.vae.train import SCHEMA as VAE_SCHEMA
from gtrefine.io.shards import shard_name, write_npz_frame, write_shard


def frame_points(seq: str, frame: int, n: int = 300) -> np.ndarray:
    rng = np.random.default_rng([int(seq), frame])
    return rng.normal(size=(n, 3)).astype(np.float32) * 10


@pytest.fixture
def data_root(tmp_path):
    for seq, frames in (("00", range(0, 5)), ("01", range(10, 13)), ("08", range(0, 4))):
        write_shard(
            tmp_path / "v2" / seq / shard_name(frames[0], frames[-1] + 1),
            [(f, frame_points(seq, f)) for f in frames],
        )
    for f in range(3):  # an NPZ-format sequence
        write_npz_frame(tmp_path / "v2" / "02", f, frame_points("02", f, n=50))
    return tmp_path


def test_splits_hold_their_sequences_frames(data_root):
    config = DataConfig(
        root=str(data_root),
        train_sequences=("00", "01", "02"),
        val_sequences=("08",),
        num_points=64,
    )
    train, val = split_datasets(config)
    assert train.index.items == [("00", f) for f in range(5)] + [
        ("01", f) for f in range(10, 13)
    ] + [("02", f) for f in range(3)]
    assert val.index.items == [("08", f) for f in range(4)]
    item = train[5]
    assert item["sequence"] == "01" and item["frame"] == 10 and item["points"].shape == (64, 3)
    original = {tuple(p) for p in frame_points("01", 10)}
    assert all(tuple(p) in original for p in item["points"].numpy())


def test_a_missing_split_folder_is_named(data_root):
    with pytest.raises(
        FileNotFoundError,
        match=r"val split needs sequence folder\(s\) 05.*present: 00, 01, 02, "
        r"08.*data\.val_sequences",
    ):
        split_datasets(
            DataConfig(root=str(data_root), train_sequences=("00",), val_sequences=("05",))
        )
    with pytest.raises(FileNotFoundError, match=r"train split needs"):
        split_datasets(DataConfig(root=str(data_root / "elsewhere"), train_sequences=("00",)))


def test_sampling_depends_on_epoch_and_frame_only(data_root):
    index = FrameIndex(data_root, "v2", ("00", "08"))
    a, b = PointCloudDataset(index, 100, seed=3), PointCloudDataset(index, 100, seed=3)
    forward = [a[i]["points"] for i in range(len(index))]
    backward = [b[i]["points"] for i in reversed(range(len(index)))][::-1]
    assert all(torch.equal(x, y) for x, y in zip(forward, backward))
    a.set_epoch(1)
    assert not torch.equal(a[0]["points"], forward[0])
    a.set_epoch(0)
    assert torch.equal(a[0]["points"], forward[0])
    assert not torch.equal(PointCloudDataset(index, 100, seed=4)[0]["points"], forward[0])
    fixed = PointCloudDataset(index, 100, seed=3, fixed_epoch=0)
    fixed.set_epoch(7)
    assert torch.equal(fixed[0]["points"], forward[0])


def test_sample_points_keeps_every_point_of_a_small_frame():
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    sampled = sample_points(points, 25, np.random.default_rng(0))
    assert sampled.shape == (25, 3) and {tuple(p) for p in sampled} == {tuple(p) for p in points}
    fewer = sample_points(points, 6, np.random.default_rng(0))
    assert len({tuple(p) for p in fewer}) == 6


def test_collate_stacks_points_and_lists_the_rest(data_root):
    dataset = PointCloudDataset(FrameIndex(data_root, "v2", ("02",)), 80, seed=0)
    batch = collate_frames([dataset[0], dataset[2]])
    assert batch["points"].shape == (2, 80, 3) and batch["points"].dtype == torch.float32
    assert batch["frame"] == [0, 2] and batch["sequence"] == ["02", "02"]


@pytest.mark.parametrize("make", [DataConfig, TeacherDataConfig])
def test_a_held_out_split_that_overlaps_the_training_split_is_refused(make):
    with pytest.raises(ConfigError, match=r"val_sequences shares 01, 03 with data.train_sequences"):
        make(train_sequences=("00", "01", "03"), val_sequences=("03", "01"))
    with pytest.raises(ConfigError, match=r"train_sequences names 00 more than once"):
        make(train_sequences=("00", "00"), val_sequences=("01",))
    with pytest.raises(ConfigError, match=r"val_sequences names 02 more than once"):
        make(train_sequences=("00",), val_sequences=("02", "02"))
    assert make(train_sequences=("00", "01"), val_sequences=("02",)).val_sequences == ("02",)
    assert make(train_sequences=("00",), val_sequences=()).val_sequences == ()


def test_an_overlapping_split_in_a_config_file_names_the_file(tmp_path):
    path = tmp_path / "overlap.toml"
    path.write_text('[data]\ntrain_sequences = ["00", "01"]\nval_sequences = ["01"]\n')
    with pytest.raises(ConfigError, match=r"overlap\.toml.*shares 01"):
        load_tables(VAE_SCHEMA, path)


def test_reference_view_reads_the_frustum_setting_of_the_build(tmp_path):
    import json

    from cdmodels.data import reference_view

    for use_frustum, words in ((False, "360 degrees"), (True, "camera frustum only")):
        folder = tmp_path / str(use_frustum)
        folder.mkdir()
        manifest = {"config": {"scan": {"use_frustum": use_frustum}}}
        (folder / "manifest.json").write_text(json.dumps(manifest))
        assert reference_view(folder).startswith(words)
    assert reference_view(tmp_path / "absent").startswith("unknown")


def test_rotate_about_z_by_hand():
    from cdmodels.data import rotate_about_z

    points = np.array([[1.0, 0.0, 2.0], [0.0, 3.0, -1.0]], dtype=np.float32)
    turned = rotate_about_z(points, np.pi / 2)
    assert np.allclose(turned, [[0.0, 1.0, 2.0], [-3.0, 0.0, -1.0]], atol=1e-6)


def test_rotated_training_frames_turn_about_the_sensor_and_validation_stays(data_root):
    """The same sampled points, each frame turned by one angle about z: heights and distances
    from the z axis are kept, the points are not; validation frames are never turned."""
    config = DataConfig(
        root=str(data_root), train_sequences=("00",), val_sequences=("08",), num_points=64
    )
    plain_train, plain_val = split_datasets(config)
    turned_train, turned_val = split_datasets(DataConfig(**{**config.__dict__, "rotate": True}))
    for i in range(len(plain_train)):
        plain, turned = plain_train[i]["points"].numpy(), turned_train[i]["points"].numpy()
        assert not np.allclose(plain, turned)
        assert np.allclose(plain[:, 2], turned[:, 2])
        # One angle for the whole frame: the 2x2 map from plain to turned xy is a rotation.
        fit, *_ = np.linalg.lstsq(plain[:, :2], turned[:, :2], rcond=None)
        assert np.allclose(fit.T @ fit, np.eye(2), atol=1e-4) and np.linalg.det(fit) > 0
        assert np.allclose(plain[:, :2] @ fit, turned[:, :2], atol=1e-3)
    for i in range(len(plain_val)):
        assert torch.equal(plain_val[i]["points"], turned_val[i]["points"])
