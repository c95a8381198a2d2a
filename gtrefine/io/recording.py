"""Rerun recordings (``.rrd``) that a person scrubs through: opened, written atomically, closed.

rerun-sdk is an optional extra (``pip install 'clouddiffusion[view]'``): nothing else in the
package imports it, and ``require_rerun`` says in one line what to install when it is missing.

A recording has one timeline, ``frame`` (wall-clock ``log_time`` is switched off, so the same
build gives the same data). It is written to ``FILE.rrd.partial`` and renamed to ``FILE.rrd``
only once it is complete: a recording cut short never has the final name.

Analytics: the viewer (not the SDK that writes recordings) sends usage statistics unless the user
ran ``rerun analytics disable``; a viewer started with ``CI`` set sends none (``viewer_env``). The
project's own runs and tests start viewers only with that environment.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from gtrefine.errors import OutputError, RerunMissing

TIMELINE = "frame"
INSTALL_HINT = (
    "rerun-sdk is not installed: pip install 'clouddiffusion[view]' "
    "(in this checkout: .venv/bin/python -m pip install 'rerun-sdk>=0.46')"
)
PARTIAL_SUFFIX = ".partial"
DEFAULT_POINT_BUDGET = 40_000


def require_rerun() -> Any:
    """The ``rerun`` module, or ``RerunMissing`` saying what to install."""
    try:
        import rerun
    except ImportError:
        raise RerunMissing(INSTALL_HINT) from None
    return rerun


def viewer_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a viewer this project starts: Rerun's analytics switch off for it alone.

    Rerun's analytics skip runs where ``CI`` is set (its re_analytics crate);
    ``FORCE_RERUN_ANALYTICS`` would override that, so it is dropped. The user's own ``rerun`` is
    left as they configured it.
    """
    env = dict(os.environ if base is None else base)
    env["CI"] = "1"
    env.pop("FORCE_RERUN_ANALYTICS", None)
    return env


def check_rrd_path(path: str | os.PathLike) -> Path:
    """``path`` if a recording may go there: ``*.rrd``, not a link, in an existing folder."""
    path = Path(path)
    if path.suffix != ".rrd":
        raise OutputError(f"{path}: a Rerun recording is written as .rrd; name it *.rrd")
    if path.is_symlink():
        raise OutputError(
            f"{path}: is a symbolic link; name a plain file (links are never followed)"
        )
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; name the .rrd file to write")
    if not path.parent.is_dir():
        raise OutputError(f"{path.parent}: no such folder for the recording; create it first")
    return path


class Recording:
    """One ``.rrd`` file being written: ``log`` at a frame or statically, then ``close``.

    Used as a context manager; leaving it by an exception removes the partial file.
    """

    def __init__(self, path: str | os.PathLike, application: str):
        self.rr = require_rerun()
        self.path = check_rrd_path(path)
        self.partial = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self.stream = self.rr.RecordingStream(application)
        self.stream.set_log_time_enabled(False)
        self.stream.save(str(self.partial))

    def at(self, frame: int) -> None:
        """Log what follows at ``frame``; what the previous frame logged is written out first, so
        the SDK's queue holds one frame, however long the recording."""
        self.stream.flush()
        self.stream.set_time(TIMELINE, sequence=int(frame))

    def log(self, entity: str, archetype: Any, static: bool = False) -> None:
        self.stream.log(entity, archetype, static=static)

    def close(self) -> Path:
        self.stream.flush()
        self.stream.disconnect()
        os.replace(self.partial, self.path)
        return self.path

    def abandon(self) -> None:
        self.stream.disconnect()
        self.partial.unlink(missing_ok=True)

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.abandon()


def thin(points: np.ndarray, budget: int) -> np.ndarray:
    """At most ``budget`` of ``points``: every k-th in stored order (all if fewer)."""
    if budget <= 0 or len(points) <= budget:
        return points
    step = -(-len(points) // budget)
    return points[::step]


def height_colors(points: np.ndarray, low: float = -2.5, high: float = 3.0) -> np.ndarray:
    """(N, 3) uint8 colours by height z, from blue (``low`` m) through green to red (``high`` m)."""
    t = np.clip((np.asarray(points[:, 2], dtype=np.float64) - low) / (high - low), 0.0, 1.0)
    red = np.clip(2.0 * t - 1.0, 0.0, 1.0)
    blue = np.clip(1.0 - 2.0 * t, 0.0, 1.0)
    green = 1.0 - red - blue
    return (np.stack([red, green, blue], axis=1) * 255).astype(np.uint8)


def cloud(
    rr: Any,
    points: np.ndarray,
    budget: int,
    color: tuple[int, int, int] | None = None,
    radius: float = 0.04,
) -> Any:
    """A ``Points3D`` of at most ``budget`` points, coloured by height or all in ``color``."""
    kept = np.ascontiguousarray(thin(np.asarray(points), budget), dtype=np.float32)
    colors = (
        height_colors(kept) if color is None else [color]
    )  # one colour: stored once, not per point
    return rr.Points3D(kept, colors=colors, radii=radius)
