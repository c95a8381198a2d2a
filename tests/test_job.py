from __future__ import annotations

import json

import pytest

from gtrefine.errors import PoseError
from gtrefine.pipeline.job import RESUME_HINT, ResumableJob


def _job(tmp_path):
    return ResumableJob(tmp_path, "manifest.json", PoseError, "start again")


def test_settings_and_inputs_that_changed_are_all_named_and_refused(tmp_path):
    job = _job(tmp_path)
    saved = {
        "config": {"poses": {"voxel": 0.3, "neighbors": 4}},
        "inputs": {"scans": 10, "labels": True},
    }
    found = job.differences(
        saved,
        {"poses": {"voxel": 0.4, "neighbors": 4}, "gates": {"min_points": 5}},
        {"gates": {"min_points": 5}},
        {"scans": 12, "labels": True, "poses_sha256": None},
        ["method: 'graph' -> 'sequential'"],
    )
    # gates is missing from the older manifest but had its default there: not a difference
    assert found == [
        "config poses.voxel: 0.3 -> 0.4",
        "method: 'graph' -> 'sequential'",
        "input scans: 10 -> 12",
    ]
    with pytest.raises(
        PoseError, match=r"holds a run made with other settings \(config poses.voxel.*input scans"
    ):
        job.refuse(found, "a run", "choose another --out")
    job.refuse([], "a run", "choose another --out")  # nothing changed: no error


@pytest.mark.parametrize(
    "error, status", [(KeyboardInterrupt(), "interrupted"), (RuntimeError("disk"), "failed")]
)
def test_a_job_that_stops_early_never_stays_running(tmp_path, error, status):
    job = _job(tmp_path)
    manifest = {"status": "new"}
    with pytest.raises(type(error)):
        with job.running(manifest, on_stop=lambda m: m.update(frames=3)):
            assert json.loads(job.manifest_path.read_text())["status"] == "running"
            raise error
    saved = json.loads(job.manifest_path.read_text())
    assert saved["status"] == status and saved["frames"] == 3 and "pid" not in saved
    assert saved["error"].startswith(type(error).__name__)


def test_a_failed_runner_says_the_work_is_kept_and_how_to_resume(tmp_path):
    error = _job(tmp_path).machinery_failed(OSError("broken pipe"), "registrations", tmp_path)
    assert (
        isinstance(error, PoseError) and str(tmp_path) in str(error) and RESUME_HINT in str(error)
    )
