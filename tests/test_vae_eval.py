from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cdmodels.cli import main
from cdmodels.train import load_checkpoint
from cdmodels.vae.model import normalize


def test_eval_vae_prints_table_1_and_json(tiny_run):
    out = tiny_run / "table.json"
    result = CliRunner().invoke(
        main,
        [
            "eval-vae",
            "--ckpt",
            str(tiny_run / "run" / "checkpoints" / "last.pt"),
            "--data",
            str(tiny_run / "gt"),
            "--seq",
            "08",
            "--num-frames",
            "5",
            "--device",
            "cpu",
            "--json",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    assert (
        "| Squared Chamfer Distance (CD) |" in result.output
        and "| Latent tokens | 4 × 4-d (16-d total) |" in result.output
    )
    table = json.loads(out.read_text())
    assert (
        table["frames"] == [0, 1]
        and table["decoded_points"] == 128
        and table["latent_shape"] == [4, 4]
    )
    assert table["squared_cd_mean_m2"] == pytest.approx(np.mean(table["squared_cd_per_frame_m2"]))
    assert np.isfinite(
        [
            table["squared_cd_sampled_mean_m2"],
            table["squared_cd_other_latent_mean_m2"],
            table["squared_cd_other_random_latent_mean_m2"],
        ]
    ).all()
    # Two frames: the derangement and the frame half the list away are the same swap.
    assert table["squared_cd_other_random_latent_mean_m2"] == pytest.approx(
        table["squared_cd_other_latent_mean_m2"]
    )
    assert table["parameters"] == sum(
        v.numel()
        for v in load_checkpoint(tiny_run / "run" / "checkpoints" / "last.pt")["model"].values()
    )
    assert "CPU" in table["device"]


def test_eval_vae_names_a_missing_sequence(tiny_run):
    result = CliRunner().invoke(
        main,
        [
            "eval-vae",
            "--ckpt",
            str(tiny_run / "run" / "checkpoints" / "last.pt"),
            "--data",
            str(tiny_run / "gt"),
            "--seq",
            "05",
            "--device",
            "cpu",
        ],
    )
    assert result.exit_code != 0 and "05" in result.output and "Traceback" not in result.output


def street_like_frames(count: int = 6, points: int = 400) -> list[np.ndarray]:
    """Clouds of one kind that differ frame to frame: a plane and a box at the frame's own place."""
    rng = np.random.default_rng(3)
    frames = []
    for k in range(count):
        ground = np.c_[rng.uniform(-10, 10, (points // 2, 2)), np.zeros(points // 2)]
        box = rng.uniform(-1, 1, (points - points // 2, 3)) + [8 * np.cos(k), 8 * np.sin(k), 2.0]
        frames.append(np.concatenate([ground, box]).astype(np.float32))
    return frames


class IgnoresItsLatent(torch.nn.Module):
    """Encodes a latent from the cloud but decodes one fixed cloud whatever the latent: collapse."""

    def __init__(self, cloud: np.ndarray):
        super().__init__()
        self.cloud = torch.from_numpy(cloud)

    def normalize(self, points):
        return normalize(points)

    def encode(self, points):
        return points[:, :8].reshape(1, 8, 3), torch.zeros(1, 8, 3)

    def decode(self, z):
        return self.cloud.unsqueeze(0).expand(len(z), -1, -1)


class UsesItsLatent(torch.nn.Module):
    """A lossy autoencoder that keeps every fourth point in its latent and decodes exactly those."""

    def normalize(self, points):
        return normalize(points)

    def encode(self, points):
        kept = points[:, ::4]
        return kept, torch.zeros_like(kept)

    def decode(self, z):
        return z


def test_the_collapse_check_fails_a_decoder_that_ignores_its_latent_and_passes_one_that_uses_it():
    from cdmodels.vae.eval import collapse_check, latent_scores

    frames = street_like_frames()
    batches = [torch.from_numpy(frame).unsqueeze(0) for frame in frames]
    mean_cloud = normalize(torch.from_numpy(frames[0]).unsqueeze(0))[0][0].numpy()
    ignoring = latent_scores(IgnoresItsLatent(mean_cloud), batches, frames)
    assert ignoring["own"] == pytest.approx(ignoring["other"])
    assert ignoring["own"] == pytest.approx(ignoring["zero"])
    assert not collapse_check(ignoring["own"], ignoring["other"], ignoring["zero"])["passed"]

    using = latent_scores(UsesItsLatent(), batches, frames)
    # Independent reference: every fourth point of the frame itself, scored by brute force.
    for k, frame in enumerate(frames):
        kept = frame[::4].astype(np.float64)
        d = ((frame[:, None, :] - kept[None]) ** 2).sum(-1)
        assert using["own"][k] == pytest.approx(0.5 * (d.min(1).mean() + d.min(0).mean()), rel=1e-4)
    check = collapse_check(using["own"], using["other"], using["zero"])
    assert check["passed"] and check["own_over_other"] < 0.5


@pytest.mark.parametrize("count", [2, 3, 7, 40])
def test_the_derangement_moves_every_frame_and_follows_its_seed(count):
    from cdmodels.vae.eval import derangement

    order = derangement(count)
    assert sorted(order.tolist()) == list(range(count))
    assert all(order[k] != k for k in range(count))
    assert np.array_equal(order, derangement(count))
