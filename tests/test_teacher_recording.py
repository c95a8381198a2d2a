"""cdmodels complete --rrd and eval-teacher --rrd: the recordings, read back with Rerun's dataframe
API, hold each cloud as its own entity and the frame's metrics, equal to PLY and Parquet."""

from __future__ import annotations

import re
import sys

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cdmodels.cli import main

CLOUDS = ("scan", "scaffold", "noised_scaffold", "completion", "reference")


def rows_of(path, entity: str, component: str) -> dict[int, list]:
    rr = pytest.importorskip("rerun")
    table = (
        rr.chunk.RrdReader(path)
        .stream()
        .collect()
        .reader(index="frame", contents=entity)
        .to_arrow_table()
    )
    values = table.column(f"{entity}:{component}").to_pylist()
    return {int(f): v for f, v in zip(table.column("frame").to_pylist(), values) if v is not None}


def test_complete_records_each_cloud_and_its_scores(teacher_runs, tmp_path):
    pytest.importorskip("rerun")
    import open3d

    ckpt = teacher_runs / "runs" / "v2" / "checkpoints" / "best.pt"
    scan = teacher_runs / "kitti" / "sequences" / "00" / "velodyne" / "000001.bin"
    out, rrd = tmp_path / "done.ply", tmp_path / "done.rrd"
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
            "--frame",
            "1",
            "--rrd",
            str(rrd),
            "--target",
            str(teacher_runs / "gt" / "v2" / "00"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert f"wrote {rrd}" in result.output
    counts = {
        name: len(rows_of(rrd, f"/completion/{name}", "Points3D:positions")[1]) for name in CLOUDS
    }
    written = np.asarray(open3d.io.read_point_cloud(str(out)).points, np.float32)
    completion = rows_of(rrd, "/completion/completion", "Points3D:positions")[1]
    np.testing.assert_array_equal(np.array(completion, np.float32), written)
    in_range = int(re.search(r"([\d,]+) in range", result.output)[1].replace(",", ""))
    scaffold = int(re.search(r"scaffold ([\d,]+) points", result.output)[1].replace(",", ""))
    assert (
        counts["scan"] == in_range
        and counts["scaffold"] == scaffold
        and counts["noised_scaffold"] == 1500
    )
    printed = float(re.search(r"completion ([\d.e+-]+) m²", result.output)[1])
    recorded = rows_of(rrd, "/metrics/completion/squared_cd", "Scalars:scalars")[1][0]
    assert recorded == pytest.approx(printed, rel=1e-3)


def test_eval_teacher_records_every_frame_with_the_tables_metrics(teacher_runs, tmp_path):
    pytest.importorskip("rerun")
    ckpt = teacher_runs / "runs" / "v2" / "checkpoints" / "best.pt"
    parquet, rrd = tmp_path / "frames.parquet", tmp_path / "eval.rrd"
    result = CliRunner().invoke(
        main,
        [
            "eval-teacher",
            "--ckpt",
            str(ckpt),
            "--data",
            str(teacher_runs / "gt"),
            "--root",
            str(teacher_runs / "kitti"),
            "--gt",
            "v1",
            "--seq",
            "08",
            "--scaffold",
            "scan",
            "--frames",
            "2",
            "--device",
            "cpu",
            "--out",
            str(parquet),
            "--rrd",
            str(rrd),
        ],
    )
    assert result.exit_code == 0, result.output
    table = pq.read_table(parquet)
    for name in ("completion", "noised_scaffold", "scaffold"):
        rows = table.filter(pc.equal(table.column("cloud"), name)).to_pylist()
        recorded = rows_of(rrd, f"/metrics/{name}/squared_cd", "Scalars:scalars")
        assert {f: v[0] for f, v in recorded.items()} == {r["frame"]: r["squared_cd"] for r in rows}
        positions = rows_of(rrd, f"/completion/{name}", "Points3D:positions")
        assert {f: len(p) for f, p in positions.items()} == {r["frame"]: r["points"] for r in rows}
    references = rows_of(rrd, "/completion/reference", "Points3D:positions")
    assert {f: len(p) for f, p in references.items()} == {
        r["frame"]: r["reference_points"] for r in table.to_pylist()
    }


def test_without_rerun_complete_says_what_to_install_before_any_work(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    (tmp_path / "scan.bin").write_bytes(b"")
    (tmp_path / "ckpt.pt").write_bytes(b"")
    result = CliRunner().invoke(
        main,
        [
            "complete",
            "--ckpt",
            str(tmp_path / "ckpt.pt"),
            "--scan",
            str(tmp_path / "scan.bin"),
            "--out",
            str(tmp_path / "c.ply"),
            "--rrd",
            str(tmp_path / "c.rrd"),
        ],
    )
    assert result.exit_code == 2
    assert result.output.strip().count("\n") == 0 and "clouddiffusion[view]" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt", "scan.bin"]
