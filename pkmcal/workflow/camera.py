"""Calibrating a rig's camera (notebook 01): the photos of the board, and the intrinsics file.

:func:`take_calibration_photos` is the operator's part with a real camera: hold the
small calibration board in front of it, move it to a new pose when told, and a
photo is kept only if the whole board is in it. :func:`save_intrinsics` writes the
intrinsics and, for a real rig, the ``rig.json`` beside them that
:func:`pkmcal.workflow.recordings.recorded_on` reads, so that notebooks 03 to 06
take the intrinsics of their own rig.

On the simulator :func:`pkmcal.sim.camera.render_calibration_views` renders the
photos instead. Nothing here prints: the operator's prompts go to ``notify``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from pkmcal.common.atomic import atomic_write
from pkmcal.vision.intrinsics import Intrinsics, find_chessboard

__all__ = ["take_calibration_photos", "save_intrinsics", "RIG_NOTE"]

# The file beside an intrinsics file that names the rig it was calibrated on
# (read by pkmcal.workflow.recordings.recorded_on).
RIG_NOTE = "rig.json"


def take_calibration_photos(rig, n_views: int, pattern, *, pause: float = 4.0, folder=None, tries: int | None = None,
                            leds: str = "leds", notify: Callable[[str], None] | None = None,
                            sleep: Callable[[float], None] = time.sleep) -> list[np.ndarray]:
    """Photos of the calibration board held in front of the rig's camera, each showing the whole board.

    Before every photo the operator is told to move the board to a new pose
    and hold it still, and gets ``pause`` seconds to do it; a photo in which
    :func:`~pkmcal.vision.intrinsics.find_chessboard` does not find the whole
    pattern is taken again. The rig's LEDs light the board meanwhile (and are
    switched off afterwards, also on an error).

    Parameters
    ----------
    rig : Rig
        With a ``camera`` (``grab()`` -> image) and a ``machine`` with the
        output ``leds``.
    n_views : int
        Photos wanted (10 to 20 is usual).
    pattern : (2,) ints
        Inner corners of the board (columns, rows), e.g. ``(9, 6)``.
    pause : float
        Time to move the board before each photo [s].
    folder : path, optional
        If given, every photo kept is saved there as ``view00.png``,
        ``view01.png``, ... (lossless, atomically), so the calibration can be
        done again from the files.
    tries : int, optional
        Photos taken at most; default ``3 * n_views``.
    leds : str
        Name of the LED output of ``rig.machine``.
    notify : callable, optional
        ``notify(message)`` receives the operator's prompts (a notebook passes
        ``print``); default: none.
    sleep : callable
        ``sleep(seconds)``; tests pass one that does not wait.

    Returns
    -------
    list of (H, W) ndarray
        The photos kept, as the camera gave them; ``n_views`` of them.

    Raises
    ------
    RuntimeError
        Fewer than ``n_views`` photos showed the whole board in ``tries``
        photos; the message says what to check.
    """
    if isinstance(n_views, bool) or int(n_views) != n_views or n_views < 1:
        raise ValueError(f"take_calibration_photos: n_views must be a whole number >= 1, got {n_views!r}")
    if not (np.isfinite(pause) and pause >= 0):
        raise ValueError(f"take_calibration_photos: pause must be a time >= 0 [s], got {pause!r}")
    n_views = int(n_views)
    tries = 3 * n_views if tries is None else int(tries)
    tell = notify if notify is not None else (lambda message: None)
    pattern = tuple(int(n) for n in pattern)
    folder = None if folder is None else Path(folder)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    views: list[np.ndarray] = []
    rig.machine.set_output(leds, 1.0)
    try:
        for _ in range(tries):
            if len(views) == n_views:
                break
            tell(f"photo {len(views) + 1} of {n_views}: move the board to a new pose and hold it still ({pause:g} s)")
            sleep(pause)
            frame = rig.camera.grab()
            if find_chessboard(frame, pattern) is None:
                tell(f"  the whole {pattern[0]} x {pattern[1]} board is not in this photo: once more")
                continue
            if folder is not None:
                ok, png = cv2.imencode(".png", frame)
                if not ok:
                    raise RuntimeError(f"photo {len(views)} could not be encoded as PNG for {folder} "
                                       f"(shape {frame.shape}, dtype {frame.dtype})")
                atomic_write(folder / f"view{len(views):02d}.png", png.tobytes())
            views.append(frame)
    finally:
        rig.machine.set_output(leds, 0.0)
    if len(views) < n_views:
        raise RuntimeError(
            f"only {len(views)} of {n_views} photos showed the whole board (PATTERN = {pattern} inner corners) in "
            f"{tries} tries: check that the whole board is in view, sharp and evenly lit, and that PATTERN counts "
            "the inner corners; then run this cell again")
    return views


def save_intrinsics(intrinsics: Intrinsics, path, *, rig=None, rig_file=None) -> Path:
    """Save the intrinsics (atomically) and, for a real rig, the note naming the rig beside them.

    Parameters
    ----------
    intrinsics : Intrinsics
    path : path
        The JSON file to write (its folder is created).
    rig : Rig, optional
        The rig the camera belongs to: a ``rig.json`` (:data:`RIG_NOTE`) with its
        ``name``, ``rig_file`` and the camera's description (``rig.info["camera"]``)
        goes beside ``path``. None (the simulator): no note.
    rig_file : path, optional
        The rig file the rig was opened from, recorded in the note.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    intrinsics.save(path)
    if rig is not None:
        note = {"rig": rig.name, "rig_file": None if rig_file is None else str(rig_file),
                "camera": rig.info.get("camera")}
        atomic_write(path.with_name(RIG_NOTE), json.dumps(note, indent=1, default=str))
    return path
