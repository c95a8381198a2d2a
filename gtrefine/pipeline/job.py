"""What every resumable gtrefine job does around its own work, written once: ``ResumableJob``.

A job (a build, ``SequenceBuild``; a pose refinement, ``PoseRefinement``) owns one output folder
with a JSON manifest. Before it reuses anything there, the manifest's settings and inputs are
compared with this run's, and a folder made otherwise is refused ("made with other settings",
naming every difference) instead of mixing two runs. The folder is locked for the run
(``gtrefine.io.lock``). The manifest's status is ``running`` while the job works and
``interrupted`` (Ctrl-C, SIGTERM) or ``failed`` (an error) if it stops early, never left
``running``; when the machinery running its chunks fails, the error says that what is finished
is kept and that rerunning the same command resumes.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gtrefine.config import migrate_flat_keys
from gtrefine.errors import UserError
from gtrefine.io.atomic import atomic_write_json
from gtrefine.io.lock import BuildLock
from gtrefine.io.manifest import input_differences, read_manifest, setting_differences

RESUME_HINT = "rerun the same command to resume"
COMPARED_INPUTS = ("poses_sha256", "scans", "labels")  # what a changed dataset changes


@dataclass
class ResumableJob:
    """The manifest, lock and status of one job's folder. ``error`` is the job's ``UserError``
    class (``BuildError``, ``PoseError``); ``redo`` ends "delete the folder FOLDER to ...", the fix
    for a manifest that does not read."""

    folder: Path
    manifest_name: str
    error: type[UserError]
    redo: str

    @property
    def manifest_path(self) -> Path:
        return self.folder / self.manifest_name

    def read_manifest(self) -> dict[str, Any] | None:
        """The folder's manifest, None where there is none yet."""
        return read_manifest(
            self.manifest_path, self.error, f"delete the folder {self.folder} to {self.redo}"
        )

    def write_manifest(self, manifest: dict[str, Any]) -> None:
        atomic_write_json(self.manifest_path, manifest)  # strict JSON: no NaN tokens

    def lock(self) -> BuildLock:
        """One run of the job into its folder at a time (refused at once, naming the holder)."""
        return BuildLock(self.folder, self.error)

    def differences(
        self,
        manifest: dict[str, Any],
        settings: dict[str, Any],
        defaults: dict[str, Any],
        inputs: dict[str, Any],
        changed: list[str] = (),
    ) -> list[str]:
        """How this run differs from the one the manifest records: its config ``settings`` (a
        section missing from an older manifest had its value in ``defaults``), its ``inputs``
        (the dataset's poses, scans and labels), and the job's own ``changed`` lines."""
        saved = dict(migrate_flat_keys(manifest.get("config", {}), str(self.manifest_path)))
        for section, default in defaults.items():
            if isinstance(default, dict) and section not in saved:
                saved[section] = default
        found = setting_differences(saved, settings) + list(changed)
        return found + input_differences(manifest.get("inputs", {}), inputs, COMPARED_INPUTS)

    def refuse(self, differences: list[str], made: str, fix: str) -> None:
        """Raises the job's error when ``differences`` is not empty: the folder holds ``made`` (e.g.
        "a build") made with other settings; ``fix`` says what to do instead of mixing the two."""
        if differences:
            raise self.error(
                f"{self.folder} holds {made} made with other settings ({'; '.join(differences)}). "
                f"Resuming would mix the two: {fix}"
            )

    def machinery_failed(self, error: BaseException, kept: str, where: Path) -> UserError:
        """The error to raise when the runner itself fails (the job's own failures are caught per
        chunk)."""
        return self.error(
            f"the parallel run stopped ({type(error).__name__}: {error}). The {kept} finished so "
            "far "
            f"are kept in {where}; {RESUME_HINT}"
        )

    @contextmanager
    def running(self, manifest: dict[str, Any], on_stop: Any = None) -> Iterator[None]:
        """Marks the manifest ``running`` (with this pid) for the block; if the block raises, the
        manifest says ``interrupted`` or ``failed`` with the error (``on_stop(manifest)`` adds what
        the job records then) and the error goes on."""
        manifest["status"] = "running"
        manifest["pid"] = os.getpid()
        manifest.pop("error", None)
        self.write_manifest(manifest)
        try:
            yield
        except BaseException as error:
            interrupted = isinstance(error, (KeyboardInterrupt, SystemExit))
            manifest["status"] = "interrupted" if interrupted else "failed"
            manifest["error"] = f"{type(error).__name__}: {error}"
            if on_stop is not None:
                on_stop(manifest)
            manifest.pop("pid", None)
            try:
                self.write_manifest(manifest)
            except OSError:  # recording the stop must not hide why it stopped
                pass
            raise
        manifest.pop("pid", None)
