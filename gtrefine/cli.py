"""Command line of gtrefine: parses arguments and hands over to the modules that do the work.

The options shared by several commands are declared once in ``gtrefine.clitools`` (docs/cli.md);
each command builds its ``RunOptions`` or its arguments and calls one function or run object.
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

import click

from gtrefine import __version__
from gtrefine.clitools import (
    BACKEND_OPTION,
    COUNT,
    INDEX,
    JSON_OPTION,
    NON_NEGATIVE,
    POSES_OPTION,
    POSITIVE,
    QUIET_OPTION,
    SCHEDULER_OPTION,
    SEQ_OPTION,
    WORKERS_OPTION,
    FiniteFloat,
    GuardedGroup,
    frames_option,
    name_option,
    names_of,
    output_file,
    renamed,
)
from gtrefine.config import load_config
from gtrefine.datasets import DATASETS, DEFAULT_DATASET, sequence_name
from gtrefine.errors import MissingOutput, UserFacingError
from gtrefine.io.atomic import json_text
from gtrefine.io.names import plain_name
from gtrefine.io.recording import DEFAULT_POINT_BUDGET
from gtrefine.pipeline.options import DEFAULT_OUT, RunOptions, parse_frame_range

DATASET_OPTION = click.option(
    "--dataset",
    type=click.Choice(list(DATASETS)),
    default=DEFAULT_DATASET,
    show_default=True,
    help="Reader of --root: semantickitti (ROOT/sequences/SS/), or folder (ROOT/<seq>/ holding "
    "*.bin or "
    "*.npy scans, optional poses.txt; see docs/gtrefine.md).",
)
ROOT_OPTION = click.option(
    "--root",
    envvar="SEMANTICKITTI_ROOT",
    type=click.Path(file_okay=False),
    help="Dataset root: SemanticKITTI's holds sequences/ (default: $SEMANTICKITTI_ROOT).",
)
BUILT_OUT = click.argument("out", type=click.Path(exists=True, file_okay=False))


def _fail(message: str) -> None:
    raise UserFacingError(message)


def _need_root(root: str | None) -> str:
    if root is None:
        _fail("no dataset root: pass --root ROOT or set $SEMANTICKITTI_ROOT")
    return root


def _stop_on_sigterm() -> None:
    """SIGTERM (a job killer's first signal) stops a build as Ctrl-C does: its manifest says
    'interrupted'."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, interrupt)


@click.group(cls=GuardedGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gtrefine")
def main() -> None:
    """Drift-reduced ground truth for SemanticKITTI scene completion."""


@main.command()
@ROOT_OPTION
@DATASET_OPTION
@click.option(
    "--seq", "seqs", multiple=True, required=True, help="Sequence to build; repeat for several."
)
@click.option(
    "--out",
    default=DEFAULT_OUT,
    show_default=True,
    type=click.Path(file_okay=False),
    help="Output root; frames land in OUT/<name>/<seq>/.",
)
@WORKERS_OPTION
@click.option(
    "--variant",
    type=click.Choice(["v1", "v2", "v3"]),
    default=None,
    help="v1: pose-only placement; v2: window ICP (the paper); v3: pose-only on poses refined "
    "once per sequence (runs or reuses gtrefine poses). Default: the config's (v2).",
)
@click.option(
    "--format", "fmt", type=click.Choice(["parquet", "npz"]), default="parquet", show_default=True
)
@frames_option("Anchor frames START:STOP (half-open, either end may be left out; default: all).")
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML file of settings in sections (see pipelines/gtrefine/paper.toml).",
)
@POSES_OPTION
@click.option(
    "--name", default=None, help="Name of the build: its folder under OUT (default: the variant)."
)
@BACKEND_OPTION
@SCHEDULER_OPTION
@click.option(
    "--accept-smeared-poses",
    is_flag=True,
    help="Build on estimated poses (v3 without poses.txt) although their smear check flagged "
    "them; recorded in the manifest.",
)
@QUIET_OPTION
def build(
    root,
    dataset,
    seqs,
    out,
    workers,
    variant,
    fmt,
    frames,
    config_file,
    poses_file,
    name,
    backend,
    scheduler,
    accept_smeared_poses,
    quiet,
) -> None:
    """Build ground truth for the anchors of one or more sequences (resumes an interrupted
    build)."""
    from gtrefine.pipeline.build import SequenceBuild

    if poses_file and len(seqs) > 1:
        _fail("--poses replaces one sequence's poses; build one --seq at a time with it")
    options = RunOptions(
        root=_need_root(root),
        dataset=dataset,
        out=out,
        workers=workers,
        backend=backend,
        scheduler=scheduler,
        fmt=fmt,
        frames=frames,
        name=name,
        poses_file=poses_file,
        accept_smeared_poses=accept_smeared_poses,
        progress=not quiet,
    )
    config = load_config(config_file, variant=variant)
    _stop_on_sigterm()
    summaries = [
        SequenceBuild(config, options.replace(seq=sequence_name(seq, dataset))).run()
        for seq in seqs
    ]
    if _report_builds(summaries):
        click.echo(
            "some frames failed (listed above and in manifest.json); fix the cause and rerun to "
            "build them",
            err=True,
        )
        sys.exit(1)


def _report_builds(summaries: list) -> bool:
    """Prints each build's line, its pose check and its failures; True if any frame or scan
    failed."""
    from gtrefine.pipeline.pose_check import format_check

    any_failed = False
    for summary in summaries:
        if summary.pose_check is not None:
            click.echo(format_check(summary.pose_check), err=summary.pose_check["smeared"])
        click.echo(
            f"{summary.folder}: {summary.built} frames built, {summary.skipped} already there, "
            f"{len(summary.failed)} failed ({summary.wall_s:.1f} s, {summary.frames_per_s:.2f} "
            "frames/s)"
        )
        for frame, error in sorted(summary.failed.items()):
            click.echo(f"  frame {frame}: {error}", err=True)
        for scan, error in sorted(summary.failed_scans.items()):
            click.echo(f"  pose refinement, scan {scan}: {error}", err=True)
        any_failed |= bool(summary.failed) or bool(summary.failed_scans)
    return any_failed


@main.command()
@ROOT_OPTION
@DATASET_OPTION
@SEQ_OPTION
@click.option(
    "--out",
    default=DEFAULT_OUT,
    show_default=True,
    type=click.Path(file_okay=False),
    help="Output root; the poses land in OUT/poses/<seq>/.",
)
@click.option(
    "--method",
    type=click.Choice(["graph", "sequential", "kiss-icp"]),
    default=None,
    help="graph: pairwise GICP and a pose graph; sequential: each scan against its last refined "
    "ones; "
    "kiss-icp: KISS-ICP's poses from scratch, unrefined. Default: graph; a recording without "
    "poses.txt is first given poses by the [poses] estimator (gicp odometry, or kiss-icp).",
)
@WORKERS_OPTION
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML file of settings in sections (the [poses], [gates], [kiss] and [scan] ones apply).",
)
@POSES_OPTION
@BACKEND_OPTION
@SCHEDULER_OPTION
@QUIET_OPTION
def poses(
    root, dataset, seq, out, method, workers, config_file, poses_file, backend, scheduler, quiet
) -> None:
    """Refine the poses of a sequence once, by GICP: OUT/poses/<seq>/poses_refined.txt and its
    registration log."""
    from gtrefine.pipeline.poses import PoseRefinement
    from gtrefine.report.tables import format_refinement, format_trajectories

    options = RunOptions(
        root=_need_root(root),
        seq=sequence_name(seq, dataset),
        dataset=dataset,
        out=out,
        workers=workers,
        backend=backend,
        scheduler=scheduler,
        poses_file=poses_file,
        method=method,
        progress=not quiet,
    )
    config = load_config(config_file)
    result = PoseRefinement(config, options).run()
    click.echo(format_refinement(result))
    if result.trajectory is not None:
        click.echo(format_trajectories(result.trajectory))
    if result.failed_scans:
        for scan, error in sorted(result.failed_scans.items()):
            click.echo(f"  scan {scan}: {error}", err=True)
        click.echo(
            "some scans could not be read (listed above and in poses_manifest.json); their poses "
            "follow the "
            "dataset's motion. Fix the files and rerun to redo the registrations they touched",
            err=True,
        )
        sys.exit(1)
    if result.smear_check is not None:  # estimated poses: the check of the map they give
        from gtrefine.pipeline.pose_check import format_check

        click.echo(format_check(result.smear_check), err=result.smear_check["smeared"])


@main.command()
@ROOT_OPTION
@DATASET_OPTION
@SEQ_OPTION
@click.option(
    "--poses",
    "named",
    multiple=True,
    required=True,
    metavar="NAME=FILE",
    help="A poses file to measure, named (repeat: --poses v3=OUT/poses/00/poses_refined.txt).",
)
@click.option(
    "--out",
    "report_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Folder of trajectory_errors.json and trajectory.png.",
)
@JSON_OPTION
def trajectory(root, dataset, seq, named, report_dir, as_json) -> None:
    """ATE, RPE and KITTI's error of poses files against the truth (poses_true.txt) or, without
    truth, the dataset's poses; and the tracks plotted (docs/v3.md)."""
    from gtrefine.config import GtConfig
    from gtrefine.datasets import open_sequence
    from gtrefine.io.safe import real_dir
    from gtrefine.pipeline.trajectory import compare_trajectories, parse_named_poses
    from gtrefine.report.tables import format_trajectories

    files = parse_named_poses(list(named))
    sequence = open_sequence(
        _need_root(root), sequence_name(seq, dataset), dataset=dataset, require_poses=False
    )
    span = 2 * GtConfig().window.half_window
    report = compare_trajectories(sequence, files, real_dir(report_dir), span)
    click.echo(json_text(report) if as_json else format_trajectories(report))


@main.command("map")
@click.option(
    "--root",
    envvar="SEMANTICKITTI_ROOT",
    type=click.Path(file_okay=False),
    help="Dataset root: SemanticKITTI's holds sequences/ (default: $SEMANTICKITTI_ROOT).",
)
@DATASET_OPTION
@click.option("--seq", required=True, help="Sequence.")
@click.option(
    "--variant",
    type=click.Choice(["v1", "v3", "oracle"]),
    default="v1",
    show_default=True,
    help="v1: the dataset's poses (LiDiff's map itself); v3: the poses of gtrefine poses "
    "in OUT/poses/<seq>/; oracle: the true poses of a synthetic sequence (poses_true.txt).",
)
@click.option(
    "--out",
    default=DEFAULT_OUT,
    show_default=True,
    type=click.Path(file_okay=False),
    help="Output root; the map lands in OUT/map/<variant>/sequences/<seq>/.",
)
@click.option(
    "--accept-smeared-poses",
    is_flag=True,
    help="v3: place the map by estimated poses although their smear check flagged them.",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
def map_command(root, dataset, seq, variant, out, accept_smeared_poses, quiet) -> None:
    """The whole-sequence static map, a drop-in for LiDiff's map_clean.npy (and Parquet tiles)."""
    from gtrefine.pipeline.options import RunOptions
    from gtrefine.pipeline.static_map import StaticMapBuild, format_map_summary

    if root is None:
        _fail("no dataset root: pass --root ROOT or set $SEMANTICKITTI_ROOT")
    options = RunOptions(
        root=root,
        seq=sequence_name(seq, dataset),
        dataset=dataset,
        out=out,
        accept_smeared_poses=accept_smeared_poses,
        progress=not quiet,
    )
    click.echo(format_map_summary(StaticMapBuild(variant, options).run()))


@main.command()
@BUILT_OUT
@SEQ_OPTION
@name_option()
def verify(out, seq, name) -> None:
    """Check a build end to end: complete manifest, every file's checksum, every frame readable
    (exit 2 if not)."""
    from gtrefine.errors import OutputError
    from gtrefine.io.manifest import read_manifest
    from gtrefine.io.verify import verify_build

    result = verify_build(Path(out) / plain_name(name, "--name") / sequence_name(seq))
    if not result.ok:
        for line in result.problems:
            click.echo(f"error: {line}", err=True)
        sys.exit(2)
    click.echo(
        f"{result.folder}: ok ({result.frames} frames, {result.files} files match manifest.json)"
    )
    check = read_manifest(result.folder / "manifest.json", OutputError, "rebuild the folder").get(
        "pose_check"
    )
    if check is not None:  # built on estimated poses: their smear check, as the build recorded it
        from gtrefine.pipeline.pose_check import format_check

        click.echo(f"{result.folder}: built on estimated poses, {format_check(check)}")


@main.command("inspect")
@BUILT_OUT
@SEQ_OPTION
@name_option()
@click.option(
    "--frame",
    type=INDEX,
    default=None,
    help="Show this anchor frame's ICP decisions (v3: the registrations of this scan).",
)
@JSON_OPTION
@renamed({"--variant": "--name"})
def inspect_command(out, seq, name, frame, as_json) -> None:
    """Which scans ICP corrected, which it rejected and why (v3: the registrations of its pose
    refinement)."""
    from gtrefine.io.icp_log import frame_rows, read_log, summarize
    from gtrefine.io.registration_log import pointer_of_build
    from gtrefine.report.tables import format_frame_rows, format_summary

    folder = Path(out) / plain_name(name, "--name") / sequence_name(seq)
    registration_log = pointer_of_build(folder)
    if registration_log is not None:
        _inspect_registrations(folder, registration_log, frame, as_json)
        return
    log = read_log(folder)
    if frame is not None:
        rows = frame_rows(log, frame)
        if not rows:
            _fail(
                f"{folder}: no ICP decisions for frame {frame} (not built, or a pose-only variant)"
            )
        click.echo(json_text(rows) if as_json else format_frame_rows(rows))
        return
    summary = summarize(log)
    click.echo(json_text(summary) if as_json else format_summary(folder, summary))


def _inspect_registrations(folder: Path, log_path: Path, scan: int | None, as_json: bool) -> None:
    from gtrefine.io.closure_log import closure_rows, format_closure_summary, summarize_closures
    from gtrefine.io.registration_log import (
        read_registration_log,
        scan_rows,
        summarize_registrations,
    )
    from gtrefine.report.tables import format_registration_rows, format_registration_summary

    try:
        log = read_registration_log(log_path)
    except MissingOutput as error:
        _fail(f"{folder} points to its registration log, but: {error}")
    closures = _closure_log(log_path)
    if scan is not None:
        rows = scan_rows(log, scan)
        if not rows:
            _fail(f"{log_path}: no registration involves scan {scan}")
        if as_json:  # the registrations only, as before loop closures; the summary has those
            click.echo(json_text(rows))
            return
        loop_rows = closure_rows(closures, scan) if closures is not None else []
        click.echo(format_registration_rows(rows))
        for row in loop_rows:
            click.echo(
                f"loop closure: map {row['query_map']} (scans {row['query_first']}-"
                f"{row['query_last']}) with map {row['reference_map']} (scans "
                f"{row['reference_first']}-{row['reference_last']}), {row['proposed_by']}: "
                f"{row['reason']}, fitness {row['fitness']:.3f}"
            )
        return
    summary = summarize_registrations(log)
    loops = summarize_closures(closures) if closures is not None else None
    if as_json:
        click.echo(
            json_text({"registration_log": str(log_path), **summary, "loop_closures": loops})
        )
        return
    click.echo(
        f"{folder} is built pose-only on poses refined once per sequence; their log is {log_path}"
    )
    click.echo(format_registration_summary(summary))
    if loops is not None:
        click.echo(format_closure_summary(loops))


def _closure_log(log_path: Path):
    """The loop closure log beside a registration log, None where the refinement made none."""
    from gtrefine.io.closure_log import CLOSURE_LOG_NAME, read_closure_log

    path = log_path.parent / CLOSURE_LOG_NAME
    return read_closure_log(path) if path.is_file() else None


@main.command()
@BUILT_OUT
@click.option(
    "--root",
    envvar="SEMANTICKITTI_ROOT",
    required=True,
    type=click.Path(file_okay=False),
    help="Dataset root of the sequence (it must hold poses_true.txt and surface.npz).",
)
@DATASET_OPTION
@SEQ_OPTION
@click.option(
    "--ghost-distance",
    type=POSITIVE,
    default=0.2,
    show_default=True,
    help="GT points farther from the truth count as ghosts (m).",
)
@JSON_OPTION
def score(out, root, dataset, seq, ghost_distance, as_json) -> None:
    """Score every build of a sequence against the true poses and surfaces."""
    from gtrefine.report.score import score_builds
    from gtrefine.report.tables import format_scores

    rows = score_builds(out, root, sequence_name(seq, dataset), ghost_distance, dataset=dataset)
    click.echo(json_text(rows) if as_json else format_scores(rows))


@main.command()
@BUILT_OUT
@SEQ_OPTION
@name_option(default=None, several=True)
@frames_option(
    "Anchor frames START:STOP (half-open, either end may be left out; default: all built)."
)
@click.option(
    "--root",
    type=click.Path(file_okay=False),
    default=None,
    help="Dataset root for the anchor scans (default: the one each build's manifest names).",
)
@click.option(
    "--radius", type=FiniteFloat(), default=None, help="Neighbourhood radius in m (default 0.3)."
)
@click.option(
    "--min-neighbors",
    type=COUNT,
    default=None,
    help="Fewest points within the radius (default 10).",
)
@click.option(
    "--window",
    is_flag=True,
    default=None,
    help="Also measure each window before voxelization (slower).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML file of quality settings (see quality.toml beside any report).",
)
@click.option(
    "--report",
    "report_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Folder of the report (default: OUT/quality/<seq>/).",
)
@click.option(
    "--map",
    "maps",
    multiple=True,
    metavar="VARIANT|NAME=FOLDER",
    help="Measure whole-sequence maps region by region instead of builds: a variant of "
    "OUT/map/<variant>/sequences/<seq>/ (v1, v3, oracle) or a map folder named (repeat).",
)
@JSON_OPTION
@QUIET_OPTION
@renamed({"--names": "--name"})
def quality(
    out,
    seq,
    names,
    frames,
    root,
    radius,
    min_neighbors,
    window,
    config_file,
    report_dir,
    maps,
    as_json,
    quiet,
) -> None:
    """Sharpness of every frame of each build, without truth: MME, MPV and a smear alarm
    (docs/quality.md); with --map, of whole-sequence maps region by region."""
    from gtrefine.report.quality import format_quality, load_quality_config, run_quality

    config = load_quality_config(
        config_file, radius=radius, min_neighbors=min_neighbors, window=window
    )
    if maps:
        from gtrefine.report.map_quality import format_map_quality, run_map_quality

        if names or frames or window or root:
            _fail(
                "--map measures whole-sequence maps; --name, --frames, --window and --root apply "
                "to builds: give one or the other"
            )

        summary = run_map_quality(
            out, sequence_name(seq), list(maps), config, report_dir, progress=not quiet
        )
        click.echo(json_text(summary) if as_json else format_map_quality(summary))
        return
    report = run_quality(
        out,
        sequence_name(seq),
        names_of(names),
        parse_frame_range(frames),
        config,
        root,
        report_dir,
        progress=not quiet,
    )
    click.echo(json_text(report.summary) if as_json else format_quality(report.summary))


@main.command()
@BUILT_OUT
@SEQ_OPTION
@click.option("--frame", type=INDEX, required=True, help="Anchor frame to draw.")
@name_option(default="v1,v2", several=True)
@click.option(
    "--png",
    type=click.Path(dir_okay=False),
    default=None,
    callback=output_file,
    help="Picture to write (default: OUT/bev_<seq>_<frame>.png).",
)
@renamed({"--names": "--name"})
def render(out, seq, frame, names, png) -> None:
    """Bird's-eye picture of one frame of several builds, side by side."""
    from gtrefine.io.shards import FrameStore
    from gtrefine.report.render import render_bev

    seq = sequence_name(seq)
    clouds = [
        (name, FrameStore(Path(out) / plain_name(name, "--name") / seq).read(frame))
        for name in names_of(names) or []
    ]
    path = render_bev(
        clouds,
        png or Path(out) / f"bev_{seq}_{frame:06d}.png",
        title=f"sequence {seq}, frame {frame}",
    )
    click.echo(f"wrote {path}")


@main.command()
@BUILT_OUT
@SEQ_OPTION
@name_option(default=None, several=True)
@frames_option(
    "Anchor frames START:STOP (half-open, either end may be left out; default: all built)."
)
@click.option(
    "--every",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Record every K-th frame.",
)
@click.option(
    "--point-budget",
    type=click.IntRange(min=1),
    default=DEFAULT_POINT_BUDGET,
    show_default=True,
    help="Most points of one cloud (every k-th point beyond).",
)
@click.option("--no-window", is_flag=True, help="Leave out the window's placed scans (smaller).")
@click.option(
    "--root",
    type=click.Path(file_okay=False),
    default=None,
    help="Dataset root for the window's scans (default: the one each manifest names).",
)
@click.option(
    "--rrd",
    type=click.Path(dir_okay=False),
    default=None,
    callback=output_file,
    help="Recording to write (default: OUT/view_<seq>.rrd).",
)
@click.option("--serve", is_flag=True, help="Then serve it in Rerun's web viewer (analytics off).")
@QUIET_OPTION
@renamed({"--names": "--name"})
def view(out, seq, names, frames, every, point_budget, no_window, root, rrd, serve, quiet) -> None:
    """A Rerun recording of the builds to scrub: clouds, windows, ICP decisions (see docs)."""
    from gtrefine.pipeline.options import parse_frame_range
    from gtrefine.report.view import ViewOptions, open_viewer, viewer_command, write_view

    seq = sequence_name(seq)
    chosen = tuple(names_of(names) or ()) or None
    options = ViewOptions(
        chosen,
        parse_frame_range(frames),
        every,
        point_budget,
        window=not no_window,
        root=root,
        progress=not quiet,
    )
    summary = write_view(out, seq, rrd or Path(out) / f"view_{seq}.rrd", options)
    for note in summary.notes:
        click.echo(f"  note: {note}", err=True)
    click.echo(
        f"wrote {summary.path} ({summary.frames} frames of {', '.join(summary.builds)}, "
        f"{summary.bytes / 1e6:.1f} MB); open it with: "
        f"{Path(sys.executable).parent / 'rerun'} {summary.path}"
    )
    if serve:
        click.echo(f"serving it: {' '.join(viewer_command(summary.path))} (Ctrl-C stops)")
        open_viewer(summary.path)


@main.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--seq",
    default="00",
    show_default=True,
    help="Sequence number to write (its image size picks the calibration).",
)
@click.option(
    "--scans", type=click.IntRange(min=1), default=60, show_default=True, help="Number of scans."
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Seed of the scene, drive, noise and drift.",
)
@click.option(
    "--drift",
    type=NON_NEGATIVE,
    default=None,
    help="Scale of the drift in poses.txt (0: exact poses; default 1).",
)
@click.option("--speed", type=POSITIVE, default=None, help="Metres driven a frame (default 1.0).")
@click.option(
    "--config",
    "config_file",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="TOML file of generator settings (see synth.toml in any generated sequence).",
)
@click.option("--overwrite", is_flag=True, help="Replace an existing sequence folder.")
@click.option(
    "--threads",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Ray-casting threads (0: all cores); the output does not depend on it.",
)
@renamed({"--frames": "--scans"})
def synth(
    out: Path,
    seq: str,
    scans: int,
    seed: int,
    drift: float | None,
    speed: float | None,
    config_file: Path | None,
    overwrite: bool,
    threads: int,
) -> None:
    """Synthesize a SemanticKITTI-style street sequence with known truth into OUT/sequences/SEQ."""
    from gtrefine.synth import format_summary, load_synth_config, sequence_drift, synthesize

    config = load_synth_config(config_file, drift=drift, speed=speed)
    folder = synthesize(
        out, seq, scans, seed, config, overwrite=overwrite, progress=True, threads=threads
    )
    click.echo(f"wrote {folder}")
    click.echo(format_summary(sequence_drift(folder)))


@main.command("synth-corpus")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--train",
    "train",
    type=click.IntRange(min=1),
    default=3,
    show_default=True,
    help="Training streets: sequences 00 .. train-1.",
)
@click.option(
    "--val",
    "val",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Validation streets, held out: the sequences after the training ones.",
)
@click.option(
    "--scans", type=click.IntRange(min=1), default=40, show_default=True, help="Scans a street."
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Street i gets seed SEED + i: its scene, drive, noise, drift, layout.",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="TOML file of generator settings that every street starts from.",
)
@click.option("--overwrite", is_flag=True, help="Replace existing sequence folders.")
@click.option(
    "--threads",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Ray-casting threads (0: all cores); the output does not depend on it.",
)
@renamed({"--frames": "--scans"})
def synth_corpus(
    out: Path,
    train: int,
    val: int,
    scans: int,
    seed: int,
    config_file: Path | None,
    overwrite: bool,
    threads: int,
) -> None:
    """Synthesize streets of their own seed, layout and drift, for training and held out."""
    from gtrefine.synth import load_synth_config
    from gtrefine.synth.corpus import format_corpus, synthesize_corpus

    config = load_synth_config(config_file)
    corpus = synthesize_corpus(
        out, (train, val), scans, seed, config, overwrite=overwrite, progress=True, threads=threads
    )
    click.echo(f"wrote {out / 'corpus.json'}")
    click.echo(format_corpus(corpus))


if __name__ == "__main__":
    main()
