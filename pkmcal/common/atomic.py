"""Atomic file replacement: a crash leaves either the old file or the new one, never half of one.

Every writer of the package (sessions, error maps, compensations, figures,
images, the printable board) goes through :func:`atomic_open`.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

__all__ = ["atomic_open", "atomic_write", "fsync_dir"]


def fsync_dir(folder) -> None:
    """Make a rename or a new entry in ``folder`` durable (where the OS allows)."""
    if os.name == "nt":  # pragma: no cover - directories cannot be opened on Windows
        return
    try:
        fd = os.open(Path(folder) if str(folder) else ".", os.O_RDONLY)
    except OSError:  # pragma: no cover
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on directories
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path, *, mkdir: bool = True):
    """Open a binary file that replaces ``path`` when the block ends without error.

    The temporary file sits next to ``path`` (same filesystem, so the rename is
    atomic) and is created with mode 0666 less the umask, like an ordinary
    file (``tempfile`` would make it owner-only). On an error the temporary
    file is removed and ``path`` is untouched.
    """
    path = Path(path)
    if mkdir:
        path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def atomic_write(path, data: bytes | str) -> None:
    """Replace ``path`` with ``data`` (str is written as UTF-8) atomically."""
    with atomic_open(path) as fh:
        fh.write(data.encode("utf-8") if isinstance(data, str) else data)
