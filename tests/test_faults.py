"""The fault corpus (issue #13): damaged, partial or hostile input is refused by name, or rebuilt,
and
never taken for good output. Each case asserts the exit code, that the message names the file or
setting, and that nothing is left looking complete. docs/reliability.md lists the cases."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner
from conftest import child_pids

from cdmodels.cli import main as cd_main
from gtrefine.cli import main as gt_main
from gtrefine.config import GtConfig, OutputConfig, WindowConfig
from gtrefine.errors import BuildError, OutputError
from gtrefine.io.lock import BuildLock
from gtrefine.io.shards import FrameStore, shard_name, write_shard
from gtrefine.pipeline.build import build_sequence, parent_gone

REPO = Path(__file__).resolve().parents[1]
V1 = GtConfig(
    variant="v1", window=WindowConfig(half_window=1), output=OutputConfig(frames_per_shard=2)
)


def gt(*args: str):
    return CliRunner().invoke(gt_main, [str(a) for a in args])


def cd(*args: str):
    return CliRunner().invoke(cd_main, [str(a) for a in args])


def one_line_error(result, *names: str, code: int = 2) -> None:
    """Exit ``code``, ``error:`` naming every one of ``names``, and no traceback."""
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output and "error:" in result.output, result.output
    for name in names:
        assert str(name) in result.output, (name, result.output)


def _frame_bytes(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*.parquet"))
        if ".parts" not in p.parts
    }


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def _flip(path: Path, at: float = 0.4) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.fixture
def v1_build(tmp_path, mini_root):
    """A complete v1 build of the six real scans, three shards of two frames."""
    return build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False)


# ----------------------------------------------------------------------------- output as a dataset


def test_frames_folder_reads_as_one_table(v1_build):
    folder = v1_build.folder
    assert sorted(p.name for p in (folder / "frames").iterdir()) == [
        shard_name(0, 2),
        shard_name(2, 4),
        shard_name(4, 6),
    ]
    assert {p.name for p in folder.iterdir()} >= {
        "frames",
        "manifest.json",
        "config.toml",
        "icp_log.parquet",
    }
    table = ds.dataset(folder / "frames", format="parquet").to_table()
    assert sorted(table.column("frame").to_pylist()) == list(range(6))
    store = FrameStore(folder)
    for frame, points in store:
        row = table.filter(pa.compute.equal(table.column("frame"), frame))
        assert row.column("num_points")[0].as_py() == len(points) > 0


def test_old_layout_is_read_and_a_build_into_it_says_how_to_convert(tmp_path, mini_root, v1_build):
    old = tmp_path / "old" / "v1" / "00"
    old.mkdir(parents=True)
    for path in (v1_build.folder / "frames").iterdir():
        (old / path.name).write_bytes(path.read_bytes())
    manifest = _manifest(v1_build.folder)
    manifest.pop("files")
    (old / "manifest.json").write_text(json.dumps(manifest))
    assert FrameStore(old).frames == list(range(6))
    with pytest.raises(BuildError, match=r"old layout .*mkdir .*frames"):
        build_sequence(mini_root, "00", tmp_path / "old", V1, progress=False)


# ----------------------------------------------------------------------------- security: names are
# never paths


@pytest.mark.parametrize("name", ["../../x", "/abs/path", "a/b", "..", ".hidden"])
def test_name_that_is_a_path_is_refused(tmp_path, mini_root, name):
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--name",
        name,
        "--variant",
        "v1",
        "--quiet",
    )
    one_line_error(result, "--name", repr(name))
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("manifest.json"))
    assert not Path("/abs/path").exists() and not (tmp_path.parent / "x").exists()


def _edited_checkpoint(source: Path, target: Path, edit) -> Path:
    state = torch.load(source, map_location="cpu", weights_only=True)
    edit(state)
    torch.save(state, target)
    return target


def test_checkpoint_variant_cannot_write_outside_out(tmp_path, teacher_runs):
    data = teacher_runs
    crafted = _edited_checkpoint(
        data / "runs" / "v1" / "checkpoints" / "last.pt",
        tmp_path / "evil.pt",
        lambda s: s["config"]["data"].update(variant="x/../../outside/T2ESCAPE"),
    )
    out = tmp_path / "deep" / "er" / "t2"
    result = cd(
        "table2",
        "--ckpt",
        crafted,
        "--ckpt",
        data / "runs" / "v2" / "checkpoints" / "last.pt",
        "--data",
        data / "gt",
        "--root",
        data / "kitti",
        "--seq",
        "08",
        "--num-frames",
        "1",
        "--device",
        "cpu",
        "--out",
        out,
    )
    one_line_error(result, "evil.pt", "data.variant")
    assert not list(tmp_path.rglob("*T2ESCAPE*"))


def test_checkpoint_cannot_choose_the_sonata_file(tmp_path, teacher_runs):
    crafted = _edited_checkpoint(
        teacher_runs / "runs" / "v1" / "checkpoints" / "last.pt",
        tmp_path / "sonata.pt",
        lambda s: s["config"]["encoder"].update(name="sonata", sonata_checkpoint="/etc/passwd"),
    )
    result = cd(
        "eval-teacher",
        "--ckpt",
        crafted,
        "--data",
        teacher_runs / "gt",
        "--root",
        teacher_runs / "kitti",
        "--name",
        "v1",
        "--scaffold",
        "target",
        "--num-frames",
        "1",
        "--device",
        "cpu",
    )
    one_line_error(result, "sonata.pt", "/etc/passwd", "--sonata-checkpoint")


class _Payload:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_pickled_checkpoint_is_refused_without_suggesting_unsafe_loading(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save({"format": 1, "model": _Payload()}, tmp_path / "evil.pt")
    result = cd(
        "complete",
        "--ckpt",
        tmp_path / "evil.pt",
        "--scan",
        tmp_path / "scan.bin",
        "--out",
        tmp_path / "c.ply",
    )
    one_line_error(result, "evil.pt", "refused")
    assert "weights_only" not in result.output and "allow_pickle" not in result.output
    assert not (tmp_path / "PWNED").exists()


def test_pickled_npz_frame_is_refused_by_name(tmp_path):
    folder = tmp_path / "gt" / "v2" / "00"
    folder.mkdir(parents=True)
    np.savez(folder / "000000.npz", points=np.array([object()], dtype=object))
    store = FrameStore(folder)
    with pytest.raises(OutputError, match="000000.npz.*pickled") as info:
        store.read(0)
    assert "allow_pickle" not in str(info.value)


# ----------------------------------------------------------------------------- integrity of outputs


@pytest.mark.parametrize("variant", ["v1", "v2"])
def test_flipped_byte_in_one_shard_rebuilds_exactly_that_shard(tmp_path, mini_root, variant):
    config = V1.replace(variant=variant)
    reference = build_sequence(
        mini_root, "00", tmp_path / "reference", config, progress=False
    ).folder
    out = tmp_path / "again"
    build_sequence(mini_root, "00", out, config, progress=False)
    folder = out / variant / "00"
    frames = folder / "frames"
    damaged = frames / shard_name(2, 4)
    _flip(damaged)
    untouched = {p.name: p.stat().st_mtime_ns for p in frames.iterdir() if p != damaged}
    # readers and verify refuse it by name
    with pytest.raises(OutputError, match=damaged.name):
        FrameStore(folder).read(2)
    result = gt("verify", out, "--seq", "00", "--name", variant)
    one_line_error(result, damaged.name, "SHA-256")
    result = cd("evaluate", "--pred", folder, "--ref", reference)
    one_line_error(result, damaged.name)
    # a resume names it, rebuilds its two frames only, and ends byte-identical (shards and ICP log)
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        out,
        "--variant",
        variant,
        "--quiet",
        "--config",
        _write(tmp_path / "s.toml", "[window]\nhalf_window = 1\n[output]\nframes_per_shard = 2\n"),
    )
    assert result.exit_code == 0, result.output
    assert (
        f"{damaged.name}: damaged" in result.output
        and "2 frames built, 4 already there" in result.output
    )
    assert {p.name: p.stat().st_mtime_ns for p in frames.iterdir() if p != damaged} == untouched
    assert _frame_bytes(folder) == _frame_bytes(reference)
    assert "icp_log.parquet" in _frame_bytes(folder)
    assert gt("verify", out, "--seq", "00", "--name", variant).exit_code == 0


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_truncated_npz_frame_is_rebuilt(tmp_path, mini_root):
    summary = build_sequence(mini_root, "00", tmp_path, V1, fmt="npz", progress=False)
    path = summary.folder / "frames" / "000003.npz"
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])
    with pytest.raises(OutputError, match="000003.npz"):
        FrameStore(summary.folder).read(3)
    again = build_sequence(mini_root, "00", tmp_path, V1, fmt="npz", progress=False)
    assert again.built == 1 and again.skipped == 5
    assert path.read_bytes() == good


def test_truncated_shard_is_one_line_naming_it_and_rebuilt(tmp_path, mini_root, v1_build):
    shard = v1_build.folder / "frames" / shard_name(4, 6)
    good = shard.read_bytes()
    shard.write_bytes(good[:100])
    manifest = _manifest(v1_build.folder)
    manifest["files"].pop(f"frames/{shard.name}")  # as if the run died before recording it
    (v1_build.folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(OutputError, match=shard.name):
        FrameStore(v1_build.folder)
    result = cd("evaluate", "--pred", v1_build.folder, "--ref", v1_build.folder)
    one_line_error(result, shard.name)
    assert len(result.output.strip().splitlines()) <= 2
    again = build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False)
    assert again.built == 2 and shard.read_bytes() == good


def test_junk_in_parts_is_discarded_and_redone(tmp_path, mini_root, capfd):
    parts = tmp_path / "v1" / "00" / ".parts"
    parts.mkdir(parents=True)
    (parts / "000002.npz").write_bytes(b"junk")
    (parts / "notes.txt").write_text("junk")
    (parts / ".000004.npz.tmp999").write_bytes(b"half")
    summary = build_sequence(mini_root, "00", tmp_path, V1, progress=False)
    err = capfd.readouterr().err
    assert "000002.npz" in err and "notes.txt" in err
    assert summary.built == 6 and not summary.failed and not parts.exists()
    assert _manifest(summary.folder)["status"] == "complete"


@pytest.mark.parametrize("variant", ["v1", "v2"])
def test_parts_are_removed_after_a_complete_build(tmp_path, mini_root, variant):
    summary = build_sequence(mini_root, "00", tmp_path, V1.replace(variant=variant), progress=False)
    assert not (summary.folder / ".parts").exists()
    assert _manifest(summary.folder)["status"] == "complete"


def test_a_failed_run_leaves_status_failed_and_readers_refuse_it(tmp_path, mini_root, monkeypatch):
    import gtrefine.pipeline.build as build

    monkeypatch.setattr(
        build,
        "make_runner",
        lambda *a: lambda f, tasks: (_ for _ in ()).throw(RuntimeError("gone")),
    )
    with pytest.raises(BuildError, match="rerun the same command"):
        build_sequence(mini_root, "00", tmp_path, V1, progress=False)
    folder = tmp_path / "v1" / "00"
    manifest = _manifest(folder)
    assert manifest["status"] == "failed" and "gone" in manifest["error"]
    with pytest.raises(OutputError, match=r"failed \(0 of 6 frames built\).*--allow-partial"):
        FrameStore(folder)


def test_interrupted_build_is_marked_and_training_refuses_it(tmp_path, mini_root, monkeypatch):
    import gtrefine.pipeline.build as build

    real = build.OutputFolder.merge_shard
    calls = []

    def merge_then_interrupt(self, shard):
        calls.append(shard)
        result = real(self, shard)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return result

    monkeypatch.setattr(build.OutputFolder, "merge_shard", merge_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        build_sequence(mini_root, "00", tmp_path / "gt", V1, progress=False)
    folder = tmp_path / "gt" / "v1" / "00"
    manifest = _manifest(folder)
    assert manifest["status"] == "interrupted" and manifest["frames"]["done_count"] == 4
    config = _write(
        tmp_path / "tiny.toml",
        '[data]\nvariant = "v1"\ntrain_sequences = ["00"]\nval_sequences = []\n'
        "num_points = 64\nnum_workers = 0\n[model]\nencoder_widths = [8]\nnum_tokens = "
        "2\nlatent_dim = 2\n"
        "ffn_hidden = 16\ndecoder_points = 16\ndecoder_blocks = 1\n[train]\nepochs = "
        "1\nwarmup_epochs = 0\nbatch_size = 2\n",
    )
    result = cd(
        "train-vae",
        "--config",
        config,
        "--data",
        tmp_path / "gt",
        "--device",
        "cpu",
        "--out",
        tmp_path / "run",
    )
    one_line_error(result, str(folder), "interrupted", "4 of 6 frames", "--allow-partial")
    assert not (tmp_path / "run" / "checkpoints").exists()
    # SIGKILL leaves "running": readers refuse that too
    manifest["status"] = "running"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(OutputError, match="still running, or was killed"):
        FrameStore(folder)
    assert len(FrameStore(folder, allow_partial=True)) == 4


# ----------------------------------------------------------------------------- settings that
# produce nothing


@pytest.mark.parametrize(
    "text, key",
    [
        ("[filters]\nvoxel_size = inf\n", "voxel_size"),
        ("[filters]\nvoxel_size = -1.0\n", "voxel_size"),
        ("[output]\nframes_per_shard = 1000001\n", "frames_per_shard"),
        ("[output]\nframes_per_shard = 0\n", "frames_per_shard"),
    ],
)
def test_settings_that_would_build_nothing_are_refused(tmp_path, mini_root, text, key):
    config = _write(tmp_path / "bad.toml", text)
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--config",
        config,
        "--quiet",
    )
    one_line_error(result, "bad.toml", key)
    assert not (tmp_path / "out").exists()


def test_empty_scans_warn_by_name_and_empty_frames_fail(tmp_path, mini_copy):
    for index in range(6):
        (mini_copy / "sequences" / "00" / "velodyne" / f"{index:06d}.bin").write_bytes(b"")
    result = gt(
        "build",
        "--root",
        mini_copy,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--variant",
        "v1",
        "--quiet",
    )
    assert result.exit_code == 1, result.output
    assert "000003.bin: an empty scan" in result.output
    assert (
        "0 frames built" in result.output
        and "6 failed" in result.output
        and "no points left" in result.output
    )
    assert _manifest(tmp_path / "out" / "v1" / "00")["status"] == "incomplete"


# ----------------------------------------------------------------------------- runs that collide


def _start_build(root: Path, out: Path, *extra: str) -> subprocess.Popen:
    command = [
        sys.executable,
        "-m",
        "gtrefine.cli",
        "build",
        "--root",
        str(root),
        "--seq",
        "00",
        "--out",
        str(out),
        "--quiet",
        *extra,
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        command,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def _wait(condition, timeout: float = 120.0) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


def test_two_builds_into_one_folder_one_refuses(tmp_path, drifting_root):
    out = tmp_path / "out"
    lock = out / "v2" / "00" / ".lock"
    first = _start_build(drifting_root, out, "--frames", "0:6")
    assert _wait(lambda: lock.is_file() and lock.read_text().strip() == str(first.pid)), (
        first.communicate()[0]
    )
    second = _start_build(drifting_root, out, "--frames", "0:6")
    output = second.communicate(timeout=120)[0]
    assert second.returncode == 2, output
    assert (
        "another build is running" in output
        and str(first.pid) in output
        and str(out / "v2" / "00") in output
    )
    assert first.communicate(timeout=300)[0] and first.returncode == 0
    manifest = _manifest(out / "v2" / "00")
    assert (
        manifest["status"] == "complete"
        and len(manifest["runs"]) == 1
        and manifest["runs"][0]["built"] == 6
    )


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path, mini_root, capfd):
    folder = tmp_path / "v1" / "00"
    folder.mkdir(parents=True)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (folder / ".lock").write_text(f"{dead.pid}\n")
    summary = build_sequence(mini_root, "00", tmp_path, V1, progress=False)
    assert summary.built == 6
    assert f"taking over the lock of pid {dead.pid} (no longer running)" in capfd.readouterr().err


def test_a_held_lock_refuses_in_process(tmp_path, mini_root):
    folder = tmp_path / "v1" / "00"
    folder.mkdir(parents=True)
    with BuildLock(folder):
        with pytest.raises(BuildError, match=f"another build is running .*pid {os.getpid()}"):
            build_sequence(mini_root, "00", tmp_path, V1, progress=False)


def test_workers_notice_their_parent_died():
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    assert parent_gone((socket.gethostname(), dead.pid))
    assert not parent_gone((socket.gethostname(), os.getpid()))
    assert not parent_gone(("another-host", dead.pid)) and not parent_gone(None)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_workers_stop_soon_after_the_main_process_is_killed(tmp_path, drifting_root):
    out = tmp_path / "out"
    process = _start_build(drifting_root, out, "--workers", "2")
    parts = out / "v2" / "00" / ".parts"
    assert _wait(lambda: parts.is_dir() and any(parts.glob("*.npz"))), process.communicate()[0]
    workers = [pid for pid in child_pids(process.pid)]
    assert workers
    os.kill(process.pid, signal.SIGKILL)  # the main process alone
    process.wait()
    assert _wait(lambda: not any(_alive(pid) for pid in workers), timeout=15)


# ----------------------------------------------------------------------------- errors name the
# file, no traceback


def test_pose_line_of_zeros_and_nan_are_refused_by_line(tmp_path, mini_copy):
    poses = mini_copy / "sequences" / "00" / "poses.txt"
    lines = poses.read_text().splitlines()
    for bad in (" ".join(["0"] * 12), lines[3].rsplit(" ", 1)[0] + " nan"):
        poses.write_text("\n".join(lines[:3] + [bad] + lines[4:]) + "\n")
        result = gt(
            "build",
            "--root",
            mini_copy,
            "--seq",
            "00",
            "--out",
            tmp_path / "out",
            "--variant",
            "v1",
            "--quiet",
        )
        one_line_error(result, "poses.txt:4")


@pytest.mark.parametrize("command", ["gtrefine build", "gtrefine synth", "cdmodels train-vae"])
@pytest.mark.parametrize(
    "content", [bytes(range(256)), b"a = " + b"[" * 3000 + b"]" * 3000, b"a = = 1\n"]
)
def test_bad_config_files_are_one_line_naming_them(tmp_path, mini_root, command, content):
    config = tmp_path / "bad.toml"
    config.write_bytes(content)
    if command == "gtrefine build":
        result = gt(
            "build",
            "--root",
            mini_root,
            "--seq",
            "00",
            "--out",
            tmp_path / "out",
            "--config",
            config,
            "--quiet",
        )
    elif command == "gtrefine synth":
        result = gt("synth", tmp_path / "synth", "--config", config)
    else:
        result = cd(
            "train-vae",
            "--config",
            config,
            "--data",
            tmp_path,
            "--device",
            "cpu",
            "--out",
            tmp_path / "run",
        )
    one_line_error(result, "bad.toml")
    assert len(result.output.strip().splitlines()) <= 2


def test_unwritable_out_is_one_line(tmp_path, mini_root):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        blocker / "out",
        "--variant",
        "v1",
        "--quiet",
    )
    one_line_error(result, str(blocker), "cannot create the output folder")


def test_complete_build_in_a_read_only_folder_is_not_rewritten(
    tmp_path, mini_root, v1_build, monkeypatch
):
    import gtrefine.pipeline.build as build

    before = {p: p.stat().st_mtime_ns for p in v1_build.folder.rglob("*")}
    real = os.access
    monkeypatch.setattr(
        build.os,
        "access",
        lambda path, mode: False if Path(path) == v1_build.folder else real(path, mode),
    )
    again = build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False)
    assert again.skipped == 6 and again.built == 0
    assert {p: p.stat().st_mtime_ns for p in v1_build.folder.rglob("*")} == before
    _flip(v1_build.folder / "frames" / shard_name(0, 2))
    with pytest.raises(BuildError, match="not writable.*1 damaged"):
        build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False)


def test_malformed_shard_is_refused_by_name(tmp_path):
    folder = tmp_path / "v2" / "00"
    points = pa.ListArray.from_arrays(
        pa.array([0, 4], pa.int32()), pa.array([1, 2, 3, 4], pa.float32())
    )
    table = pa.table(
        {
            "frame": pa.array([0], pa.int32()),
            "num_points": pa.array([1], pa.int32()),
            "points": points,
        }
    )
    folder.mkdir(parents=True)
    pq.write_table(table, folder / shard_name(0, 1))
    with pytest.raises(OutputError, match=f"{shard_name(0, 1)}.*4 coordinates"):
        FrameStore(folder).read(0)
    result = cd("evaluate", "--pred", folder, "--ref", folder)
    one_line_error(result, shard_name(0, 1))


def test_checkpoint_config_that_does_not_fit_its_weights_is_one_line(tmp_path, tiny_run):
    ckpt = tiny_run / "run" / "checkpoints" / "last.pt"
    for value in (8, 10**12):
        crafted = _edited_checkpoint(
            ckpt,
            tmp_path / f"edited{value}.pt",
            lambda s: s["config"]["model"].update(decoder_points=value),
        )
        result = cd(
            "eval-vae",
            "--ckpt",
            crafted,
            "--data",
            tiny_run / "gt",
            "--num-frames",
            "1",
            "--device",
            "cpu",
        )
        one_line_error(result, crafted.name)
        assert len(result.output.strip().splitlines()) <= 2


def test_verify_names_each_problem(tmp_path, v1_build):
    assert gt("verify", tmp_path / "out", "--seq", "00", "--name", "v1").exit_code == 0
    folder = v1_build.folder
    (folder / "frames" / shard_name(0, 2)).unlink()
    write_shard(folder / "frames" / shard_name(6, 8), [(6, np.zeros((0, 3), np.float32))])
    manifest = _manifest(folder)
    manifest["status"] = "running"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    result = gt("verify", tmp_path / "out", "--seq", "00", "--name", "v1")
    assert result.exit_code == 2
    for expected in (
        "status 'running'",
        f"{shard_name(0, 2)}: recorded in manifest.json but missing",
        f"{shard_name(6, 8)}: not recorded",
        "frame 6 holds no points",
        "outside the sequence",
    ):
        assert expected in result.output, (expected, result.output)


# ----------------------------------------------------------------------------- what already held
# (kept held)


def test_already_refused_inputs_stay_refused(tmp_path, mini_copy, mini_root):
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "o",
        "--frames",
        "4:99",
        "--quiet",
    )
    one_line_error(result, "--frames")
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "o",
        "--workers",
        "0",
        "--quiet",
    )
    one_line_error(result, "--workers")
    config = _write(tmp_path / "typo.toml", "[filters]\nvoxl_size = 0.1\n")
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "o",
        "--config",
        config,
        "--quiet",
    )
    one_line_error(result, "typo.toml", "voxl_size")
    velodyne = mini_copy / "sequences" / "00" / "velodyne"
    (velodyne / "000005.bin").rename(velodyne / "000009.bin")
    result = gt("build", "--root", mini_copy, "--seq", "00", "--out", tmp_path / "o", "--quiet")
    one_line_error(result, "000009.bin")
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").rglob("frames_*"))


@pytest.mark.slow
def test_sigterm_leaves_the_manifest_interrupted(tmp_path, drifting_root):
    out = tmp_path / "out"
    process = _start_build(drifting_root, out)
    parts = out / "v2" / "00" / ".parts"
    assert _wait(lambda: parts.is_dir() and any(parts.glob("*.npz"))), process.communicate()[0]
    os.kill(process.pid, signal.SIGTERM)
    process.communicate(timeout=60)
    assert process.returncode != 0
    manifest = _manifest(out / "v2" / "00")
    assert manifest["status"] == "interrupted"
    with pytest.raises(OutputError, match="was interrupted"):
        FrameStore(out / "v2" / "00")


def test_readme_dataset_query_runs(v1_build, capsys):
    """The README's Python block, run on a build (its folder and threshold substituted), prints what
    reading every frame with FrameStore says."""
    import re

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    code = re.search(
        r"```python\n(.*?)```", readme[readme.index("## Reading a build as a dataset") :], re.S
    ).group(1)
    assert '"out/gtrefine/v2/08/frames"' in code and "50_000" in code
    counts = {frame: len(points) for frame, points in FrameStore(v1_build.folder)}
    threshold = int(np.median(list(counts.values())))  # a threshold that some frames pass, not all
    dense = sorted(frame for frame, count in counts.items() if count > threshold)
    assert 0 < len(dense) < len(counts)
    code = code.replace('"out/gtrefine/v2/08/frames"', repr(str(v1_build.folder / "frames")))
    exec(code.replace("50_000", str(threshold)), {})
    assert capsys.readouterr().out.strip() == f"{len(dense)} dense frames; the first: {dense[0]}"


def test_object_array_and_truncated_npz_clouds_are_refused_by_name(tmp_path):
    np.savez(tmp_path / "objects.npz", points=np.array([object()], dtype=object))
    result = cd("evaluate", "--pred", tmp_path / "objects.npz", "--ref", tmp_path / "objects.npz")
    one_line_error(result, "objects.npz", "refused")
    assert "allow_pickle" not in result.output
    np.savez(tmp_path / "good.npz", points=np.zeros((5, 3), np.float32))
    (tmp_path / "cut.npz").write_bytes((tmp_path / "good.npz").read_bytes()[:60])
    result = cd("evaluate", "--pred", tmp_path / "cut.npz", "--ref", tmp_path / "good.npz")
    one_line_error(result, "cut.npz")


@pytest.mark.parametrize("name", ["poses.txt", "calib.txt"])
def test_binary_poses_or_calib_is_one_line_naming_it(tmp_path, mini_copy, name):
    (mini_copy / "sequences" / "00" / name).write_bytes(bytes(range(128, 256)))
    result = gt(
        "build",
        "--root",
        mini_copy,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--variant",
        "v1",
        "--quiet",
    )
    one_line_error(result, name, "not UTF-8")
    assert not (tmp_path / "out").exists()


def test_damaged_manifest_is_one_line_naming_it(tmp_path, mini_root):
    folder = tmp_path / "out" / "v1" / "00"
    folder.mkdir(parents=True)
    (folder / "manifest.json").write_bytes(bytes(range(256)))
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--variant",
        "v1",
        "--quiet",
    )
    one_line_error(result, "manifest.json", "not a valid manifest")
    with pytest.raises(OutputError, match="manifest.json"):
        FrameStore(folder)


# ============================================================================= issue #24
# Output folders are ours alone; readers check the whole record; inputs checked where they enter;
# a full disk is a user error; JSON is strict. docs/reliability.md, cases 35 onwards.


@pytest.fixture(scope="module")
def v1_reference(tmp_path_factory, mini_root) -> Path:
    """One complete v1 build of the real sample (three shards), built once for this module's
    copies."""
    out = tmp_path_factory.mktemp("v1ref")
    return build_sequence(mini_root, "00", out, V1, progress=False).folder


@pytest.fixture
def v1_copy(tmp_path, v1_reference) -> Path:
    """A writable copy of that build at ``tmp_path/out/v1/00``, as a user would copy an output
    root."""
    import shutil

    target = tmp_path / "out" / "v1" / "00"
    shutil.copytree(v1_reference, target)
    return target


def _outside(tmp_path: Path) -> Path:
    """A file outside every output folder, whose bytes must survive."""
    victim = tmp_path / "outside" / "precious.txt"
    victim.parent.mkdir(parents=True, exist_ok=True)
    victim.write_text("keep me\n")
    return victim


def _bytes_of(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


# ----------------------------------------------------------------------------- nothing through a
# link


def test_lock_file_that_is_a_link_is_refused_and_its_target_kept(tmp_path, mini_root):
    victim = _outside(tmp_path)
    folder = tmp_path / "out" / "v1" / "00"
    folder.mkdir(parents=True)
    (folder / ".lock").symlink_to(victim)
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--variant",
        "v1",
        "--quiet",
    )
    one_line_error(result, ".lock", "symbolic link")
    assert victim.read_text() == "keep me\n" and not (folder / "manifest.json").exists()


def test_pose_folder_lock_that_is_a_link_is_refused(tmp_path, mini_root):
    victim = _outside(tmp_path)
    folder = tmp_path / "out" / "poses" / "00"
    folder.mkdir(parents=True)
    (folder / ".lock").symlink_to(victim)
    result = gt("poses", "--root", mini_root, "--seq", "00", "--out", tmp_path / "out", "--quiet")
    one_line_error(result, ".lock", "symbolic link")
    assert victim.read_text() == "keep me\n" and not (folder / "poses_manifest.json").exists()


def test_parts_folder_that_is_a_link_is_refused_and_nothing_deleted(tmp_path, mini_root):
    outside = tmp_path / "outside"
    (outside / "sub").mkdir(parents=True)
    (outside / "notes.txt").write_text("mine")
    (outside / "sub" / "data.bin").write_bytes(b"\x00" * 10)
    folder = tmp_path / "out" / "v1" / "00"
    folder.mkdir(parents=True)
    (folder / ".parts").symlink_to(outside, target_is_directory=True)
    with pytest.raises(OutputError, match=r"\.parts: a symbolic link"):
        build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False)
    assert (outside / "notes.txt").read_text() == "mine" and (
        outside / "sub" / "data.bin"
    ).stat().st_size == 10


def test_frames_folder_linked_to_another_build_is_refused(tmp_path, mini_root, v1_reference):
    other = _bytes_of(v1_reference)
    folder = tmp_path / "out" / "v2" / "00"
    folder.mkdir(parents=True)
    (folder / "frames").symlink_to(v1_reference / "frames", target_is_directory=True)
    with pytest.raises(OutputError, match=r"frames: a symbolic link"):
        build_sequence(mini_root, "00", tmp_path / "out", V1.replace(variant="v2"), progress=False)
    assert _bytes_of(v1_reference) == other
    assert not (folder / "manifest.json").exists()
    result = gt("verify", tmp_path / "out", "--seq", "00", "--name", "v2")
    one_line_error(result, "frames", "symbolic link")


def test_link_inside_frames_or_parts_or_at_the_manifest_is_refused(tmp_path, mini_root, v1_copy):
    victim = _outside(tmp_path)
    for place in (
        v1_copy / "frames" / shard_name(6, 8),
        v1_copy / ".parts" / "000001.npz",
        v1_copy / "manifest.json",
    ):
        place.parent.mkdir(exist_ok=True)
        saved = place.read_bytes() if place.exists() else None
        place.unlink(missing_ok=True)
        place.symlink_to(victim)
        with pytest.raises(OutputError, match=f"{place.name}: a symbolic link"):
            build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False)
        place.unlink()
        if saved is not None:
            place.write_bytes(saved)
    assert victim.read_text() == "keep me\n"


def test_a_build_folder_below_out_that_is_a_link_is_refused(tmp_path, mini_root):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "v1").symlink_to(elsewhere, target_is_directory=True)
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--variant",
        "v1",
        "--quiet",
    )
    one_line_error(result, "v1", "symbolic link")
    assert not any(elsewhere.iterdir())


def test_out_itself_may_be_a_link_the_user_made(tmp_path, mini_root):
    (tmp_path / "disk").mkdir()
    (tmp_path / "out").symlink_to(tmp_path / "disk", target_is_directory=True)
    summary = build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False, frames="0:2")
    assert summary.built == 2 and (tmp_path / "disk" / "v1" / "00" / "manifest.json").is_file()


@pytest.mark.parametrize("name", ["poses", "quality", "Poses"])
def test_reserved_names_are_refused_as_build_names(tmp_path, mini_root, name):
    poses = tmp_path / "out" / "poses" / "00"
    poses.mkdir(parents=True)
    (poses / "config.toml").write_text("# the refinement's\n")
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--variant",
        "v1",
        "--name",
        name,
        "--quiet",
    )
    one_line_error(result, "--name", "reserved")
    assert (poses / "config.toml").read_text() == "# the refinement's\n" and not (
        poses / "manifest.json"
    ).exists()


def test_atomic_write_never_follows_a_planted_temporary_link(tmp_path):
    from gtrefine.io.atomic import atomic_write_text

    victim = _outside(tmp_path)
    target = tmp_path / "out" / "manifest.json"
    target.parent.mkdir()
    (target.parent / f".manifest.json.tmp{os.getpid()}").symlink_to(victim)
    atomic_write_text(target, "{}")
    assert target.read_text() == "{}" and victim.read_text() == "keep me\n"
    assert sorted(p.name for p in target.parent.iterdir()) == ["manifest.json"]


def test_runs_latest_that_is_a_real_folder_is_refused_and_nothing_left(tmp_path):
    from cdmodels.train import new_run_dir

    (tmp_path / "runs" / "latest").mkdir(parents=True)
    with pytest.raises(OutputError, match=r"runs/latest: not the link"):
        new_run_dir("vae", tmp_path / "runs")
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["latest"]
    assert not any((tmp_path / "runs" / "latest").iterdir())


@pytest.mark.parametrize(
    "place, resume",
    [
        ("checkpoints", False),
        ("metrics.jsonl", False),
        ("checkpoints/best.pt", False),
        ("checkpoints/last.pt", True),
    ],
)
def test_run_folder_parts_that_are_files_or_links_are_refused_before_training(
    tmp_path, place, resume
):
    from cdmodels.train import resolve_run_dir

    victim = _outside(tmp_path)
    run = tmp_path / "run"
    (run / place).parent.mkdir(parents=True, exist_ok=True)
    if place == "checkpoints":
        (run / place).write_text("a file")
        match = "checkpoints: exists and is not a folder"
    else:
        (run / place).symlink_to(victim)
        match = f"{Path(place).name}: a symbolic link"
    with pytest.raises(OutputError, match=match):
        resolve_run_dir(str(run), "vae", resume=resume)
    assert victim.read_text() == "keep me\n"


def test_synth_and_quality_folders_that_are_links_are_refused(tmp_path, v1_copy):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "synth").mkdir()
    (tmp_path / "synth" / "sequences").symlink_to(elsewhere, target_is_directory=True)
    one_line_error(gt("synth", tmp_path / "synth", "--frames", "2"), "sequences", "symbolic link")
    (tmp_path / "out" / "quality").symlink_to(elsewhere, target_is_directory=True)
    one_line_error(
        gt("quality", tmp_path / "out", "--seq", "00", "--quiet"), "quality", "symbolic link"
    )
    assert not any(elsewhere.iterdir())


# ----------------------------------------------------------------------------- readers check the
# whole record


def test_a_recorded_frame_file_deleted_is_refused_by_readers(tmp_path, mini_root):
    folder = build_sequence(mini_root, "00", tmp_path / "gt", V1, fmt="npz", progress=False).folder
    (folder / "frames" / "000003.npz").unlink()
    with pytest.raises(OutputError, match=r"000003\.npz: recorded in manifest.json but missing"):
        FrameStore(folder)
    result = cd("evaluate", "--pred", folder, "--ref", folder)
    one_line_error(result, "000003.npz", "missing")


def test_a_recorded_file_of_another_size_is_refused_without_hashing(v1_copy):
    shard = v1_copy / "frames" / shard_name(2, 4)
    shard.write_bytes(shard.read_bytes() + b"\x00")
    with pytest.raises(
        OutputError, match=rf"{shard_name(2, 4)}: damaged .*bytes, manifest.json records"
    ):
        FrameStore(v1_copy)


def test_a_manifest_hand_set_to_complete_is_refused(v1_copy):
    manifest = _manifest(v1_copy)
    # a build killed after its first shard: the manifest records one shard, and says no frames done
    for key in (f"frames/{shard_name(2, 4)}", f"frames/{shard_name(4, 6)}"):
        (v1_copy / key).unlink()
        del manifest["files"][key]
    manifest["frames"] = {"done": [[0, 6]], "done_count": 6, "failed": {}}
    (v1_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        OutputError, match=r"says 'complete' with 6 frames, but its frame files hold 2"
    ):
        FrameStore(v1_copy)
    assert len(FrameStore(v1_copy, allow_partial=True)) == 2
    manifest["frames"] = {"done": [], "done_count": 0, "failed": {}}
    (v1_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(OutputError, match=r"says 'complete' with 0 frames"):
        FrameStore(v1_copy)


def test_an_unrecorded_frame_file_copied_in_is_refused(v1_copy, tmp_path):
    write_shard(v1_copy / "frames" / shard_name(6, 8), [(6, np.zeros((3, 3), np.float32))])
    with pytest.raises(OutputError, match=rf"{shard_name(6, 8)}: not recorded in manifest.json"):
        FrameStore(v1_copy)


def test_quality_root_of_other_scans_is_refused(tmp_path, v1_copy, mini_copy):
    velodyne = mini_copy / "sequences" / "00" / "velodyne"
    (velodyne / "000005.bin").write_bytes(
        (velodyne / "000005.bin").read_bytes()[:-16]
    )  # same count, other scans
    result = gt("quality", tmp_path / "out", "--seq", "00", "--root", mini_copy, "--quiet")
    one_line_error(result, str(v1_copy), "other scans")
    (velodyne / "000006.bin").write_bytes((velodyne / "000004.bin").read_bytes())  # one scan more
    poses = mini_copy / "sequences" / "00" / "poses.txt"
    poses.write_text(poses.read_text() + poses.read_text().splitlines()[-1] + "\n")
    result = gt("quality", tmp_path / "out", "--seq", "00", "--root", mini_copy, "--quiet")
    one_line_error(result, "6 scans", "holds 7")


def test_score_root_of_a_longer_sequence_is_one_line(tmp_path, drifting_root):
    from gtrefine.synth import SynthConfig, synthesize

    build_sequence(drifting_root, "00", tmp_path / "out", V1, frames="0:2", progress=False)
    longer = tmp_path / "longer"
    synthesize(longer, "00", frames=18, seed=0, config=SynthConfig(azimuth_steps=200))
    result = gt("score", tmp_path / "out", "--root", longer, "--seq", "00")
    one_line_error(result, "16 scans", "holds 18")


def test_moved_and_copied_roots_read_their_own_files(tmp_path, v1_reference):
    import shutil

    from gtrefine.io.registration_log import REGISTRATION_LOG_NAME, log_table, pointer_of_build

    original = tmp_path / "original"
    shutil.copytree(v1_reference, original / "v3" / "00")
    log = original / "poses" / "00" / REGISTRATION_LOG_NAME
    log.parent.mkdir(parents=True)
    pq.write_table(log_table("00", "graph", [], None), log)
    manifest = _manifest(original / "v3" / "00")
    for recorded in (
        "poses/00/" + REGISTRATION_LOG_NAME,
        str(log.resolve()),
    ):  # new: relative; old: absolute
        manifest["inputs"]["registration_log"] = recorded
        (original / "v3" / "00" / "manifest.json").write_text(json.dumps(manifest))
        copy = tmp_path / f"copy{len(recorded)}"
        shutil.copytree(original, copy)
        assert pointer_of_build(copy / "v3" / "00") == copy / "poses" / "00" / REGISTRATION_LOG_NAME
        result = gt("inspect", copy, "--seq", "00", "--variant", "v3")
        assert result.exit_code == 0 and str(copy / "poses") in result.output, result.output


# ----------------------------------------------------------------------------- inputs checked where
# they enter


def _set_calib(root: Path, key: str, values: list[float]) -> Path:
    calib = root / "sequences" / "00" / "calib.txt"
    lines = [
        f"{key}: " + " ".join(f"{v:g}" for v in values) if line.startswith(f"{key}:") else line
        for line in calib.read_text().splitlines()
    ]
    calib.write_text("\n".join(lines) + "\n")
    return calib


@pytest.mark.parametrize(
    "key, values, why",
    [
        (
            "Tr",
            [2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 2, 0],
            "'Tr' is not a rigid transform",
        ),  # rotation x 2
        ("Tr", [0] * 12, "'Tr' is not a rigid transform"),  # singular
        (
            "Tr",
            [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, -1, 0],
            "'Tr' is not a rigid transform",
        ),  # a reflection
        ("P2", [0] * 12, "'P2' is not a camera projection"),
        (
            "P2",
            [700, 0, 600, 0, 0, 700, 180, 0, 0, 0, 0, 0],
            "'P2' is not a camera projection",
        ),  # rank 2
    ],
)
def test_calibration_that_is_not_rigid_or_not_a_projection_is_named(
    tmp_path, mini_copy, key, values, why
):
    _set_calib(mini_copy, key, values)
    result = gt(
        "build",
        "--root",
        mini_copy,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--variant",
        "v1",
        "--quiet",
    )
    one_line_error(result, "calib.txt", why)
    assert not (tmp_path / "out").exists()


def test_a_scan_that_is_a_named_pipe_is_refused_without_blocking(tmp_path, mini_copy):
    scan = mini_copy / "sequences" / "00" / "velodyne" / "000002.bin"
    scan.unlink()
    os.mkfifo(scan)
    previous = signal.signal(signal.SIGALRM, lambda *a: pytest.fail("blocked on the named pipe"))
    signal.alarm(60)
    try:
        result = gt(
            "build",
            "--root",
            mini_copy,
            "--seq",
            "00",
            "--out",
            tmp_path / "out",
            "--variant",
            "v1",
            "--quiet",
        )
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    one_line_error(result, "000002.bin", "not a regular file")


def test_folder_scans_of_the_same_number_are_refused(tmp_path, mini_root):
    folder = tmp_path / "rec" / "drive"
    folder.mkdir(parents=True)
    for index in range(3):
        (folder / f"{index:06d}.bin").write_bytes(
            (mini_root / "sequences" / "00" / "velodyne" / f"{index:06d}.bin").read_bytes()
        )
    (folder / "1.bin").write_bytes((folder / "000001.bin").read_bytes())
    result = gt(
        "poses",
        "--root",
        tmp_path / "rec",
        "--dataset",
        "folder",
        "--seq",
        "drive",
        "--out",
        tmp_path / "out",
        "--quiet",
    )
    one_line_error(result, "000001.bin", "1.bin", "number 1")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "command, seq", [("build", "²"), ("poses", "Fahrt ü 1"), ("build", "Fahrt ü 1")]
)
def test_sequence_names_are_checked_before_any_work(tmp_path, mini_root, command, seq):
    dataset = "semantickitti" if seq == "²" else "folder"
    (tmp_path / "rec" / seq).mkdir(parents=True)
    result = gt(
        command,
        "--root",
        tmp_path / "rec" if dataset == "folder" else mini_root,
        "--dataset",
        dataset,
        "--seq",
        seq,
        "--out",
        tmp_path / "out",
        "--quiet",
    )
    one_line_error(result, repr(seq))
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "args, option",
    [
        (["--drift", "nan"], "--drift"),
        (["--drift", "inf"], "--drift"),
        (["--speed", "inf"], "--speed"),
        (["--speed", "nan"], "--speed"),
        (["--speed", "0"], "--speed"),
    ],
)
def test_synth_options_are_finite_and_in_range_before_any_work(tmp_path, args, option):
    result = gt("synth", tmp_path / "synth", "--frames", "2", *args)
    one_line_error(result, option)
    assert not (tmp_path / "synth").exists()


def test_synth_settings_of_a_config_file_are_finite_and_in_range(tmp_path):
    for text, key in (
        ("speed = 1e9\n", "speed"),
        ("drift = nan\n", "drift"),
        ("sensor_height = inf\n", "sensor_height"),
    ):
        config = _write(tmp_path / "s.toml", text)
        one_line_error(gt("synth", tmp_path / "synth", "--frames", "2", "--config", config), key)
    assert not (tmp_path / "synth").exists()


@pytest.mark.parametrize(
    "args, option",
    [
        (["eval-vae", "--ckpt", "x.pt", "--data", ".", "--num-frames", "0"], "--num-frames"),
        (
            [
                "eval-teacher",
                "--ckpt",
                "x.pt",
                "--data",
                ".",
                "--root",
                ".",
                "--gt",
                "v1",
                "--scaffold",
                "scan",
                "--num-frames",
                "1",
                "--steps",
                "0",
            ],
            "--steps",
        ),
        (
            ["complete", "--ckpt", "x.pt", "--scan", "s.bin", "--out", "c.ply", "--points", "0"],
            "--points",
        ),
        (
            ["complete", "--ckpt", "x.pt", "--scan", "s.bin", "--out", "c.ply", "--frame", "-1"],
            "--frame",
        ),
    ],
)
def test_cdmodels_counts_are_checked_before_any_work(tmp_path, monkeypatch, args, option):
    monkeypatch.chdir(tmp_path)
    result = cd(*args)
    one_line_error(result, option)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("old", ["0", "²", "nan"])
def test_the_old_frames_spelling_is_checked_too(tmp_path, monkeypatch, old):
    monkeypatch.chdir(tmp_path)
    result = cd("eval-vae", "--ckpt", "x.pt", "--data", ".", "--frames", old)
    assert (
        result.exit_code == 2 and "Traceback" not in result.output and "--frames" in result.output
    ), result.output
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "args, option",
    [
        (
            ["score", "OUT", "--root", "R", "--seq", "00", "--ghost-distance", "inf"],
            "--ghost-distance",
        ),
        (["quality", "OUT", "--seq", "00", "--radius", "nan"], "--radius"),
        (["quality", "OUT", "--seq", "00", "--min-neighbors", "0"], "--min-neighbors"),
        (["render", "OUT", "--seq", "00", "--frame", "-1"], "--frame"),
        (["build", "--root", "R", "--seq", "00", "--workers", "0"], "--workers"),
    ],
)
def test_gtrefine_numeric_options_are_checked_before_any_work(tmp_path, args, option):
    (tmp_path / "OUT").mkdir()
    (tmp_path / "R").mkdir()
    args = [str(tmp_path / a) if a in ("OUT", "R") else a for a in args]
    result = gt(*args)
    one_line_error(result, option)
    assert not any((tmp_path / "OUT").iterdir())


def test_output_files_that_cannot_be_written_are_refused_before_any_work(tmp_path, v1_copy):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = cd(
        "complete",
        "--ckpt",
        tmp_path / "x.pt",
        "--scan",
        tmp_path / "s.bin",
        "--out",
        blocker / "c.ply",
    )
    one_line_error(result, "--out", "cannot create")
    result = gt(
        "render",
        tmp_path / "out",
        "--seq",
        "00",
        "--frame",
        "0",
        "--names",
        "v1",
        "--png",
        blocker / "b.png",
    )
    one_line_error(result, "--png", "cannot create")


def test_a_sequence_listed_twice_is_refused(tmp_path):
    from cdmodels.data import FrameIndex
    from gtrefine.errors import ConfigError

    (tmp_path / "v1" / "00").mkdir(parents=True)
    with pytest.raises(ConfigError, match="data.train_sequences lists 00 more than once"):
        FrameIndex(tmp_path, "v1", ("00", "00"), "train")


# ----------------------------------------------------------------------------- full disk, memory,
# orphans


def _full_disk_for(monkeypatch, module, pattern: str) -> None:
    """Writes through ``module.open_no_follow`` of files whose name matches ``pattern`` go to
    /dev/full,
    which answers every write with ENOSPC, as a full disk does."""
    import re

    real = module.open_no_follow

    def opener(path, flags, *args, **kwargs):
        fd = real(path, flags, *args, **kwargs)
        if re.search(pattern, Path(path).name):
            os.close(fd)
            return os.open("/dev/full", os.O_WRONLY)
        return fd

    monkeypatch.setattr(module, "open_no_follow", opener)


def test_full_disk_in_a_build_is_one_line_and_the_manifest_failed(tmp_path, mini_root, monkeypatch):
    import gtrefine.io.atomic as atomic

    _full_disk_for(monkeypatch, atomic, r"^\.frames_000002")
    result = gt(
        "build",
        "--root",
        mini_root,
        "--seq",
        "00",
        "--out",
        tmp_path / "out",
        "--variant",
        "v1",
        "--quiet",
        "--config",
        _write(tmp_path / "c.toml", "[window]\nhalf_window = 1\n[output]\nframes_per_shard = 2\n"),
    )
    one_line_error(result, shard_name(2, 4), "No space left on device")
    folder = tmp_path / "out" / "v1" / "00"
    assert _manifest(folder)["status"] == "failed" and not list(folder.rglob("*.tmp*"))


def test_full_disk_in_poses_is_one_line_and_the_manifest_failed(tmp_path, mini_root, monkeypatch):
    import gtrefine.io.atomic as atomic

    _full_disk_for(monkeypatch, atomic, r"registration_log\.parquet")
    result = gt("poses", "--root", mini_root, "--seq", "00", "--out", tmp_path / "out", "--quiet")
    one_line_error(result, "registration_log.parquet", "No space left on device")
    folder = tmp_path / "out" / "poses" / "00"
    manifest = json.loads((folder / "poses_manifest.json").read_text())
    assert manifest["status"] == "failed" and "No space" in manifest["error"]
    assert not list(folder.glob(".*tmp*"))


def test_full_disk_in_synth_is_one_line_and_leaves_nothing(tmp_path, monkeypatch):
    import gtrefine.io.atomic as atomic

    _full_disk_for(monkeypatch, atomic, r"^000001\.bin$")
    result = gt("synth", tmp_path / "synth", "--frames", "3", "--threads", "1")
    one_line_error(result, "000001.bin", "No space left on device")
    assert not list((tmp_path / "synth" / "sequences").iterdir())


def test_full_disk_in_a_checkpoint_save_is_one_line_and_leaves_no_temporary(tmp_path, monkeypatch):
    import gtrefine.io.atomic as atomic
    from cdmodels.train import save_checkpoint

    path = tmp_path / "run" / "checkpoints" / "last.pt"
    save_checkpoint(path, {"format": 1, "step": 1})
    _full_disk_for(monkeypatch, atomic, r"last\.pt")
    with pytest.raises(OutputError, match=r"last\.pt: cannot write it: No space left") as info:
        save_checkpoint(path, {"format": 1, "step": 2, "weights": torch.zeros(1000)})
    assert "RuntimeError" not in str(info.value)
    assert torch.load(path, weights_only=True)["step"] == 1
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]


def test_file_size_limit_is_a_full_disk_naming_the_file(tmp_path):
    import resource

    from gtrefine.io.atomic import atomic_write_bytes

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, hard))
    try:
        with pytest.raises(OutputError, match=r"big\.bin: cannot write it: File too large"):
            atomic_write_bytes(tmp_path / "big.bin", b"\x00" * 100_000)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    assert not list(tmp_path.iterdir())


def test_out_of_memory_while_merging_is_one_line_naming_the_shard(tmp_path, v1_copy, monkeypatch):
    from gtrefine.io.safe import read_parquet

    class Starved:
        def __init__(self, path):
            pass

        def read(self, **kwargs):
            raise MemoryError

    monkeypatch.setattr(pq, "ParquetFile", Starved)
    with pytest.raises(MemoryError, match=rf"{shard_name(0, 2)}: out of memory while reading it"):
        read_parquet(v1_copy / "frames" / shard_name(0, 2))


def test_reading_a_shard_under_an_address_space_limit_does_not_hang(tmp_path, v1_copy):
    script = (
        "import resource, sys\n"
        "import pyarrow.parquet\n"
        "from gtrefine.io.safe import read_parquet\n"
        "soft, hard = resource.getrlimit(resource.RLIMIT_AS)\n"
        "used = int(open('/proc/self/statm').read().split()[0]) * resource.getpagesize()\n"
        "resource.setrlimit(resource.RLIMIT_AS, (used + 64 * 2**20, hard))\n"
        f"print(read_parquet({str(v1_copy / 'frames' / shard_name(0, 2))!r}).num_rows)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    # it reads, or (with less memory) refuses in one line naming the shard; it never waits forever
    assert (
        done.returncode == 0 and done.stdout.strip() == "2"
    ) or "out of memory while reading" in done.stderr, done.stderr[-2000:]


def test_a_worker_ends_soon_after_its_main_process_dies_even_when_idle(tmp_path):
    parent = subprocess.Popen(["sleep", "30"])
    script = (
        "import socket, sys, time\nfrom gtrefine.pipeline.runners import watch_parent\n"
        f"watch_parent((socket.gethostname(), {parent.pid}), 0.05)\ntime.sleep(30)\n"
    )
    worker = subprocess.Popen(
        [sys.executable, "-c", script], env={**os.environ, "PYTHONPATH": str(REPO)}
    )
    time.sleep(1.0)
    assert worker.poll() is None  # alive while its parent is
    parent.kill()
    parent.wait()
    assert worker.wait(timeout=10) == 1


# ----------------------------------------------------------------------------- strict JSON,
# tracebacks made one line


def test_json_has_no_nan_tokens_and_says_why_a_value_is_null():
    from gtrefine.io.atomic import json_text

    def refuse(token):
        raise ValueError(token)

    text = json_text({"chamfer": {"mean": float("nan"), "std": float("inf")}, "frames": 0})
    parsed = json.loads(text, parse_constant=refuse)
    assert parsed["chamfer"] == {"mean": None, "std": None}
    assert set(parsed["null_reasons"]) == {"chamfer.mean", "chamfer.std"}


@pytest.mark.parametrize(
    "points",
    [
        pa.array([["1 2 3"]], pa.list_(pa.string())),
        pa.array([[[1.0, 2.0, 3.0]]], pa.list_(pa.list_(pa.float32()))),
        None,
    ],
)
def test_frames_parquet_of_another_schema_is_one_line(tmp_path, points):
    folder = tmp_path / "gt" / "v1" / "00"
    (folder / "frames").mkdir(parents=True)
    columns = {"frame": pa.array([0], pa.int32()), "num_points": pa.array([1], pa.int32())}
    if points is not None:
        columns["points"] = points
    pq.write_table(pa.table(columns), folder / "frames" / shard_name(0, 1))
    one_line_error(cd("evaluate", "--pred", folder, "--ref", folder), shard_name(0, 1), "points")
    one_line_error(
        gt("render", tmp_path / "gt", "--seq", "00", "--frame", "0", "--names", "v1"),
        shard_name(0, 1),
    )


@pytest.mark.parametrize("content", ["not json {", "[1, 2]"])
def test_inspect_on_a_manifest_that_is_not_an_object_is_one_line(tmp_path, v1_copy, content):
    (v1_copy / "manifest.json").write_text(content)
    one_line_error(
        gt("inspect", tmp_path / "out", "--seq", "00", "--variant", "v1"), "manifest.json"
    )


def test_inspect_on_truncated_logs_is_one_line(tmp_path, v1_copy):
    log = v1_copy / "icp_log.parquet"
    log.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    one_line_error(
        gt("inspect", tmp_path / "out", "--seq", "00", "--variant", "v1"), "icp_log.parquet"
    )
    manifest = _manifest(v1_copy)
    manifest["inputs"]["registration_log"] = "poses/00/registration_log.parquet"
    (v1_copy / "manifest.json").write_text(json.dumps(manifest))
    (tmp_path / "out" / "poses" / "00").mkdir(parents=True)
    (tmp_path / "out" / "poses" / "00" / "registration_log.parquet").write_bytes(b"PAR1\x00\x00")
    one_line_error(
        gt("inspect", tmp_path / "out", "--seq", "00", "--variant", "v1"),
        "registration_log.parquet",
    )


@pytest.mark.parametrize("names", [",", " , ", ""])
def test_render_and_quality_names_that_name_nothing_are_one_line(tmp_path, v1_copy, names):
    one_line_error(
        gt("render", tmp_path / "out", "--seq", "00", "--frame", "0", "--name", names), "--name"
    )
    one_line_error(
        gt("quality", tmp_path / "out", "--seq", "00", "--name", names, "--quiet"), "--name"
    )
