"""Atomic file writes: the last step, from a temporary file in the target's folder to its name.

``tempfile.mkstemp`` creates its file readable by its owner only (mode 0600); a file renamed
into place from it would keep that mode. :func:`publish` gives the temporary file the mode an
ordinary ``open(path, "w")`` would have (0666 less the process's umask) and renames it, so a
reader sees either the old file or the complete new one, never a half-written one. The file's
data is flushed to disk (``fsync``) before the rename and the folder after it, so a power cut
cannot leave an empty file in place of the last good one.
:func:`atomic_path` wraps the whole pattern for a writer; :func:`check_output` checks, before a
long render, that a command's output can be written at all.
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import UsageError


def default_file_mode() -> int:
    """0666 less the current umask (the mode ``open(path, "w")`` gives a new file)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def fsync_file(path: str | Path) -> None:
    """Flush a closed file's data to disk (a read-only descriptor suffices on POSIX)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_folder(folder: str | Path) -> None:
    """Flush a folder's entries (a rename in it) to disk, where the OS lets a folder be opened
    (not on Windows, where this does nothing)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems refuse fsync on a folder; the rename has still happened
    finally:
        os.close(fd)


def publish(tmp: str | Path, path: str | Path) -> None:
    """Flush ``tmp`` to disk, give it the default file mode and rename it to ``path`` (atomic on
    one filesystem), then flush the folder that holds the new name."""
    fsync_file(tmp)
    os.chmod(tmp, default_file_mode())
    os.replace(tmp, path)
    fsync_folder(Path(path).parent)


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[str]:
    """The name of a temporary file beside ``path`` to write to. When the block ends normally the
    file is put in place with :func:`publish`; when it raises (Ctrl-C included) the temporary
    file is removed and ``path`` is left as it was. ``mkstemp``'s OSError (a missing or
    read-only folder) is raised on entry."""
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=suffix, dir=folder)
    os.close(fd)
    try:
        yield tmp
        publish(tmp, p)
    finally:
        if os.path.exists(tmp):
            try:
                os.unlink(tmp)
            except OSError:
                pass


def check_writable_folder(folder: str | Path) -> None:
    """Create ``folder`` (and its parents) if missing and prove that a file can be created in
    it, as :func:`atomic_path` will: a temporary file is made there and removed at once. Raises
    OSError (a path component that is a file, no permission, a read-only filesystem)."""
    f = Path(folder)
    f.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".glasspt-write-check.", dir=f)
    os.close(fd)
    os.unlink(tmp)


def check_writable_file(path: str | Path) -> None:
    """:func:`check_writable_folder` for ``path``'s folder, and ``path`` itself must not be a
    folder. Raises OSError."""
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(p))
    check_writable_folder(p.parent)


def check_output(flag: str, path: str | Path, folder: bool = False) -> None:
    """Raise a one-line :class:`glasspt.errors.UsageError` now, before any sample, if the file
    ``path`` (with ``folder``: the folder ``path``) cannot be written; missing folders are
    created. ``flag`` names the command-line option in the message."""
    try:
        (check_writable_folder if folder else check_writable_file)(path)
    except OSError as e:
        raise UsageError(f"{flag}: cannot write {path}: {e.strerror or e}") from None
