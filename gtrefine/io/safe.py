"""Output folders are ours alone: the checks every writer of both packages goes through.

Nothing is written, truncated or deleted through a symbolic link inside an output folder, nor
outside it. The output root itself (``--out``, ``runs/``) may be a link the user made; below it,
``real_dir`` walks every path component without following links and creates what is missing,
``refuse_link`` refuses a file place that is a link or not a regular file, ``open_no_follow``
opens (and creates) a file without following a link at its name, and ``links_inside`` lists the
links among a folder's entries. A full disk or a file-size limit while writing is a
``DiskFullError`` naming the file (``write_error``).
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from gtrefine.errors import DiskFullError, OutOfMemoryError, OutputError, UnsafePathError, UserError

FULL_DISK = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _link_message(path: Path) -> str:
    return (
        f"{path}: a symbolic link inside an output folder; the tools never write, truncate or "
        "delete "
        "through one. Remove the link (or choose another --out)"
    )


def real_dir(
    root: str | os.PathLike,
    *parts: str,
    create: bool = True,
    error: type[UserError] = UnsafePathError,
) -> Path:
    """``root/parts...`` after checking that every component below ``root`` is a real folder (not a
    link), creating the missing ones when ``create``; ``root`` itself may be a link to a folder."""
    folder = Path(root)
    if create:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise error(
                f"{folder}: exists and is not a folder; choose another output folder"
            ) from None
        except OSError as err:
            raise error(
                f"{err.filename or folder}: cannot create the output folder ({err.strerror}); "
                "choose a writable one"
            ) from None
    elif not folder.is_dir():
        return folder.joinpath(*parts)
    for index, part in enumerate(parts):
        folder = folder / part
        try:
            info = os.lstat(folder)
        except FileNotFoundError:
            if not create:
                return folder.joinpath(*parts[index + 1 :])
            try:
                os.mkdir(folder)
            except FileExistsError:  # made by another run just now: checked again below
                pass
            except OSError as err:
                raise error(
                    f"{folder}: cannot create the output folder ({err.strerror}); "
                    "choose a writable one"
                ) from None
            info = os.lstat(folder)
        if stat.S_ISLNK(info.st_mode):
            raise error(_link_message(folder))
        if not stat.S_ISDIR(info.st_mode):
            raise error(
                f"{folder}: exists and is not a folder; move it away or choose another output "
                "folder"
            )
    return folder


def refuse_link(path: str | os.PathLike, error: type[UserError] = UnsafePathError) -> Path:
    """``path`` if nothing is there or a regular file is; a link, folder, pipe or device is
    ``error``."""
    path = Path(path)
    try:
        info = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # nothing there (yet)
        return path
    if stat.S_ISLNK(info.st_mode):
        raise error(_link_message(path))
    if not stat.S_ISREG(info.st_mode):
        raise error(
            f"{path}: not a regular file (a folder, pipe or device is in its place); move it away"
        )
    return path


def open_no_follow(
    path: str | os.PathLike, flags: int, mode: int = 0o644, error: type[UserError] = UnsafePathError
) -> int:
    """``os.open`` that never follows a link at ``path`` (O_NOFOLLOW, also when creating) and
    refuses
    anything but a regular file there (a pipe is opened without blocking, then refused)."""
    path = Path(path)
    try:
        fd = os.open(
            path, flags | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0), mode
        )
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise error(_link_message(path)) from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise error(
            f"{path}: not a regular file (a folder, pipe or device is in its place); move it away"
        )
    os.set_blocking(fd, True)
    return fd


def links_inside(folder: str | os.PathLike, *subfolders: str) -> list[Path]:
    """The symbolic links among the entries of ``folder`` and of its ``subfolders`` (not
    followed)."""
    found: list[Path] = []
    for where in (Path(folder), *(Path(folder) / name for name in subfolders)):
        try:
            entries = list(os.scandir(where))
        except (FileNotFoundError, NotADirectoryError):
            continue
        found += [Path(entry.path) for entry in entries if entry.is_symlink()]
    return sorted(found)


def refuse_links_inside(
    folder: str | os.PathLike, *subfolders: str, error: type[UserError] = UnsafePathError
) -> None:
    links = links_inside(folder, *subfolders)
    if links:
        more = f" (and {len(links) - 1} more)" if len(links) > 1 else ""
        raise error(_link_message(links[0]) + more)


def write_error(path: str | os.PathLike, err: OSError) -> UserError | None:
    """The user error of a failed write of ``path``: a full disk or size limit, or a permission
    (None for anything else, which is re-raised as it is)."""
    if err.errno in FULL_DISK:
        return DiskFullError(
            f"{path}: cannot write it: {os.strerror(err.errno)} (the disk, a quota or the "
            "file-size limit ran out); free space and rerun the same command"
        )
    if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(
            f"{path}: cannot write it ({os.strerror(err.errno)}); choose a writable output folder"
        )
    return None


def check_writable(
    folder: str | os.PathLike, what: str, error: type[UserError] = OutputError
) -> Path:
    """``folder`` (created) if files can be written in it; else ``error`` naming ``what``, before
    any work."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise error(
            f"{what} {err.filename or folder}: cannot create the folder ({err.strerror}); "
            "choose a writable one"
        ) from None
    if not folder.is_dir():
        raise error(f"{what} {folder}: not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise error(f"{what} {folder}: not writable; choose a writable folder")
    return folder


def read_parquet(path: str | os.PathLike):
    """The whole Parquet file as a table, read on this thread only (no Arrow thread pool, which can
    wait forever when a memory limit stops it from starting threads); out of memory is a user
    error."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(path).read(use_threads=False)
    except (MemoryError, pa.ArrowMemoryError) as err:
        raise OutOfMemoryError(
            f"{path}: out of memory while reading it ({err or 'MemoryError'}); raise the "
            "memory limit or use fewer --workers, then rerun the same command"
        ) from None


def relative_to_root(path: str | os.PathLike, root: str | os.PathLike) -> str:
    """``path`` as manifests record it: relative to the output root when it is inside it, so a moved
    or copied root reads its own files (``recorded_path`` reads it back); else absolute."""
    path, root = Path(path).resolve(), Path(root).resolve()
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else str(path)


def recorded_path(value: str, root: str | os.PathLike) -> Path:
    """The file a manifest records as ``value``: under ``root`` when relative (absolute: as it
    is)."""
    path = Path(value)
    return path if path.is_absolute() else Path(root) / path


def read_parquet_of(path: str | os.PathLike, columns: list[str], what: str, fix: str):
    """``read_parquet`` of a file that must hold ``columns`` (a log, a frames table): a truncated,
    foreign or differently shaped file is an ``OutputError`` naming it, its ``what`` and ``fix``."""
    try:
        table = read_parquet(path)
    except OutOfMemoryError:
        raise
    except Exception as err:  # pyarrow raises several types for truncated or foreign files
        first = str(err).strip().splitlines()[0][:160] if str(err).strip() else type(err).__name__
        raise OutputError(
            f"{path}: not a readable {what} (truncated or not Parquet: {first}); {fix}"
        ) from None
    missing = [name for name in columns if name not in table.schema.names]
    if missing:
        raise OutputError(
            f"{path}: not a {what}: no column {', '.join(missing)} "
            f"(it holds {', '.join(table.schema.names) or 'none'}); {fix}"
        )
    return table
