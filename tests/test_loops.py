from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from gtrefine.cli import main
from gtrefine.config import GtConfig, PoseConfig, WindowConfig
from gtrefine.core.geometry import (
    make_transform,
    rotation_angle_deg,
    rotation_from_rotvec,
    translation_norm,
)
from gtrefine.core.posegraph import Edge
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.errors import PoseError
from gtrefine.io.closure_log import CLOSURE_LOG_NAME, read_closure_log
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.loops import Closure, close_loops, dataset_edges, local_maps, verify
from gtrefine.pipeline.poses import refine_poses
from gtrefine.synth.revisits import REVISITS_NAME, read_revisits

NO_LOOPS = GtConfig(variant="v3", poses=PoseConfig(loop_closures=False))


def _chain(count: int, step: np.ndarray) -> np.ndarray:
    poses = [np.eye(4)]
    for _ in range(count - 1):
        poses.append(poses[-1] @ step)
    return np.array(poses)


def _closure(truth: np.ndarray, source: int, target: int, transform: np.ndarray) -> Closure:
    closure = Closure(
        0, 1, source, target, (source, source, target, target), "test", 0, transform.copy()
    )
    closure.transform, closure.information = transform.copy(), np.diag([1e7] * 3 + [2e4] * 3)
    closure.accepted, closure.reason = True, "ok"
    return closure


def test_an_injected_false_closure_is_dropped_and_the_true_ones_close_the_loop():
    """A circle of 200 poses registered with their next 3 (weights of registrations of some
    5,000 points), the odometry biased so that the chain drifts open by metres, closed by six
    true closures at the truth's relative poses and one injected false closure 4 m and 20
    degrees off: the false one is marked inconsistent, every true one stays, and the poses come
    back to the truth."""
    count = 200
    step = make_transform(rotation_from_rotvec([0, 0, 2 * np.pi / count]), [1.0, 0, 0])
    truth = _chain(count, step)
    bias = make_transform(rotation_from_rotvec([0, 0, 5e-4]), [0.006, 0.002, 0])
    weight = np.diag([1e6] * 3 + [5e3] * 3)
    edges = []
    for k in (1, 2, 3):  # scan i + k in the frame of scan i, biased
        measured = np.linalg.inv(np.linalg.matrix_power(step @ bias, k))
        edges += [Edge(i, i + k, measured, weight) for i in range(count - k)]
    drifted = _chain(count, step @ bias)
    assert translation_norm(np.linalg.inv(truth[-1]) @ drifted[-1]) > 2.0
    closures = [
        _closure(truth, s, t, np.linalg.inv(truth[t]) @ truth[s])
        for s, t in ((0, 199), (5, 190), (10, 185), (2, 196), (8, 188), (1, 198))
    ]
    wrong = np.linalg.inv(truth[150]) @ truth[60]
    offset = make_transform(rotation_from_rotvec([0, 0, 0.35]), [4, 0, 0])
    false = _closure(truth, 60, 150, wrong @ offset)
    config = GtConfig(variant="v3")
    poses, solves = close_loops(drifted, edges, closures + [false], config)
    assert false.reason == "inconsistent" and not false.accepted
    assert all(c.accepted and c.residual_translation < 0.05 for c in closures)
    assert solves >= 2
    errors = [translation_norm(np.linalg.inv(t) @ p) for p, t in zip(poses, truth)]
    drift = [translation_norm(np.linalg.inv(t) @ p) for p, t in zip(drifted, truth)]
    assert max(errors) < 0.25 * max(drift)
    # The same as if the false closure had never been proposed.
    alone, _ = close_loops(
        drifted, edges, [_closure(truth, c.source, c.target, c.transform) for c in closures], config
    )
    assert max(translation_norm(np.linalg.inv(a) @ p) for a, p in zip(alone, poses)) < 0.01


def test_without_closures_the_poses_are_returned_untouched():
    poses = _chain(5, make_transform(translation=[1.0, 0, 0]))
    rejected = _closure(poses, 0, 4, np.eye(4))
    rejected.accepted, rejected.reason = False, "low_fitness"
    result, solves = close_loops(poses, [], [rejected], GtConfig(variant="v3"))
    assert result is poses and solves == 0 and np.isnan(rejected.residual_translation)


def test_dataset_factors_hold_the_dataset_motion_every_span():
    dataset = _chain(25, make_transform(rotation_from_rotvec([0, 0, 0.01]), [1.0, 0, 0]))
    config = GtConfig(poses=PoseConfig(dataset_factor_span=10, dataset_factor_sigma=0.5))
    edges = dataset_edges(dataset, config)
    assert [(e.source, e.target) for e in edges] == [(0, 10), (10, 20)]
    for edge in edges:  # the transform maps the source scan's frame into the target's
        expected = np.linalg.inv(dataset[edge.target]) @ dataset[edge.source]
        np.testing.assert_allclose(edge.transform, expected, atol=1e-12)
        assert edge.information[3, 3] == pytest.approx(1 / 0.5**2) and edge.kind == "dataset"
    assert dataset_edges(dataset, GtConfig()) == []


# A tiny street driven out and back (70 frames, 16 x 300 rays), local maps of 8 m.
@pytest.fixture(scope="module")
def loop_street(tmp_path_factory):
    from gtrefine.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("loops")
    config = SynthConfig(
        beams=16,
        upper_beams=8,
        azimuth_steps=300,
        margin=30.0,
        ground_half_width=40.0,
        surface_radius=5.0,
        surface_spacing=0.2,
        surface_frames="0:2",
        route="out_and_back",
        drift_mode="odometry",
    )
    synthesize(root, "00", 70, seed=0, config=config)
    return root


SMALL_MAPS = PoseConfig(loop_map_length=8.0)


def _revisit_error(poses: np.ndarray, truth: np.ndarray, pairs: dict) -> float:
    errors = [
        translation_norm(
            np.linalg.inv(np.linalg.inv(poses[i]) @ poses[j]) @ np.linalg.inv(truth[i]) @ truth[j]
        )
        for j, i in zip(pairs["later"], pairs["earlier"])
    ]
    return float(np.mean(errors))


@pytest.mark.slow
def test_loop_street_closes_with_true_closures_only(tmp_path, loop_street):
    folder = loop_street / "sequences" / "00"
    truth = Sequence(loop_street, "00", poses_file=folder / "poses_true.txt").poses
    pairs = read_revisits(folder / REVISITS_NAME)
    open_loop = refine_poses(
        loop_street,
        "00",
        tmp_path / "open",
        NO_LOOPS.replace(poses=SMALL_MAPS.replace(loop_closures=False)),
        progress=False,
    )
    shutil.copytree(open_loop.folder / "registrations", tmp_path / "closed/poses/00/registrations")
    config = GtConfig(variant="v3", window=WindowConfig(half_window=4), poses=SMALL_MAPS)
    closed = refine_poses(loop_street, "00", tmp_path / "closed", config, progress=False)
    sequence = Sequence(loop_street, "00")
    without = sequence.read_poses(open_loop.poses_path)
    with_loops = sequence.read_poses(closed.poses_path)
    log = read_closure_log(closed.folder / CLOSURE_LOG_NAME).to_pylist()
    accepted = [row for row in log if row["accepted"]]
    assert len(accepted) >= 3
    for row in accepted:  # each accepted closure is the truth's relative pose of its anchors
        relative = np.linalg.inv(truth[row["target"]]) @ truth[row["source"]]
        error = np.linalg.inv(np.array(row["transform"]).reshape(4, 4)) @ relative
        assert translation_norm(error) < 0.05 and rotation_angle_deg(error) < 0.3
    before = _revisit_error(without, truth, pairs)
    after = _revisit_error(with_loops, truth, pairs)
    assert after < 0.6 * before and after < 0.02
    # The registrations were reused: only the closure settings differ.
    manifest = closed.folder / "poses_manifest.json"
    assert '"chunks_redone": 0' in manifest.read_text()
    # A false candidate (the reference map put at the query map's place) fails verification.
    poses_config = GtConfig(poses=SMALL_MAPS)
    maps = list(local_maps(sequence, with_loops, poses_config))
    first, last = maps[1], maps[-2]
    far = Closure(1, last.index, first.anchor, last.anchor, (0, 0, 0, 0), "test", 0, np.eye(4))
    far.initial = make_transform(rotation_from_rotvec([0, 0, np.pi]), [0.0, 3.3, 0.0])
    assert not verify(far, first, last, poses_config).accepted


@pytest.mark.slow
def test_inspect_shows_the_closures_tried(tmp_path, loop_street):
    config = GtConfig(variant="v3", window=WindowConfig(half_window=2), poses=SMALL_MAPS)
    build_sequence(loop_street, "00", tmp_path, config, progress=False, frames="0:2")
    runner = CliRunner()
    result = runner.invoke(main, ["inspect", str(tmp_path), "--seq", "00", "--name", "v3"])
    assert result.exit_code == 0, result.output
    log = pq.read_table(tmp_path / "poses" / "00" / CLOSURE_LOG_NAME).to_pylist()
    accepted = sum(row["accepted"] for row in log)
    assert f"loop closures: {accepted} accepted of {len(log)} candidates" in result.output
    scan = log[0]["query_first"]
    result = runner.invoke(
        main, ["inspect", str(tmp_path), "--seq", "00", "--name", "v3", "--frame", str(scan)]
    )
    assert result.exit_code == 0 and "loop closure: map" in result.output


def test_a_street_that_does_not_revisit_keeps_its_poses_to_the_bit(tmp_path, drifting_root):
    """No place is seen twice: no closure is accepted and the poses are those of a refinement
    without loop closures, byte for byte; changing a loop setting refuses to reuse the folder."""
    closed = refine_poses(
        drifting_root, "00", tmp_path / "closed", GtConfig(variant="v3"), progress=False
    )
    log = read_closure_log(closed.folder / CLOSURE_LOG_NAME).to_pylist()
    assert not any(row["accepted"] for row in log)
    shutil.copytree(closed.folder / "registrations", tmp_path / "open/poses/00/registrations")
    opened = refine_poses(drifting_root, "00", tmp_path / "open", NO_LOOPS, progress=False)
    assert opened.poses_path.read_bytes() == closed.poses_path.read_bytes()
    assert not (opened.folder / CLOSURE_LOG_NAME).exists()
    with pytest.raises(PoseError, match="poses.loop_closures: True -> False"):
        refine_poses(drifting_root, "00", tmp_path / "closed", NO_LOOPS, progress=False)
