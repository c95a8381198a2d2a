"""The run options of a cdmodels command: settings that belong to one invocation, not to a model's
config. The CLI builds one frozen ``RunOptions`` and passes it down; nothing is set process-wide."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RunOptions:
    device: str = "auto"  # auto (cuda when available), cpu or cuda
    # The user's sonata.pth: the only Sonata file that a checkpoint selecting the sonata encoder may
    # load (--sonata-checkpoint). A path stored in a checkpoint is never loaded.
    sonata_checkpoint: str | None = None
    progress: bool = True  # progress bars on long loops
    allow_partial: bool = (
        False  # read gtrefine builds whose manifest is not complete (--allow-partial)
    )
