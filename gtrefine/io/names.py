"""Names that become files or folders: a value read from a checkpoint, config, manifest or the
command line is used as one path component only, so that it can never point outside its folder."""

from __future__ import annotations

import re

from gtrefine.errors import UserError

# Letters, digits and . _ - (no separator, no leading dot so no "..", "." or hidden files).
PLAIN_NAME = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,127}$")


def plain_name(value: object, what: str, error: type[UserError] = UserError) -> str:
    """``value`` if it is a plain file name (letters, digits, ``._-``, not starting with a dot, at
    most
    128 characters, so no ``/``, ``\\``, ``..`` or absolute path); else ``error`` naming
    ``what``."""
    text = str(value)
    if not isinstance(value, (str, int)) or not PLAIN_NAME.match(text):
        raise error(
            f"{what} = {text!r}: not a plain name (use letters, digits, '.', '_' and '-', not "
            "starting with "
            "a dot; no '/', '\\' or '..'), since it becomes a file or folder name"
        )
    return text


# Folders under an output root that are not builds: the poses refined once per sequence and the
# quality reports. A build of one of these names would write into them.
RESERVED_BUILD_NAMES = ("poses", "quality")


def build_name(value: object, what: str, error: type[UserError] = UserError) -> str:
    """A plain name (``plain_name``) that is not one of ``RESERVED_BUILD_NAMES`` (in any case)."""
    name = plain_name(value, what, error)
    if name.lower() in RESERVED_BUILD_NAMES:
        raise error(
            f"{what} = {name!r}: reserved (OUT/{name.lower()}/ holds "
            f"{'the refined poses' if name.lower() == 'poses' else 'the quality reports'}); "
            "choose another name"
        )
    return name
