"""The fault corpus (issue #13): damaged, partial or hostile input is refused by name, or rebuilt, and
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

from cdmodels.cli import main as cd_main
from gtrefine.cli import main as gt_main
from gtrefine.config import GtConfig, OutputConfig, WindowConfig
from gtrefine.errors import BuildError, OutputError
from gtrefine.io.lock import BuildLock
from gtrefine.io.shards import FrameStore, shard_name, write_shard
from gtrefine.pipeline.build import build_sequence, parent_gone
from conftest import child_pids

REPO = Path(__file__).resolve().parents[1]
V1 = GtConfig(variant="v1", window=WindowConfig(half_window=1), output=OutputConfig(frames_per_shard=2))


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
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*.parquet"))
            if ".parts" not in p.parts}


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
        shard_name(0, 2), shard_name(2, 4), shard_name(4, 6)]
    assert {p.name for p in folder.iterdir()} >= {"frames", "manifest.json", "config.toml", "icp_log.parquet"}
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


# ----------------------------------------------------------------------------- security: names are never paths

@pytest.mark.parametrize("name", ["../../x", "/abs/path", "a/b", "..", ".hidden"])
def test_name_that_is_a_path_is_refused(tmp_path, mini_root, name):
    result = gt("build", "--root", mini_root, "--seq", "00", "--out", tmp_path / "out", "--name", name,
                "--variant", "v1", "--quiet")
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
    crafted = _edited_checkpoint(data / "runs" / "v1" / "checkpoints" / "last.pt", tmp_path / "evil.pt",
                                 lambda s: s["config"]["data"].update(variant="x/../../outside/T2ESCAPE"))
    out = tmp_path / "deep" / "er" / "t2"
    result = cd("table2", "--ckpt", crafted, "--ckpt", data / "runs" / "v2" / "checkpoints" / "last.pt",
                "--data", data / "gt", "--root", data / "kitti", "--seq", "08", "--frames", "1",
                "--device", "cpu", "--out", out)
    one_line_error(result, "evil.pt", "data.variant")
    assert not list(tmp_path.rglob("*T2ESCAPE*"))


def test_checkpoint_cannot_choose_the_sonata_file(tmp_path, teacher_runs):
    crafted = _edited_checkpoint(teacher_runs / "runs" / "v1" / "checkpoints" / "last.pt", tmp_path / "sonata.pt",
                                 lambda s: s["config"]["encoder"].update(name="sonata", sonata_checkpoint="/etc/passwd"))
    result = cd("eval-teacher", "--ckpt", crafted, "--data", teacher_runs / "gt", "--root", teacher_runs / "kitti",
                "--gt", "v1", "--scaffold", "target", "--frames", "1", "--device", "cpu")
    one_line_error(result, "sonata.pt", "/etc/passwd", "--sonata-checkpoint")


class _Payload:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_pickled_checkpoint_is_refused_without_suggesting_unsafe_loading(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save({"format": 1, "model": _Payload()}, tmp_path / "evil.pt")
    result = cd("complete", "--ckpt", tmp_path / "evil.pt", "--scan", tmp_path / "scan.bin", "--out", tmp_path / "c.ply")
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
    reference = build_sequence(mini_root, "00", tmp_path / "reference", config, progress=False).folder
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
    result = gt("build", "--root", mini_root, "--seq", "00", "--out", out, "--variant", variant, "--quiet",
                "--config", _write(tmp_path / "s.toml", "[window]\nhalf_window = 1\n[output]\nframes_per_shard = 2\n"))
    assert result.exit_code == 0, result.output
    assert f"{damaged.name}: damaged" in result.output and "2 frames built, 4 already there" in result.output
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

    monkeypatch.setattr(build, "make_runner", lambda *a: lambda f, tasks: (_ for _ in ()).throw(RuntimeError("gone")))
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
    config = _write(tmp_path / "tiny.toml", "[data]\nvariant = \"v1\"\ntrain_sequences = [\"00\"]\nval_sequences = [\"00\"]\n"
                    "num_points = 64\nnum_workers = 0\n[model]\nencoder_widths = [8]\nnum_tokens = 2\nlatent_dim = 2\n"
                    "ffn_hidden = 16\ndecoder_points = 16\ndecoder_blocks = 1\n[train]\nepochs = 1\nwarmup_epochs = 0\nbatch_size = 2\n")
    result = cd("train-vae", "--config", config, "--data", tmp_path / "gt", "--device", "cpu", "--out", tmp_path / "run")
    one_line_error(result, str(folder), "interrupted", "4 of 6 frames", "--allow-partial")
    assert not (tmp_path / "run" / "checkpoints").exists()
    # SIGKILL leaves "running": readers refuse that too
    manifest["status"] = "running"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(OutputError, match="still running, or was killed"):
        FrameStore(folder)
    assert len(FrameStore(folder, allow_partial=True)) == 4


# ----------------------------------------------------------------------------- settings that produce nothing

@pytest.mark.parametrize("text, key", [
    ("[filters]\nvoxel_size = inf\n", "voxel_size"),
    ("[filters]\nvoxel_size = -1.0\n", "voxel_size"),
    ("[output]\nframes_per_shard = 1000001\n", "frames_per_shard"),
    ("[output]\nframes_per_shard = 0\n", "frames_per_shard"),
])
def test_settings_that_would_build_nothing_are_refused(tmp_path, mini_root, text, key):
    config = _write(tmp_path / "bad.toml", text)
    result = gt("build", "--root", mini_root, "--seq", "00", "--out", tmp_path / "out", "--config", config, "--quiet")
    one_line_error(result, "bad.toml", key)
    assert not (tmp_path / "out").exists()


def test_empty_scans_warn_by_name_and_empty_frames_fail(tmp_path, mini_copy):
    for index in range(6):
        (mini_copy / "sequences" / "00" / "velodyne" / f"{index:06d}.bin").write_bytes(b"")
    result = gt("build", "--root", mini_copy, "--seq", "00", "--out", tmp_path / "out", "--variant", "v1", "--quiet")
    assert result.exit_code == 1, result.output
    assert "000003.bin: an empty scan" in result.output
    assert "0 frames built" in result.output and "6 failed" in result.output and "no points left" in result.output
    assert _manifest(tmp_path / "out" / "v1" / "00")["status"] == "incomplete"


# ----------------------------------------------------------------------------- runs that collide

def _start_build(root: Path, out: Path, *extra: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "gtrefine.cli", "build", "--root", str(root), "--seq", "00", "--out", str(out),
               "--quiet", *extra]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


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
    assert _wait(lambda: lock.is_file() and lock.read_text().strip() == str(first.pid)), first.communicate()[0]
    second = _start_build(drifting_root, out, "--frames", "0:6")
    output = second.communicate(timeout=120)[0]
    assert second.returncode == 2, output
    assert "another build is running" in output and str(first.pid) in output and str(out / "v2" / "00") in output
    assert first.communicate(timeout=300)[0] and first.returncode == 0
    manifest = _manifest(out / "v2" / "00")
    assert manifest["status"] == "complete" and len(manifest["runs"]) == 1 and manifest["runs"][0]["built"] == 6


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


# ----------------------------------------------------------------------------- errors name the file, no traceback

def test_pose_line_of_zeros_and_nan_are_refused_by_line(tmp_path, mini_copy):
    poses = mini_copy / "sequences" / "00" / "poses.txt"
    lines = poses.read_text().splitlines()
    for bad in (" ".join(["0"] * 12), lines[3].rsplit(" ", 1)[0] + " nan"):
        poses.write_text("\n".join(lines[:3] + [bad] + lines[4:]) + "\n")
        result = gt("build", "--root", mini_copy, "--seq", "00", "--out", tmp_path / "out", "--variant", "v1", "--quiet")
        one_line_error(result, "poses.txt:4")


@pytest.mark.parametrize("command", ["gtrefine build", "gtrefine synth", "cdmodels train-vae"])
@pytest.mark.parametrize("content", [bytes(range(256)), b"a = " + b"[" * 3000 + b"]" * 3000, b"a = = 1\n"])
def test_bad_config_files_are_one_line_naming_them(tmp_path, mini_root, command, content):
    config = tmp_path / "bad.toml"
    config.write_bytes(content)
    if command == "gtrefine build":
        result = gt("build", "--root", mini_root, "--seq", "00", "--out", tmp_path / "out", "--config", config, "--quiet")
    elif command == "gtrefine synth":
        result = gt("synth", tmp_path / "synth", "--config", config)
    else:
        result = cd("train-vae", "--config", config, "--data", tmp_path, "--device", "cpu", "--out", tmp_path / "run")
    one_line_error(result, "bad.toml")
    assert len(result.output.strip().splitlines()) <= 2


def test_unwritable_out_is_one_line(tmp_path, mini_root):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = gt("build", "--root", mini_root, "--seq", "00", "--out", blocker / "out", "--variant", "v1", "--quiet")
    one_line_error(result, str(blocker), "cannot create the output folder")


def test_complete_build_in_a_read_only_folder_is_not_rewritten(tmp_path, mini_root, v1_build, monkeypatch):
    import gtrefine.pipeline.build as build

    before = {p: p.stat().st_mtime_ns for p in v1_build.folder.rglob("*")}
    real = os.access
    monkeypatch.setattr(build.os, "access", lambda path, mode: False if Path(path) == v1_build.folder else real(path, mode))
    again = build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False)
    assert again.skipped == 6 and again.built == 0
    assert {p: p.stat().st_mtime_ns for p in v1_build.folder.rglob("*")} == before
    _flip(v1_build.folder / "frames" / shard_name(0, 2))
    with pytest.raises(BuildError, match="not writable.*1 damaged"):
        build_sequence(mini_root, "00", tmp_path / "out", V1, progress=False)


def test_malformed_shard_is_refused_by_name(tmp_path):
    folder = tmp_path / "v2" / "00"
    points = pa.ListArray.from_arrays(pa.array([0, 4], pa.int32()), pa.array([1, 2, 3, 4], pa.float32()))
    table = pa.table({"frame": pa.array([0], pa.int32()), "num_points": pa.array([1], pa.int32()), "points": points})
    folder.mkdir(parents=True)
    pq.write_table(table, folder / shard_name(0, 1))
    with pytest.raises(OutputError, match=f"{shard_name(0, 1)}.*4 coordinates"):
        FrameStore(folder).read(0)
    result = cd("evaluate", "--pred", folder, "--ref", folder)
    one_line_error(result, shard_name(0, 1))


def test_checkpoint_config_that_does_not_fit_its_weights_is_one_line(tmp_path, tiny_run):
    ckpt = tiny_run / "run" / "checkpoints" / "last.pt"
    for value in (8, 10**12):
        crafted = _edited_checkpoint(ckpt, tmp_path / f"edited{value}.pt",
                                     lambda s: s["config"]["model"].update(decoder_points=value))
        result = cd("eval-vae", "--ckpt", crafted, "--data", tiny_run / "gt", "--frames", "1", "--device", "cpu")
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
    for expected in ("status 'running'", f"{shard_name(0, 2)}: recorded in manifest.json but missing",
                     f"{shard_name(6, 8)}: not recorded", "frame 6 holds no points", "outside the sequence"):
        assert expected in result.output, (expected, result.output)


# ----------------------------------------------------------------------------- what already held (kept held)

def test_already_refused_inputs_stay_refused(tmp_path, mini_copy, mini_root):
    result = gt("build", "--root", mini_root, "--seq", "00", "--out", tmp_path / "o", "--frames", "4:99", "--quiet")
    one_line_error(result, "--frames")
    result = gt("build", "--root", mini_root, "--seq", "00", "--out", tmp_path / "o", "--workers", "0", "--quiet")
    one_line_error(result, "--workers")
    config = _write(tmp_path / "typo.toml", "[filters]\nvoxl_size = 0.1\n")
    result = gt("build", "--root", mini_root, "--seq", "00", "--out", tmp_path / "o", "--config", config, "--quiet")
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
    code = re.search(r"```python\n(.*?)```", readme[readme.index("## Reading a build as a dataset"):], re.S).group(1)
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
    result = gt("build", "--root", mini_copy, "--seq", "00", "--out", tmp_path / "out", "--variant", "v1", "--quiet")
    one_line_error(result, name, "not UTF-8")
    assert not (tmp_path / "out").exists()


def test_damaged_manifest_is_one_line_naming_it(tmp_path, mini_root):
    folder = tmp_path / "out" / "v1" / "00"
    folder.mkdir(parents=True)
    (folder / "manifest.json").write_bytes(bytes(range(256)))
    result = gt("build", "--root", mini_root, "--seq", "00", "--out", tmp_path / "out", "--variant", "v1", "--quiet")
    one_line_error(result, "manifest.json", "not a valid manifest")
    with pytest.raises(OutputError, match="manifest.json"):
        FrameStore(folder)
