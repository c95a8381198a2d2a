from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ground_wall_box

from cdmodels.config import load_tables, tables_from_dict, to_toml
from cdmodels.errors import ConfigError
from cdmodels.evaluation.metrics import squared_chamfer
from cdmodels.teacher.diffusion import DiffusionConfig
from cdmodels.teacher.encoders import EncoderConfig
from cdmodels.teacher.model import PRESETS, StageTimer, Teacher, TeacherConfig, parameter_counts
from cdmodels.teacher.scaffolds import scan_scaffold, target_scaffold
from cdmodels.teacher.train import SCHEMA, load_teacher_config

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines" / "teacher"


# ----------------------------------------------------------------------------- configuration


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_pipeline_files_are_the_presets(name: str, tmp_path: Path) -> None:
    assert load_teacher_config(PIPELINES / f"{name}.toml") == TeacherConfig.preset(name)
    assert load_teacher_config(name) == PRESETS[name]
    tables = load_tables(
        SCHEMA, PIPELINES / f"{name}.toml"
    )  # the run tables too, through cdmodels.config
    (tmp_path / "again.toml").write_text(to_toml(tables))
    assert load_tables(SCHEMA, tmp_path / "again.toml") == tables


@pytest.mark.parametrize("name, model", [("mixed", "paper"), ("demo-mixed", "demo")])
def test_fine_tune_files_mix_scaffolds_on_their_presets_model(name: str, model: str) -> None:
    tables = load_tables(SCHEMA, PIPELINES / f"{name}.toml")
    assert (
        TeacherConfig.from_tables(tables) == PRESETS[model] and tables["data"].scaffold_mix == 0.5
    )


def test_config_errors_name_the_table_and_key(tmp_path: Path) -> None:
    def load(values):
        return TeacherConfig.from_tables(tables_from_dict(SCHEMA, values, "run.toml"))

    with pytest.raises(
        ConfigError, match=r"unknown key in \[denoiser\] 'chanels' \(did you mean 'channels'\?\)"
    ):
        load({"denoiser": {"chanels": [1]}})
    with pytest.raises(
        ConfigError, match=r"unknown table '\[diffuson\]' \(did you mean '\[diffusion\]'\?\)"
    ):
        load({"diffuson": {}})
    with pytest.raises(
        ConfigError, match=r"run\.toml: diffusion\.inference_t = 'x' must be an integer"
    ):
        load({"diffusion": {"inference_t": "x"}})
    with pytest.raises(ConfigError, match=r"run\.toml: \[encoder\] channels"):
        load({"encoder": {"channels": [16, 32]}})  # depths and heads still have 4 entries
    with pytest.raises(ConfigError, match=r"data\.scaffold_mix = 1\.5"):
        load({"data": {"scaffold_mix": 1.5}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_teacher_config(bad)
    with pytest.raises(ConfigError, match="nope.toml: no such config file, and not a preset"):
        load_teacher_config(tmp_path / "nope.toml")
    assert load({"diffusion": {"data_scale": 2}}).diffusion.data_scale == 2.0


def test_sonata_parameter_count_needs_no_package() -> None:
    config = TeacherConfig(encoder=EncoderConfig(name="sonata", sonata_checkpoint="x.pth"))
    counts = parameter_counts(config)
    assert counts["encoder"] == 1088 * 256 + 256 == counts["encoder.sonata_map"]


# ----------------------------------------------------------------------------- the model


@pytest.mark.parametrize("data_scale, steps", [(1.0, 1), (2.0, 1), (1.0, 4), (3.0, 3)])
def test_predict_with_the_true_noise_returns_the_scaffold_in_metres(
    data_scale: float, steps: int
) -> None:
    config = dataclasses.replace(
        TeacherConfig.preset("small"), diffusion=DiffusionConfig(data_scale=data_scale)
    )
    teacher = Teacher(config).double()
    scaffold = torch.from_numpy(ground_wall_box(300).astype(np.float64))
    clean = scaffold / data_scale

    def true_eps(x_t, t, scan, features):
        signal, sigma = teacher.schedule.signal_noise(t, x_t)
        return (x_t - signal * clean) / sigma

    teacher.denoise = true_eps  # type: ignore[method-assign]
    predicted = teacher.predict(scaffold[:50], scaffold, steps=steps)
    torch.testing.assert_close(predicted, scaffold, rtol=0, atol=1e-9)


def test_forward_is_the_mean_of_per_frame_eps_losses() -> None:
    torch.manual_seed(0)
    teacher = Teacher(TeacherConfig.preset("small"))
    scans = [torch.from_numpy(ground_wall_box(200)), torch.from_numpy(ground_wall_box(120, seed=4))]
    targets = [
        torch.from_numpy(ground_wall_box(400, seed=1)),
        torch.from_numpy(ground_wall_box(250, seed=2)),
    ]  # sizes differ
    noise = [
        torch.randn(target.shape, generator=torch.Generator().manual_seed(k))
        for k, target in enumerate(targets)
    ]
    out = teacher(scans, targets, targets, noise, [30, 700])
    assert out["frame_loss"].shape == (2,)
    for k in range(2):  # target scaffold: the eps to predict is the drawn noise itself
        torch.testing.assert_close(
            out["frame_loss"][k], torch.mean((out["eps_hat"][k] - noise[k]) ** 2)
        )
    torch.testing.assert_close(out["loss"], out["frame_loss"].mean())
    # a scan scaffold: the eps to predict adds the way from each scaffold point to its x0
    shifted = targets[0] + torch.tensor([0.1, 0.0, 0.0])
    step = teacher.frame_loss(scans[0], shifted, targets[0], noise[0], 200)
    signal, sigma = teacher.schedule.signal_noise(200, shifted)
    torch.testing.assert_close(step.eps, noise[0] + signal / sigma * (shifted - targets[0]))
    torch.testing.assert_close(teacher.schedule.x0_from_eps(step.x_t, 200, step.eps), targets[0])
    out["loss"].backward()
    assert all(
        p.grad is not None for p in teacher.encoder.parameters()
    )  # trained with the denoiser


def test_chamfer_frame_loss_scores_the_predicted_x0_against_the_target() -> None:
    torch.manual_seed(0)
    teacher = Teacher(TeacherConfig.preset("small"))
    scan = torch.from_numpy(ground_wall_box(200))
    scaffold = torch.from_numpy(ground_wall_box(300, seed=1))
    target = torch.from_numpy(ground_wall_box(180, seed=2))  # another size than the scaffold
    noise = torch.randn(scaffold.shape, generator=torch.Generator().manual_seed(3))
    step = teacher.frame_loss(scan, scaffold, target, noise, 150, loss="chamfer")
    # by hand: x0 = (x_t - sqrt(1 - ab) eps_hat) / sqrt(ab), then brute-force squared Chamfer
    alpha_bar = float(teacher.schedule.alpha_bar[150])
    x_t = np.sqrt(alpha_bar) * scaffold.double().numpy() + np.sqrt(1 - alpha_bar) * noise.numpy()
    x0 = (x_t - np.sqrt(1 - alpha_bar) * step.eps_hat.detach().double().numpy()) / np.sqrt(
        alpha_bar
    )
    squared = ((x0[:, None] - target.double().numpy()[None]) ** 2).sum(-1)
    expected = 0.5 * (squared.min(axis=0).mean() + squared.min(axis=1).mean())
    assert step.loss.item() == pytest.approx(expected, rel=1e-4)
    step.loss.backward()
    assert all(p.grad is not None for p in teacher.denoiser.parameters() if p.requires_grad)
    with pytest.raises(ValueError, match="chamfer"):
        teacher.frame_loss(scan, scaffold, target, noise, 150, loss="l1")


def test_complete_times_every_stage() -> None:
    torch.manual_seed(0)
    teacher = Teacher(TeacherConfig.preset("small")).eval()
    scan = ground_wall_box(3000)
    scaffold = scan_scaffold(scan, teacher.config.scaffold)
    timer = StageTimer("cpu")
    completion = teacher.complete(scan, scaffold, points=1500, timer=timer)
    assert completion.shape == (1500, 3) and completion.dtype == np.float32
    assert set(timer.seconds) == {
        "preparation",
        "transfers",
        "encoder",
        "denoiser",
        "densification",
    }
    assert all(seconds > 0 for seconds in timer.seconds.values())
    np.testing.assert_array_equal(
        completion, teacher.complete(scan, scaffold, points=1500)
    )  # seeded


@pytest.mark.slow
def test_overfit_one_frame_one_step_x0_is_3x_closer_than_its_scaffold() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    # A dense little scene: 4 x 4 m of ground and a wall, so that the 0.32 m noise of t = 200, not
    # the spacing of the points, dominates the scaffold's Chamfer distance.
    ground = np.c_[rng.uniform(-2, 2, (900, 2)), np.full(900, -1.0)]
    wall = np.c_[rng.uniform(-2, 2, 300), np.full(300, 1.2), rng.uniform(-1, 1, 300)]
    frame = np.r_[ground, wall].astype(np.float32)
    teacher = Teacher(TeacherConfig.preset("small"))
    target = torch.from_numpy(target_scaffold(frame, teacher.config.scaffold))
    scan = torch.from_numpy(teacher.subsample_scan(frame[frame[:, 0] < 0.5]))  # a partial view
    # 200 steps at 6e-3 (16 s on one core): with model seeds 0, 1, 2 the ratio is 3.98, 3.29, 3.12
    # (500 steps at 3e-3, 35 s, gave 3.83 with seed 0).
    optimizer = torch.optim.AdamW(teacher.parameters(), lr=6e-3)
    generator = torch.Generator().manual_seed(0)
    for _ in range(200):
        t = int(torch.randint(1000, (), generator=generator))
        noise = torch.randn(target.shape, generator=generator)
        loss = teacher([scan], [target], [target], [noise], [t])["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    teacher.eval()
    with torch.no_grad():
        noise = torch.randn(target.shape, generator=torch.Generator().manual_seed(1))
        x_t = teacher.schedule.q_sample(target, 200, noise)
        x0 = teacher.predict(scan, target, t=200, steps=1, noise=noise)
    scaffold_cd = squared_chamfer(x_t.numpy(), target.numpy())
    prediction_cd = squared_chamfer(x0.numpy(), target.numpy())
    assert prediction_cd * 3 <= scaffold_cd, (scaffold_cd, prediction_cd)


def test_the_cpu_fine_tune_shares_the_cpu_model_and_both_hold_out_a_street() -> None:
    base = load_tables(SCHEMA, PIPELINES / "cpu.toml")
    mixed = load_tables(SCHEMA, PIPELINES / "cpu-mixed.toml")
    # --init loads the first run's weights into the fine-tune's model
    assert TeacherConfig.from_tables(mixed) == TeacherConfig.from_tables(base)
    assert mixed["data"].scaffold_mix == 0.5 and base["data"].scaffold_mix == 0.0
    for tables in (base, mixed):
        data = tables["data"]
        assert data.val_sequences == ("03",) and "03" not in data.train_sequences
