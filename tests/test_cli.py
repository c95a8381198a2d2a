from __future__ import annotations

import json

from click.testing import CliRunner

from cdmodels.cli import main


def test_info_teacher_paper_reports_the_denoiser_and_encoder() -> None:
    result = CliRunner().invoke(main, ["info", "--model", "teacher", "--config", "paper", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["model"] == "teacher" and report["encoder"] == "builtin"
    assert abs(report["parameters"]["denoiser"] - 8.9e6) <= 0.05 * 8.9e6
    assert report["parameters"]["encoder"] > 0
    table = CliRunner().invoke(main, ["info", "--model", "teacher", "--config", "paper"])
    assert table.exit_code == 0 and "denoiser" in table.output and "9,003,139" in table.output


def test_info_names_a_bad_config() -> None:
    result = CliRunner().invoke(main, ["info", "--model", "teacher", "--config", "no/such.toml"])
    assert result.exit_code != 0
    assert "no/such.toml: no such config file, and not a preset" in result.output


def test_a_bug_keeps_its_traceback_and_a_user_error_is_one_line(tmp_path, monkeypatch) -> None:
    """The error policy of both packages: a ValueError from inside a command is a bug (exit 1, its
    traceback and a line saying so); a UserError raised where its cause is known is one line (exit
    2)."""
    import numpy as np

    import cdmodels.evaluation.evaluate as evaluation
    from cdmodels.errors import CloudError

    cloud = tmp_path / "cloud.npz"
    np.savez(cloud, points=np.zeros((4, 3), np.float32))

    def internal_check(*args, **kwargs):
        raise ValueError("an internal check failed")

    monkeypatch.setattr(evaluation, "evaluate", internal_check)
    bug = CliRunner().invoke(main, ["evaluate", "--pred", str(cloud), "--ref", str(cloud)])
    assert bug.exit_code == 1
    assert "Traceback" in bug.output and "ValueError: an internal check failed" in bug.output
    assert "this is a bug" in bug.output

    def user_error(*args, **kwargs):
        raise CloudError(f"{cloud}: not a cloud")

    monkeypatch.setattr(evaluation, "evaluate", user_error)
    wrong = CliRunner().invoke(main, ["evaluate", "--pred", str(cloud), "--ref", str(cloud)])
    assert wrong.exit_code == 2 and wrong.output.strip() == f"error: {cloud}: not a cloud"


# ----------------------------------------------------------------------------- one vocabulary


def test_json_dash_prints_and_json_path_writes_the_same_object(tmp_path) -> None:
    args = ["info", "--model", "vae", "--config", "demo"]
    printed = CliRunner().invoke(main, [*args, "--json", "-"])
    alone = CliRunner().invoke(
        main, [*args, "--json"]
    )  # the flag of the previous release: the same
    written = CliRunner().invoke(main, [*args, "--json", str(tmp_path / "info.json")])
    assert printed.exit_code == alone.exit_code == written.exit_code == 0, written.output
    assert json.loads(printed.output) == json.loads(alone.output)
    assert json.loads((tmp_path / "info.json").read_text()) == json.loads(printed.output)
    assert (
        "| Part | Parameters |" in written.output
        and f"wrote {tmp_path / 'info.json'}" in written.output
    )


def vae_eval(tiny_run, *args: str):
    ckpt = tiny_run / "run" / "checkpoints" / "last.pt"
    return CliRunner().invoke(
        main,
        [
            "eval-vae",
            "--ckpt",
            str(ckpt),
            "--data",
            str(tiny_run / "gt"),
            "--seq",
            "00",
            "--device",
            "cpu",
            "--json",
            "-",
            *args,
        ],
    )


def test_num_frames_counts_frames_and_old_spellings_still_work(tiny_run) -> None:
    new = vae_eval(tiny_run, "--num-frames", "2", "--name", "v2")
    old = vae_eval(tiny_run, "--frames", "2", "--variant", "v2")
    assert new.exit_code == old.exit_code == 0, old.output
    assert "note:" not in new.output
    assert (
        "note: --frames N is now --num-frames N" in old.output
        and "note: --variant is now --name" in old.output
    )
    table = json.loads(new.output)
    assert table["frames"] == [
        0,
        3,
    ]  # 2 of the 4 frames of sequence 00, spread evenly: first and last
    assert json.loads(old.output[old.output.index("{") :])["frames"] == table["frames"]


def test_frames_range_or_both_spellings_are_refused_with_the_new_name(tiny_run) -> None:
    ranged = vae_eval(tiny_run, "--frames", "0:3")
    assert ranged.exit_code == 2 and "--num-frames N" in ranged.output
    both = vae_eval(tiny_run, "--frames", "2", "--num-frames", "2")
    assert both.exit_code == 2 and "give --num-frames N only" in both.output
