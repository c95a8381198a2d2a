from __future__ import annotations

import math

import numpy as np
import pyarrow.parquet as pq

from gtrefine.core.geometry import make_transform
from gtrefine.io.registration_log import (
    Registration,
    log_table,
    residual,
    scan_rows,
    summarize_registrations,
)


def _registration(source, target, shift, accepted=True, reason="ok", displacement=0.01):
    initial = make_transform(translation=[1.0, 0.0, 0.0])
    transform = make_transform(translation=[1.0 + shift, 0.0, 0.0])
    return Registration(
        source,
        target,
        1,
        100,
        120,
        initial,
        transform,
        0.9,
        0.05,
        np.eye(6),
        abs(shift),
        0.0,
        displacement,
        accepted,
        reason,
    )


def test_residual_is_the_refined_relative_pose_against_the_result():
    poses = np.array([np.eye(4), make_transform(translation=[-1.02, 0.0, 0.0])])
    # transform maps scan 0 into scan 1's frame: x1 = x0 + 1.02 means scan 1 lies 1.02 m behind
    registration = _registration(0, 1, 0.02)
    t, r = residual(registration, poses)
    assert math.isclose(t, 0.0, abs_tol=1e-12) and r == 0.0
    t, _ = residual(
        registration, np.array([np.eye(4), make_transform(translation=[-1.0, 0.0, 0.0])])
    )
    assert math.isclose(t, 0.02, rel_tol=1e-9)


def test_summary_counts_reasons_and_lists_the_rejections(tmp_path):
    rows = [
        _registration(0, 1, 0.01),
        _registration(1, 2, 0.02),
        _registration(0, 2, 0.3, accepted=False, reason="displacement", displacement=0.3),
        Registration(
            2,
            3,
            1,
            5,
            100,
            np.eye(4),
            np.eye(4),
            0.0,
            0.0,
            np.zeros((6, 6)),
            0.0,
            0.0,
            0.0,
            False,
            "too_few_points",
        ),
    ]
    poses = np.tile(np.eye(4), (4, 1, 1))
    path = tmp_path / "log.parquet"
    pq.write_table(log_table("00", "graph", rows, poses), path)
    log = pq.read_table(path)
    assert log.column("source").to_pylist() == [0, 0, 1, 2]  # sorted by (source, target)
    summary = summarize_registrations(log)
    assert (
        summary["registrations"],
        summary["registered"],
        summary["accepted"],
        summary["rejected"],
    ) == (4, 3, 2, 1)
    assert summary["by_reason"] == {
        "ok": 2,
        "motion": 0,
        "displacement": 1,
        "no_reference": 0,
        "too_few_points": 1,
        "no_correspondences": 0,
    }
    assert summary["rejections"] == [
        {
            "source": 0,
            "target": 2,
            "reason": "displacement",
            "translation": 0.3,
            "rotation_deg": 0.0,
            "displacement": 0.3,
            "fitness": 0.9,
        }
    ]
    assert math.isclose(summary["correction_translation_m"]["max"], 0.3)
    assert math.isnan(log.column("residual_translation").to_pylist()[3])  # not registered
    assert [(r["source"], r["target"]) for r in scan_rows(log, 2)] == [(0, 2), (1, 2), (2, 3)]
