from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import torch

from cdmodels.errors import EncoderError
from cdmodels.teacher.encoders import (
    BuiltinEncoder,
    EncoderConfig,
    SonataEncoder,
    build_encoder,
    subsample_scan,
)

SMALL = EncoderConfig(
    channels=(16, 32, 32),
    depths=(2, 1, 1),
    heads=(2, 2, 4),
    decoder_depths=(1, 1),
    strides=(2, 4),
    patch_size=48,
    neighbours=8,
)


def _scan(count: int, seed: int = 0) -> torch.Tensor:
    """Points on a ground plane and a wall, like a LiDAR scan, voxel-deduplicated at 0.05 m."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-8, 8, (count, 2)), rng.normal(-1.7, 0.02, count)]
    wall = np.c_[
        rng.uniform(-8, 8, count // 3),
        rng.normal(5, 0.02, count // 3),
        rng.uniform(-1.7, 1.0, count // 3),
    ]
    return torch.from_numpy(subsample_scan(np.r_[ground, wall], EncoderConfig(max_points=count)))


@pytest.fixture(scope="module")
def encoder() -> BuiltinEncoder:
    torch.manual_seed(0)
    return BuiltinEncoder(SMALL).eval()


def test_output_is_256_features_a_point(encoder: BuiltinEncoder) -> None:
    points = _scan(700)
    features = encoder(points)
    assert features.shape == (len(points), 256)
    assert torch.isfinite(features).all()


@pytest.mark.parametrize("cell", [0.05, 0.3])
def test_features_follow_a_permutation_of_the_points(cell: float) -> None:
    # With 0.3 m cells many points share a cell and a curve key: only the coordinate tie-break
    # keeps their order (and so the patches) independent of the input order.
    torch.manual_seed(0)
    encoder = BuiltinEncoder(EncoderConfig(**{**SMALL.__dict__, "voxel_size": cell})).eval()
    points = _scan(1500)
    assert len(points) > 10 * SMALL.patch_size  # many patches: their partition is what could break
    permutation = torch.randperm(len(points), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        features = encoder(points)
        permuted = encoder(points[permutation])
    torch.testing.assert_close(permuted, features[permutation], rtol=1e-4, atol=1e-5)


def test_features_depend_on_the_other_points(encoder: BuiltinEncoder) -> None:
    points = _scan(600)
    with torch.no_grad():
        features = encoder(points)
        moved = points.clone()
        moved[0] += torch.tensor([0.0, 0.0, 0.5])
        changed = encoder(moved)
    untouched = (changed[1:] - features[1:]).abs().amax(dim=1)
    assert (untouched > 1e-4).sum() > 10  # neighbours of the moved point see it


def test_subsample_scan_is_a_deterministic_voxel_subsample() -> None:
    rng = np.random.default_rng(2)
    scan = np.c_[rng.uniform(-20, 20, (60000, 3)), rng.uniform(0, 1, 60000)].astype(np.float32)
    config = EncoderConfig()
    prepared = subsample_scan(scan, config)
    assert prepared.shape == (20000, 3) and prepared.dtype == np.float32
    np.testing.assert_array_equal(prepared, subsample_scan(scan, config))
    np.testing.assert_allclose(
        prepared, subsample_scan(scan[rng.permutation(len(scan))], config), rtol=0, atol=1e-5
    )
    cells = np.floor(prepared.astype(np.float64) / 0.05).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == len(prepared)
    small = subsample_scan(scan[:500], config)
    assert len(small) == 500  # fewer voxels than max_points: all kept


def test_frozen_encoder_takes_no_gradient() -> None:
    encoder = build_encoder(EncoderConfig(**{**SMALL.__dict__, "frozen": True}))
    assert not any(parameter.requires_grad for parameter in encoder.parameters())


def test_unknown_encoder_name() -> None:
    with pytest.raises(ValueError, match="choose one of builtin, sonata"):
        EncoderConfig(name="ptv4")


def test_sonata_without_the_package_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "sonata", None)  # import sonata now raises ImportError
    with pytest.raises(EncoderError) as error:
        build_encoder(EncoderConfig(name="sonata", sonata_checkpoint="ckpt/sonata.pth"))
    message = str(error.value)
    assert "facebookresearch/sonata" in message and "setup.py install" in message
    assert "nothing is downloaded" in message and 'name = "builtin"' in message


def test_sonata_without_a_local_checkpoint_refuses_to_download(
    monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    fake = types.ModuleType("sonata")
    fake.load = lambda *args, **kwargs: pytest.fail(
        "sonata.load must not be reached without a local file"
    )
    monkeypatch.setitem(sys.modules, "sonata", fake)
    for checkpoint in ("", "sonata", str(tmp_path / "missing.pth")):
        with pytest.raises(EncoderError, match="nothing is downloaded at run time"):
            SonataEncoder(EncoderConfig(name="sonata", sonata_checkpoint=checkpoint))


def test_sonata_grid_sampling_is_seeded_and_leaves_the_global_rng_alone() -> None:
    from cdmodels.teacher.encoders import seeded_transform

    def grid_sample_train(
        data,
    ):  # as Sonata's GridSample(mode="train"): a random point a voxel, numpy's global RNG
        return {"picked": np.random.randint(0, 1000, size=50)}

    np.random.seed(123)
    expected_next = np.random.random()
    np.random.seed(123)
    first = seeded_transform(grid_sample_train, {})["picked"]
    assert np.random.random() == expected_next  # the caller's stream went on untouched
    np.testing.assert_array_equal(seeded_transform(grid_sample_train, {})["picked"], first)
