"""End-to-end check of one built sequence folder (``gtrefine verify``): the manifest is complete,
every file it records is there with the recorded SHA-256, every frame file reads in full as frames
(finite points, at least one a frame), and the frames present are the frames the manifest says."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from gtrefine.errors import OutputError
from gtrefine.io.manifest import read_manifest
from gtrefine.io.provenance import file_sha256
from gtrefine.io.safe import links_inside
from gtrefine.io.shards import FRAMES_DIR, MANIFEST_NAME, check_frame_file, frame_files


@dataclass
class Verification:
    folder: Path
    frames: int = 0
    files: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _ranges_to_set(ranges: list) -> set[int]:
    return {frame for start, stop in ranges for frame in range(int(start), int(stop))}


def verify_build(folder: str | Path) -> Verification:
    """What is wrong with a built sequence folder, one line per problem naming the file."""
    folder = Path(folder)
    result = Verification(folder)
    path = folder / MANIFEST_NAME
    if not folder.is_dir():
        result.problems.append(f"{folder}: no such build folder")
        return result
    for link in links_inside(folder, FRAMES_DIR, ".parts"):
        result.problems.append(
            f"{link}: a symbolic link inside the build folder (builds never write through "
            "one, and its files are not this build's); remove it and rerun the build"
        )
    try:
        manifest = read_manifest(path, OutputError, "rebuild the folder")
    except OutputError as error:
        result.problems.append(str(error))
        return result
    if manifest is None:
        result.problems.append(f"{path}: missing, so nothing says what the folder should hold")
        return result
    status = manifest.get("status")
    if status != "complete":
        done = manifest.get("frames", {}).get("done_count", 0)
        result.problems.append(
            f"{path}: status {status!r}, not 'complete' ({done} of "
            f"{manifest.get('inputs', {}).get('scans', '?')} frames built)"
        )
    _check_recorded_files(result, manifest)
    present = _check_frame_files(result, manifest)
    said = _ranges_to_set(manifest.get("frames", {}).get("done", []))
    if set(present) != said:
        lost, extra = sorted(said - set(present)), sorted(set(present) - said)
        if lost:
            result.problems.append(
                f"{folder}: {len(lost)} frames in manifest.json are not in any frame file "
                f"(first: {lost[0]})"
            )
        if extra:
            result.problems.append(
                f"{folder}: {len(extra)} frames in the frame files are not in manifest.json "
                f"(first: {extra[0]})"
            )
    result.frames = len(present)
    return result


def _check_recorded_files(result: Verification, manifest: dict) -> None:
    """Every file the manifest records is there with its SHA-256; the frames are in ``frames/``."""
    folder = result.folder
    recorded: dict[str, str] = manifest.get("files", {})
    if not recorded:
        result.problems.append(
            f"{folder / MANIFEST_NAME}: records no file checksums (a build of an older "
            "gtrefine); rerun the same build to record them"
        )
    for key, sha in sorted(recorded.items()):
        file = folder / key
        if not file.is_file():
            result.problems.append(f"{file}: recorded in manifest.json but missing")
        elif file_sha256(file) != sha:
            result.problems.append(
                f"{file}: its SHA-256 differs from the one recorded in manifest.json (damaged)"
            )
        else:
            result.files += 1
    if not (folder / FRAMES_DIR).is_dir() and frame_files(folder):
        result.problems.append(
            f"{folder}: frames in the old layout (beside manifest.json); move them into "
            f"{folder / FRAMES_DIR}/ and rerun the build to record their checksums"
        )


def _check_frame_files(result: Verification, manifest: dict) -> dict[int, Path]:
    """Every frame file reads in full, is recorded, and holds frames of the sequence, each once and
    not empty; returns the file of each frame present."""
    folder = result.folder
    recorded: dict[str, str] = manifest.get("files", {})
    scans = manifest.get("inputs", {}).get("scans")
    present: dict[int, Path] = {}
    for file in frame_files(folder):
        key = file.relative_to(folder).as_posix()
        if recorded and key not in recorded:
            result.problems.append(
                f"{file}: not recorded in manifest.json (left by another run or copied in)"
            )
        try:
            counts = check_frame_file(file)
        except OutputError as error:
            result.problems.append(str(error))
            continue
        for frame, count in counts.items():
            if frame in present:
                result.problems.append(f"{file}: frame {frame} is also in {present[frame].name}")
            present[frame] = file
            if count == 0:
                result.problems.append(f"{file}: frame {frame} holds no points")
            if isinstance(scans, int) and not 0 <= frame < scans:
                result.problems.append(
                    f"{file}: frame {frame} is outside the sequence's 0..{scans - 1}"
                )
    return present
