"""Output paths: a command never writes over its own input, nor a file where a folder is.

Every command that writes a file from an input (``pkmcal compensate``, ``pkmcal firmware
import|export``, ``pkmcal engrave gcode|process``, ``pkmcal board``) checks each file it is
about to write with :func:`check_output` before it reads or computes anything, and writes
inside :func:`writing`, so that a failure of the disk names the file being written:

>>> check_output("job.compensated.gcode", "job.gcode").name
'job.compensated.gcode'
>>> check_output("out/../job.gcode", "job.gcode", what="compensated job")  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
pkmcal.common.paths.OutputPathError: the compensated job is the input file: out/../job.gcode resolves to ...

Two paths are the same file when they name the same inode (:func:`os.path.samefile`), so a
symbolic link to the input, a hard link of it, ``..`` and ``.`` components and, on a
case-insensitive file system, another spelling of the name are all caught; a path that does
not exist yet is compared after resolving its symbolic links.
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["OutputPathError", "check_output", "same_file", "writing"]


class OutputPathError(ValueError):
    """A file cannot be written where it was asked for.

    Raised for an output that is one of the inputs, an output that is an existing folder, and
    an error of the operating system while writing it (a full disk, no permission).

    Attributes
    ----------
    path : str
        The output path as given.
    input : str or None
        The input it would overwrite, if that is the reason.
    """

    def __init__(self, message: str, *, path, input=None):
        super().__init__(message)
        self.path = str(path)
        self.input = None if input is None else str(input)


def same_file(a, b) -> str | None:
    """How path ``a`` names the same file as path ``b``, or None if it does not.

    Parameters
    ----------
    a, b : str or os.PathLike
        Two paths; either may not exist.

    Returns
    -------
    relation : str or None
        ``"is"`` (the same path), ``"is a symbolic link to"``, ``"resolves to"`` (the same file
        once ``..``, ``.`` and symbolic links in its folders are resolved), ``"is a hard link
        of"`` (another name of the same inode), or None.
    """
    a, b = Path(a), Path(b)
    if a.absolute() == b.absolute():
        return "is"
    try:
        if a.exists() and b.exists() and os.path.samefile(a, b):
            if a.resolve() != b.resolve():
                return "is a hard link of"
            return "is a symbolic link to" if a.is_symlink() else "resolves to"
        # A path that does not exist yet (``new/../job.gcode``) is compared after resolving:
        # writing it creates the missing folders and then lands on the input.
        if a.resolve() == b.resolve():
            return "resolves to"
    except (OSError, RuntimeError):  # RuntimeError: a loop of symbolic links
        pass
    return None


def check_output(output, *inputs, what: str = "output file") -> Path:
    """Refuse an output path that is one of the inputs, or an existing folder.

    Parameters
    ----------
    output : str or os.PathLike
        The file about to be written.
    *inputs : str, os.PathLike or None
        The files the command reads (None entries are skipped).
    what : str
        What the output is, for the message (``"compensated job"``, ``"height map"``).

    Returns
    -------
    output : Path

    Raises
    ------
    OutputPathError
        The output is the same file as an input (same path, a symbolic link to it, a hard link
        of it, or a path that resolves to it), or an existing folder.
    """
    out = Path(output)
    for inp in inputs:
        if inp is None:
            continue
        relation = same_file(out, inp)
        if relation is not None:
            raise OutputPathError(f"the {what} is the input file: {out} {relation} {inp}; write it to another "
                                  "file (the input is never modified)", path=out, input=inp)
    if out.is_dir():
        raise OutputPathError(f"{out}: the {what} is an existing folder; give the name of a file to write, "
                              f"e.g. {out / 'name'}", path=out)
    return out


@contextlib.contextmanager
def writing(output, what: str = "output file") -> Iterator[None]:
    """Turn an error of the operating system inside the block into one that names ``output``.

    Wrap the writing of a file in it (the reading of the inputs stays outside, or raises its
    own errors naming them): a full disk, a missing permission or a folder in the way then
    reads ``"out.gcode: cannot write the compensated job: No space left on device; it was not
    written ..."`` rather than naming a temporary file or an input.

    Parameters
    ----------
    output : str or os.PathLike
        The file being written.
    what : str
        What it is, for the message.

    Raises
    ------
    OutputPathError
        From any OSError raised in the block (chained to it).
    """
    try:
        yield
    except OSError as exc:
        reason = exc.strerror or str(exc) or type(exc).__name__
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            hint = "free some space (or write to another disk) and run the command again"
        elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            hint = "write to a folder you may write to"
        else:
            hint = "check the path"
        raise OutputPathError(f"{output}: cannot write the {what}: {reason}; it was not written (an existing "
                              f"{Path(output).name} is unchanged): {hint}", path=output) from exc
