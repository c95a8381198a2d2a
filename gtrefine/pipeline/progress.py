"""Progress bars on stderr, one kind for every job: a tqdm bar, silent when progress is off.

A job asks ``progress_bar(enabled, ...)`` for each phase and calls its methods (``update``,
``set_postfix``, ``close``, or ``with``) whether or not it is shown, so that no job code tests
for a missing bar.
"""

from __future__ import annotations

from typing import Any

from tqdm import tqdm


def progress_bar(
    enabled: bool, total: int | None, desc: str, unit: str = "scan", initial: int = 0
) -> Any:
    """A bar of ``total`` ``unit``s (None: a counter), starting at ``initial``; hidden unless
    ``enabled``."""
    return tqdm(
        total=total, desc=desc, unit=unit, smoothing=0.1, initial=initial, disable=not enabled
    )
