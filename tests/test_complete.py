from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cdmodels.cli import main
from cdmodels.evaluation.clouds import ply_bytes, read_cloud, write_ply
from cdmodels.options import RunOptions


def test_ply_round_trips_through_open3d(tmp_path):
    import open3d

    points = np.random.default_rng(0).normal(size=(257, 3)).astype(np.float32) * 20
    write_ply(tmp_path / "cloud.ply", points, ("cdmodels test, scaffold scan", "a\nsecond line"))
    np.testing.assert_array_equal(
        np.asarray(open3d.io.read_point_cloud(str(tmp_path / "cloud.ply")).points), points
    )
    np.testing.assert_array_equal(read_cloud(tmp_path / "cloud.ply"), points)
    assert b"comment a second line\n" in ply_bytes(
        points, ("a\nsecond line",)
    )  # a comment stays on one line
    assert not list(tmp_path.glob(".*"))  # written through a temporary file, renamed


def test_complete_writes_the_requested_points_and_times_every_stage(teacher_runs, tmp_path):
    import open3d

    ckpt = teacher_runs / "runs" / "v2" / "checkpoints" / "best.pt"
    scan = teacher_runs / "kitti" / "sequences" / "00" / "velodyne" / "000001.bin"
    out, png = tmp_path / "done.ply", tmp_path / "done.png"
    result = CliRunner().invoke(
        main,
        [
            "complete",
            "--ckpt",
            str(ckpt),
            "--scan",
            str(scan),
            "--out",
            str(out),
            "--points",
            "1500",
            "--device",
            "cpu",
            "--target",
            str(teacher_runs / "gt" / "v2" / "00"),
            "--frame",
            "1",
            "--png",
            str(png),
        ],
    )
    assert result.exit_code == 0, result.output
    assert len(open3d.io.read_point_cloud(str(out)).points) == 1500
    assert b"comment cdmodels teacher completion, scaffold scan" in out.read_bytes()[:300]
    assert result.output.startswith("scaffold: scan (built from the partial scan alone")
    for stage in ("preparation", "scaffold", "transfers", "encoder", "denoiser", "densification"):
        assert re.search(rf"^  {stage} +\d+\.\d ms$", result.output, re.M), stage
    assert "squared CD against the target (scaffold scan): completion" in result.output
    assert png.stat().st_size > 10_000

    # A target of known points: a 10 x 10 x 6 lattice of 2.5 m spacing centred on the sensor (600
    # points, the checkpoint's output_points and scaffold size, so no cut and no densification; all
    # within 17.1 m, well inside the 20 m evaluation sphere). The target scaffold is the lattice;
    # noised with eps_hat = 0 each point moves by (sigma / signal) * eps, eps ~ N(0, 1)^3, far less
    # than half the spacing, so its nearest neighbour both ways is its own twin and the squared CD
    # is the mean squared move: 3 (sigma / signal)^2 in expectation (1800 draws: 3% spread).
    i, j, k = np.meshgrid(np.arange(10), np.arange(10), np.arange(6), indexing="ij")
    lattice = (2.5 * (np.c_[i.ravel(), j.ravel(), k.ravel()] - [4.5, 4.5, 2.5])).astype(np.float32)
    assert np.linalg.norm(lattice, axis=1).max() < 17.2
    np.savez(tmp_path / "lattice.npz", points=lattice)
    denoised = CliRunner().invoke(
        main,
        [
            "complete",
            "--ckpt",
            str(ckpt),
            "--scan",
            str(scan),
            "--out",
            str(out),
            "--scaffold",
            "target",
            "--target",
            str(tmp_path / "lattice.npz"),
            "--device",
            "cpu",
            "--steps",
            "2",
        ],
    )
    assert denoised.exit_code == 0, denoised.output
    assert denoised.output.startswith("scaffold: target (built from the target, the answer")
    completion = np.asarray(open3d.io.read_point_cloud(str(out)).points)
    assert len(completion) == 600  # the checkpoint's output_points
    from cdmodels.teacher.train import load_teacher

    model = load_teacher(ckpt)[0]
    signal, sigma = model.schedule.signal_noise(
        model.config.diffusion.inference_t, torch.zeros(1, 3)
    )
    spread = float(sigma.item() / signal.item() * model.config.diffusion.data_scale)
    assert 0.2 < spread < 0.5  # 0.34 m at t = 200
    line = re.search(
        r"completion ([\d.e+-]+) m², noised scaffold \(eps_hat = 0\) ([\d.e+-]+) m²",
        denoised.output,
    )
    assert float(line[2]) == pytest.approx(3 * spread**2, rel=0.15)
    # the completion's reported CD is that of the written cloud against the lattice, by brute force,
    # in the evaluation volume (the 20 m sphere about the sensor, prediction and reference alike)
    completion = completion[np.linalg.norm(completion, axis=1) <= 20.0]
    squared = ((completion[:, None, :] - lattice[None, :, :]) ** 2).sum(-1)
    brute = 0.5 * (squared.min(axis=0).mean() + squared.min(axis=1).mean())
    assert float(line[1]) == pytest.approx(brute, rel=1e-3)

    for arguments, message in (
        (["--scaffold", "target"], "--scaffold target needs the completion target"),
        (
            ["--target", str(teacher_runs / "gt" / "v2" / "00")],
            "say which frame is the target with --frame N",
        ),
    ):
        refused = CliRunner().invoke(
            main,
            [
                "complete",
                "--ckpt",
                str(ckpt),
                "--scan",
                str(scan),
                "--out",
                str(out),
                "--device",
                "cpu",
                *arguments,
            ],
        )
        assert refused.exit_code != 0 and message in refused.output


def test_the_scan_scaffold_is_the_same_with_and_without_the_answer(
    teacher_runs, mini_root, tmp_path, monkeypatch
):
    """A real KITTI scan: ``complete`` without and with ``--target`` writes the identical completion
    (the target only adds scores), and ``eval-teacher`` noises the identical scaffold for that
    scan."""
    import cdmodels.teacher.eval as teacher_eval
    from cdmodels.teacher.complete import complete_scan
    from cdmodels.teacher.partial_scan import prepare_partial_scan
    from gtrefine.io.shards import shard_name, write_shard

    velodyne = mini_root / "sequences" / "00" / "velodyne"
    frames = []
    for frame in range(
        6
    ):  # targets covering the half in front of the car only, as camera-frustum crops do
        points = prepare_partial_scan(
            np.fromfile(velodyne / f"{frame:06d}.bin", np.float32).reshape(-1, 4), None
        )
        front = points[points[:, 0] > 2.0]
        frames.append(
            (frame, front[np.random.default_rng(frame).choice(len(front), 3000, replace=False)])
        )
    write_shard(tmp_path / "gt" / "v2" / "00" / shard_name(0, 6), frames)
    ckpt = teacher_runs / "runs" / "v2" / "checkpoints" / "best.pt"
    scan = velodyne / "000000.bin"

    plain = CliRunner().invoke(
        main,
        [
            "complete",
            "--ckpt",
            str(ckpt),
            "--scan",
            str(scan),
            "--out",
            str(tmp_path / "plain.ply"),
            "--device",
            "cpu",
        ],
    )
    scored = CliRunner().invoke(
        main,
        [
            "complete",
            "--ckpt",
            str(ckpt),
            "--scan",
            str(scan),
            "--out",
            str(tmp_path / "scored.ply"),
            "--device",
            "cpu",
            "--target",
            str(tmp_path / "gt" / "v2" / "00"),
            "--frame",
            "0",
        ],
    )
    assert plain.exit_code == 0 and scored.exit_code == 0, plain.output + scored.output
    np.testing.assert_array_equal(
        read_cloud(tmp_path / "plain.ply"), read_cloud(tmp_path / "scored.ply")
    )
    assert "squared CD" not in plain.output and "squared CD against the target" in scored.output
    assert "evaluation volume: sphere of 20 m about the sensor" in scored.output
    result = complete_scan(ckpt, scan, tmp_path / "api.ply", options=RunOptions(device="cpu"))
    # The scaffold lies all around the car, not only where the target does: nothing of the answer
    # cut it.
    assert (result.scaffold_cloud[:, 0] < -5).any()

    noised = []
    score_frame = teacher_eval.score_frame
    monkeypatch.setattr(
        teacher_eval,
        "score_frame",
        lambda model, item, kind, steps: (
            noised.append((item["frame"], item["views"][kind]["scaffold"].numpy())),
            score_frame(model, item, kind, steps),
        )[1],
    )
    what = teacher_eval.TeacherEvaluation(tmp_path / "gt", mini_root, "v2", "00", "scan", frames=1)
    options = RunOptions(device="cpu", progress=False)
    evaluation, _ = teacher_eval.evaluate_teacher(ckpt, what, options)
    assert [frame for frame, _ in noised] == [0]
    np.testing.assert_array_equal(noised[0][1], result.scaffold_cloud)
    assert evaluation["evaluation_volume"].startswith("sphere of 20 m about the sensor")
