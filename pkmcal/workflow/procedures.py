"""Measurement procedures: drive a Rig over a grid and record into a Session.

The procedures know only the device Protocols (:mod:`pkmcal.drivers.base`):
the same code runs the simulated twin and a real machine.

z scan (the paper's section 2.1, Figure 1): the digital indicator sits on the
effector with its spindle along the tool axis. At each grid point the machine
moves above the point at the retreat height, feeds down onto the table, waits
until it has stopped and settled, reads the indicator, and retreats. Feeding
from above at every point loads the carriages the same way each time, so
backlash adds a constant that the datum removes. Before the grid, the machine
touches the datum point (the grid centre) a few times: its mean reading is the
zero of the map.

Every scan's session records what defines its measurement: the plan (grid,
cycles, settings, compensation) as its identity, and the setup (the machine,
the rig file, the tool, the versions: :func:`pkmcal.drivers.rig.rig_fingerprint`)
as its fingerprint. A resume with another plan or setup is refused, naming the
field that differs, so a session never holds readings of two machines.

Machine time
------------
``info.measurement_time_s`` of a scan's session is the machine (clock) time of
its stops, summed over the runs that made it. A run notes where its time
starts (``info.run_started``) before its first stop. A run that completes the
session counts to its end; one that stops part-way (an error, Ctrl-C) counts
to its last record, and so does one that is killed, whose time the next resume
takes from the records: the stop under way is taken again, so its time is
counted once. The homing that a resume needs before it goes on is not
measurement, and is kept apart as ``info.recovery_time_s``. So a session
interrupted and resumed reports the time of an uninterrupted one, to within
the approach from the home position to the stop where it goes on.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from pkmcal.common.atomic import atomic_write
from pkmcal.common.images import encode_png
from pkmcal.drivers.base import CompensatedMachine, DeviceError, IndicatorError, Rig
from pkmcal.drivers.rig import rig_fingerprint
from pkmcal.drivers.safety import SafeCompensatedMachine
from pkmcal.session import Session, SessionError
from pkmcal.vision.corners import DetectionFailure
from pkmcal.vision.spot import locate_spot_weighted
from pkmcal.workspace import CircularGrid, cycle_plan

__all__ = ["Z_COLUMNS", "ZScanSettings", "IndicatorRangeError", "z_plan", "run_z_scan", "datum_index",
           "session_grid", "XY_COLUMNS", "XYScanSettings", "xy_plan", "run_xy_scan", "take_image_pair",
           "SCAN_KEY", "IMAGE_STORAGE", "image_storage", "crop_window", "crop_image_pair", "discard_xy_images"]

Z_COLUMNS = ["phase", "cycle", "direction", "seq", "point", "x", "y", "z", "reading", "t_sim", "t_wall"]
SCAN_KEY = ["phase", "cycle", "seq"]
"""The columns that tell a scan's records apart: one record per stop of the plan."""


class IndicatorRangeError(RuntimeError):
    """A reading at the end of the indicator's travel: no contact, or bottomed out."""


@dataclass(frozen=True)
class ZScanSettings:
    """How the z scan moves and reads.

    retreat : height of the approach and retreat moves above the grid plane [mm];
        it must exceed the spindle preload plus the largest z error so the tip
        lifts off the table between points.
    feed_speed : speed of the feed onto the table [mm/s].
    datum_touches : touches at the datum point before the scan.
    read_retries : extra attempts when the indicator answers nothing.
    range_margin : readings within this distance of either end of the travel are
        refused [mm].
    """

    retreat: float = 10.0
    feed_speed: float = 10.0
    datum_touches: int = 10
    read_retries: int = 2
    range_margin: float = 0.05

    def to_dict(self) -> dict:
        return dict(vars(self))



def _compensated(rig: Rig, compensation):
    """The rig's machine driven through a compensation.

    A rig opened from a rig file carries ``max_correction`` and ``envelope``: then every
    compensated command is checked before it is sent (a corrupt compensation file is
    refused, nothing leaves the envelope). Simulated rigs have neither.
    """
    limit = getattr(rig, "max_correction", None)
    if limit is None:
        return CompensatedMachine(rig.machine, compensation)
    return SafeCompensatedMachine(rig.machine, compensation, max_correction=limit,
                                  envelope=getattr(rig, "envelope", None))

def datum_index(grid: CircularGrid) -> int:
    """Index of the grid point nearest the grid centre (the datum)."""
    return int(np.argmin(np.linalg.norm(grid.points[:, :2] - np.asarray(grid.center), axis=1)))


def z_plan(grid: CircularGrid, cycles: int, directions: str, datum_touches: int) -> list[tuple]:
    """Every reading of a z scan in order: (phase, cycle, direction, seq, point)."""
    d = datum_index(grid)
    plan = [("datum", -1, "datum", k, d) for k in range(int(datum_touches))]
    for c, direction, order in cycle_plan(grid, cycles, directions):
        plan += [("scan", c, direction, k, int(p)) for k, p in enumerate(order)]
    return plan


def run_z_scan(rig: Rig, session_path, grid: CircularGrid, *, cycles: int = 6, directions: str = "blocks",
               settings: ZScanSettings | None = None, compensation=None, resume: bool = False,
               progress: bool = True, kind: str = "z", info: dict | None = None,
               plane: dict | None = None) -> Session:
    """Scan the table with the indicator and record every raw reading.

    Parameters
    ----------
    rig : Rig
        Needs ``machine`` and ``indicator``.
    session_path : path
        Session folder (created; or continued with ``resume=True``).
    grid : CircularGrid
        Grid points r^d [mm] at the measurement height ``grid.z``.
    cycles, directions : see :func:`pkmcal.workspace.cycle_plan` (the paper: 6, "blocks").
    settings : ZScanSettings
    compensation : Compensation, optional
        When given, every move goes through it (a verification run).
    resume : bool
        Continue a session that stopped part-way: readings on disk are kept and
        not taken again.
    progress : bool
        Show a ``tqdm`` progress bar.
    plane : dict, optional
        The measuring plane the session is on, as its operator set it
        (:meth:`pkmcal.workflow.planes.PlaneSetup.to_dict`): recorded in the session's
        fingerprint (``fingerprint.plane``), so that a resume on another plane is refused.

    Returns
    -------
    Session
        The (finished) session; its records hold one row per reading.

    Raises
    ------
    IndicatorRangeError
        A reading at the end of the travel; names the grid point. The readings
        before it are on disk, but relative to the indicator's setting and the
        measurement height: fix the setup and scan into a new session (a resume
        with another machine spec or grid is refused).
    """
    s = settings or ZScanSettings()
    if rig.indicator is None:
        raise ValueError("the rig has no indicator; the z scan needs one")
    rig.check_grid(grid)
    plan = z_plan(grid, cycles, directions, s.datum_touches)
    session, todo = _open_scan(rig, session_path, grid, plan, Z_COLUMNS, kind, resume, info, ("indicator",), plane,
                               procedure="z-scan", cycles=int(cycles), directions=directions,
                               settings=s.to_dict(), compensation=_comp_name(compensation))
    machine = _compensated(rig, compensation) if compensation is not None else rig.machine
    points = grid.points
    up = np.array([0.0, 0.0, s.retreat])
    t_start = rig.clock.now()
    try:
        t_start = _start_run(rig, machine, session, todo)
        for phase, cycle, direction, seq, point in _stops(todo, progress, kind):
            p = points[point]
            # The datum is always touched without compensation: it is the zero of
            # the machine frame, the same one the calibration scan was referenced to.
            m = rig.machine if phase == "datum" else machine
            m.move_to(p + up)
            m.move_to(p, speed=s.feed_speed)
            m.wait_until_stopped()
            reading = _read(rig, s, point, p)
            session.append({"phase": phase, "cycle": cycle, "direction": direction, "seq": seq, "point": point,
                            "x": p[0], "y": p[1], "z": p[2], "reading": reading, "t_sim": rig.clock.now(),
                            "t_wall": time.time()})
            m.move_to(p + up)
    except BaseException:
        _close_scan(session, rig.clock.now() - t_start, finished=False)
        raise
    _close_scan(session, rig.clock.now() - t_start, finished=True)
    return session


def _start_run(rig: Rig, machine, session: Session, todo: list) -> float:
    """Home the machine if any stop is left; return the clock time where this run's measurement starts.

    A session that is already complete does not move the machine. The start is noted in the
    session before the first stop, so that the time of a run that is killed is not lost (see
    "Machine time" in the module docstring); the homing of a resume is recovery, not measurement.
    """
    t = rig.clock.now()
    if not todo:
        return t
    resumed = session.count > 0
    machine.home()
    recovery = {}
    if resumed:
        t_homed = rig.clock.now()
        recovery = {"recovery_time_s": _info_number(session, "recovery_time_s") + (t_homed - t)}
        t = t_homed
    session.update_info(run_started={"t_sim": t, "records": session.count}, **recovery)
    return t


def _stops(todo, progress: bool, kind: str):
    """The remaining stops ``(phase, cycle, direction, seq, point)`` of a scan, behind a progress bar."""
    yield from tqdm(todo, disable=not progress, desc=f"{kind} scan", unit="pt")


def _open_scan(rig: Rig, session_path, grid: CircularGrid, plan: list, columns: list, kind: str, resume: bool,
               info: dict | None, devices: tuple, plane: dict | None, **identity) -> tuple[Session, list]:
    """Open (or resume) a scan's session; return it with the stops still to do.

    ``identity`` (procedure, cycles, settings, compensation, ...) must match on
    resume, with the grid and the machine: a session belongs to one plan. So must the
    fingerprint of the rig with the tools in ``devices``, and the measuring ``plane`` when one is
    given: a session belongs to one setup.
    The time of a run that was killed is taken into the session's measurement time."""
    ident = {"procedure": identity.pop("procedure"), "grid": grid.to_dict(), "points": grid.size,
             **identity, "machine": rig.name}
    meta = {"rig": rig.info, "readings_planned": len(plan), **(info or {})}
    fingerprint = rig_fingerprint(rig, devices)
    if plane is not None:
        fingerprint["plane"] = dict(plane)
    session = Session.open(session_path, kind=kind, columns=columns, identity=ident, info=meta, resume=resume,
                           fingerprint=fingerprint, key=SCAN_KEY)
    try:
        _recover_time(session)
    except BaseException:
        session.close()
        raise
    done = session.done(SCAN_KEY)
    return session, [p for p in plan if (p[0], p[1], p[3]) not in done]


def _recover_time(session: Session) -> None:
    """Take the time of a run that did not complete the session (its start noted) into the measurement time.

    Its time runs from its noted start to its last record: the stop that was under way is taken
    again by the resume, which counts its time.
    """
    run = session.metadata["info"].get("run_started")
    if not isinstance(run, dict):
        return
    start, first = run.get("t_sim"), run.get("records")
    part = 0.0
    if isinstance(start, (int, float)) and isinstance(first, int) and 0 <= first:
        times = session.records()["t_sim"].to_numpy(dtype=float)[first:]
        if times.size and np.isfinite(times[-1]) and times[-1] > start:
            part = float(times[-1] - start)
    session.update_info(measurement_time_s=_info_number(session, "measurement_time_s") + part, run_started=None)


def _info_number(session: Session, name: str) -> float:
    value = session.metadata.get("info", {}).get(name)
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else 0.0


def _close_scan(session: Session, seconds: float, *, finished: bool) -> None:
    """Add this run's measurement time to the session, mark it finished if it is, close it.

    ``seconds`` is the run's whole time; a run that stops part-way counts to its last record
    instead (see "Machine time" in the module docstring).
    """
    try:
        if finished:
            session.finish(measurement_time_s=_add_time(session, seconds), run_started=None)
        else:
            _recover_time(session)
    finally:
        session.close()


def _add_time(session: Session, seconds: float) -> float:
    return float(session.metadata.get("info", {}).get("measurement_time_s", 0.0)) + float(seconds)


def _read(rig: Rig, s: ZScanSettings, point: int, p: np.ndarray) -> float:
    where = f"grid point {point} ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f})"
    for attempt in range(s.read_retries + 1):
        try:
            value = float(rig.indicator.read())
            break
        except IndicatorError as exc:
            if attempt == s.read_retries:
                raise IndicatorError(f"{exc} at {where}, {attempt + 1} attempts; check the cable and the "
                                     "converter, then resume the session") from None
    travel = float(rig.indicator.travel)
    if value <= s.range_margin:
        raise IndicatorRangeError(
            f"indicator reads {value:.3f} mm at {where}: the spindle does not touch the table. Lower the "
            "measurement height (grid z) or set the indicator with more preload, then start a new session: "
            "the readings so far are relative to the present setting, so a resume cannot continue them.")
    if value >= travel - s.range_margin:
        raise IndicatorRangeError(
            f"indicator reads {value:.3f} mm at {where}, the end of its {travel} mm travel: the machine is "
            "pressing it in too far. Raise the measurement height or reduce the preload, then start a new "
            "session: the readings so far are relative to the present setting.")
    return value


def session_grid(session_or_path) -> CircularGrid:
    """The grid a session was measured on (from its metadata).

    Parameters
    ----------
    session_or_path : Session or path-like
        A loaded session, or its folder.

    Returns
    -------
    CircularGrid

    Raises
    ------
    SessionError
        ``identity.grid`` is missing, not an object, or not a valid grid; the message names
        ``metadata.json``, the field (``identity.grid`` and the grid field within it) and the value.
    """
    session = session_or_path if isinstance(session_or_path, Session) else Session.load(session_or_path)
    meta = session.path / "metadata.json"
    grid = session.metadata.get("identity", {}).get("grid")
    if not isinstance(grid, dict):
        raise SessionError(f"{meta}: field 'identity.grid' is missing or not an object; "
                           "it is written by the scan and names the grid the session was measured on: restore "
                           "the file from a backup, or measure the session again", path=session.path)
    try:
        return CircularGrid.from_dict(grid, where=f"{meta}, field 'identity.grid'")
    except ValueError as exc:
        raise SessionError(f"{exc}. The grid is written by the scan: restore the file from a backup, or measure "
                           "the session again", path=session.path) from None



# ---------------------------------------------------------------------------- x-y scan

XY_COLUMNS = ["phase", "cycle", "direction", "seq", "point", "x", "y", "z", "laser_png", "led_png",
              "t_sim", "t_wall"]


IMAGE_STORAGE = ("full", "crop", "none")
"""How an x-y scan stores its images (:class:`XYScanSettings` ``image_storage``):

- ``"full"``: both images of every stop, lossless, as the camera gave them (about 570 KB a stop
  for the simulated 700 x 875 px camera);
- ``"crop"``: the same images, but only a ``crop_px`` square around the laser spot is kept; the
  rest of each image is stored as one flat grey level (the median of the kept square), which PNG
  stores in almost no bytes. The image keeps its size, so its pixel coordinates, the intrinsics
  and every later step are unchanged: processing measures the spot with the corners inside the
  square only (x-y results within a few micrometres of the full images', see the tests);
- ``"none"``: the images are written in full for the processing, and are not meant to be kept:
  :func:`discard_xy_images` deletes them once ``xy_results.csv`` is written.
"""


@dataclass(frozen=True)
class XYScanSettings:
    """How the x-y scan moves, lights the board and stores its images.

    laser_output, led_output : names of the controller outputs that switch the
        laser pointer and the LEDs (the paper switches them from the controller).
    png_compression : PNG compression level 0-9 (1: fast, images are noisy anyway).
    image_storage : ``"full"``, ``"crop"`` or ``"none"`` (see :data:`IMAGE_STORAGE`).
    crop_px : side of the square kept around the spot with ``image_storage="crop"`` [px]; it
        must hold the spot's square of the board and its neighbours' corners (at least about
        2.5 squares of the board in the image: 480 px for the simulated camera's 175 px squares).
    """

    laser_output: str = "laser"
    led_output: str = "leds"
    png_compression: int = 1
    image_storage: str = "full"
    crop_px: int = 480

    def __post_init__(self):
        if self.image_storage not in IMAGE_STORAGE:
            raise ValueError(f"image_storage must be one of {', '.join(map(repr, IMAGE_STORAGE))}, got "
                             f"{self.image_storage!r}")
        if isinstance(self.crop_px, bool) or not isinstance(self.crop_px, (int, np.integer)) or self.crop_px < 64:
            raise ValueError(f"crop_px must be a whole number of pixels of at least 64, got {self.crop_px!r}: "
                             "the square kept around the spot must hold its square of the board")
        if isinstance(self.png_compression, bool) or not isinstance(self.png_compression, (int, np.integer)) \
                or not 0 <= self.png_compression <= 9:
            raise ValueError(f"png_compression must be a PNG compression level 0 to 9, got {self.png_compression!r}")

    def to_dict(self) -> dict:
        """The settings as the session's ``identity.settings`` holds them.

        ``image_storage`` and ``crop_px`` appear only when the images are not stored in full, so
        that a session measured before these options existed resumes with the default settings.
        """
        d = dict(vars(self))
        if self.image_storage == "full":
            del d["image_storage"], d["crop_px"]
        elif self.image_storage == "none":
            del d["crop_px"]
        return d

    def images_info(self) -> dict:
        """What the session's ``info.images`` records about its images (:func:`image_storage`)."""
        out = {"storage": self.image_storage, "png_compression": int(self.png_compression)}
        if self.image_storage == "crop":
            out.update(crop_px=int(self.crop_px), outside="the median grey level of the kept square",
                       centre="the laser spot (locate_spot_weighted); a stop whose spot is not found is kept in full")
        return out


def image_storage(session_or_path) -> dict:
    """How an x-y session stored its images.

    Parameters
    ----------
    session_or_path : Session or path-like
        An x-y session (loaded, or its folder).

    Returns
    -------
    dict
        ``storage`` (``"full"``, ``"crop"`` or ``"none"``, see :data:`IMAGE_STORAGE`),
        ``png_compression``, and for ``"crop"`` ``crop_px`` [px]; ``present`` (bool) says
        whether the session folder still holds its ``images/``. A session measured before the
        option existed stored its images in full.
    """
    session = session_or_path if isinstance(session_or_path, Session) else Session.load(session_or_path)
    info = session.metadata.get("info", {}).get("images")
    settings = session.metadata.get("identity", {}).get("settings") or {}
    if isinstance(info, dict) and info.get("storage") in IMAGE_STORAGE:
        out = dict(info)
    else:
        out = {"storage": settings.get("image_storage", "full"),
               "png_compression": settings.get("png_compression", 1)}
        if out["storage"] == "crop":
            out["crop_px"] = settings.get("crop_px")
    out["present"] = (session.path / "images").is_dir()
    return out


def crop_window(shape, centre, size: int) -> tuple[int, int, int, int]:
    """The square of side ``size`` around ``centre``, moved inside an image of ``shape``.

    Parameters
    ----------
    shape : (H, W)
        Image size [px].
    centre : (2,) array
        Centre of the square (x = column, y = row) [px].
    size : int
        Side of the square [px]; clipped to the image.

    Returns
    -------
    (x0, y0, x1, y1) : int
        Columns ``x0:x1`` and rows ``y0:y1`` of the square [px].

    Examples
    --------
    >>> crop_window((875, 700), (690.0, 20.0), 480)
    (220, 0, 700, 480)
    """
    h, w = int(shape[0]), int(shape[1])
    sw, sh = min(int(size), w), min(int(size), h)
    x0 = int(np.clip(round(float(centre[0]) - sw / 2), 0, w - sw))
    y0 = int(np.clip(round(float(centre[1]) - sh / 2), 0, h - sh))
    return x0, y0, x0 + sw, y0 + sh


def crop_image_pair(laser: np.ndarray, led: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, tuple | None]:
    """The two images of a stop with only the square of side ``size`` around the laser spot kept.

    Outside the square each image becomes one flat grey level, the median of its kept square:
    no edges or corners are added, and PNG stores the flat part in a few bytes. The images keep
    their size and so their pixel coordinates.

    Parameters
    ----------
    laser, led : (H, W) ndarray of uint8
        The laser image and the LED image of one stop.
    size : int
        Side of the square kept [px].

    Returns
    -------
    laser, led : (H, W) ndarray of uint8
        The cropped images; the images unchanged when the spot is not found (processing then
        finds what is wrong with them).
    window : (x0, y0, x1, y1) or None
        The square kept [px] (see :func:`crop_window`), None when the spot was not found.
    """
    try:
        centre = locate_spot_weighted(laser, led).center_px
    except DetectionFailure:
        return laser, led, None
    x0, y0, x1, y1 = window = crop_window(laser.shape, centre, size)
    out = []
    for img in (laser, led):
        kept = img[y0:y1, x0:x1]
        flat = np.full_like(img, np.median(kept).astype(img.dtype))
        flat[y0:y1, x0:x1] = kept
        out.append(flat)
    return out[0], out[1], window


def xy_plan(grid: CircularGrid, cycles: int, directions: str) -> list[tuple]:
    """Every stop of an x-y scan in order: (phase, cycle, direction, seq, point)."""
    return [("scan", c, direction, k, int(p)) for c, direction, order in cycle_plan(grid, cycles, directions)
            for k, p in enumerate(order)]


def _write_png(path, image, compression: int, flat: bool = False) -> None:
    # encode_png: Up-filtered rows, which read back in 1.7 ms CPU against 2.8 ms for the same
    # image written by OpenCV with its adaptive Average / Paeth rows (decoding was a third of a
    # grid point's processing), for 5 % more bytes; Huffman-only deflate for the sensor noise,
    # run-length for a cropped image (``flat``: mostly one grey level, stored in a few bytes).
    # Measured on the simulated camera's 700 x 875 images, 2026-12-21, shared 2-core machine, load 5.
    atomic_write(path, encode_png(image, compression=compression, mostly_flat=flat))


def run_xy_scan(rig: Rig, session_path, grid: CircularGrid, *, cycles: int = 6, directions: str = "blocks",
                z_compensation=None, settings: XYScanSettings | None = None, compensation=None,
                resume: bool = False, progress: bool = True, kind: str = "xy", info: dict | None = None,
                plane: dict | None = None) -> Session:
    """Stop at every grid point and take the laser image and the LED image.

    At each point (the paper's section 2.2): move, wait until stopped and
    settled, laser on and LEDs off -> grab; laser off and LEDs on -> grab. Both
    images go into the session as PNG (``images/cCC/pPPPPP_laser.png`` and
    ``_led.png``) before the record that names them is appended, so a record
    always points at complete files. Processing is a separate batch step
    (:func:`pkmcal.workflow.xyprocess.process_xy_session`).

    Parameters
    ----------
    z_compensation : Compensation, optional
        The z calibration, active during the scan so the camera-to-board
        distance stays constant (the paper runs the x-y session after the z one).
    compensation : Compensation, optional
        A full compensation (verification runs); takes precedence.
    settings : XYScanSettings, optional
        The outputs and how the images are stored (``image_storage``, ``crop_px``,
        ``png_compression``): recorded in the session (``identity.settings`` and
        ``info.images``, read back by :func:`image_storage`).
    plane : dict, optional
        The measuring plane, recorded in the fingerprint as by :func:`run_z_scan`.
    Other parameters as :func:`run_z_scan`.
    """
    s = settings or XYScanSettings()
    if rig.camera is None:
        raise ValueError("the rig has no camera; the x-y scan needs one")
    rig.check_grid(grid)
    plan = xy_plan(grid, cycles, directions)
    active = compensation if compensation is not None else z_compensation
    info = {**(info or {}), "images": s.images_info()}
    session, todo = _open_scan(rig, session_path, grid, plan, XY_COLUMNS, kind, resume, info, ("camera",), plane,
                               procedure="xy-scan", cycles=int(cycles), directions=directions,
                               settings=s.to_dict(), compensation=_comp_name(active),
                               camera={"width": int(rig.camera.width), "height": int(rig.camera.height)})
    machine = _compensated(rig, active) if active is not None else rig.machine
    points = grid.points
    root = Path(session.path)
    t_start = rig.clock.now()
    # PNG encoding runs in threads (OpenCV releases the GIL) while the machine
    # moves to the next point; a record is appended only once both of its
    # files are complete, so the session never names a half-written image.
    writer = ThreadPoolExecutor(max_workers=2)
    pending = None

    def flush():
        nonlocal pending
        if pending is not None:
            futures, row = pending
            pending = None
            for f in futures:
                f.result()
            session.append(row)

    try:
        t_start = _start_run(rig, machine, session, todo)
        for phase, cycle, direction, seq, point in _stops(todo, progress, kind):
            p = points[point]
            machine.move_to(p)
            machine.wait_until_stopped()
            laser, led = take_image_pair(machine, rig.camera, s, where=(point, p))
            flat = s.image_storage == "crop"
            if flat:
                laser, led, window = crop_image_pair(laser, led, s.crop_px)
                flat = window is not None
            flush()
            folder = root / "images" / f"c{cycle:02d}"
            folder.mkdir(parents=True, exist_ok=True)
            names = (f"images/c{cycle:02d}/p{point:05d}_laser.png", f"images/c{cycle:02d}/p{point:05d}_led.png")
            futures = [writer.submit(_write_png, root / n, img, s.png_compression, flat)
                       for n, img in zip(names, (laser, led))]
            pending = (futures, {"phase": phase, "cycle": cycle, "direction": direction, "seq": seq,
                                 "point": point, "x": p[0], "y": p[1], "z": p[2], "laser_png": names[0],
                                 "led_png": names[1], "t_sim": rig.clock.now(), "t_wall": time.time()})
        flush()
    except BaseException:
        try:
            flush()
        except Exception:
            pass  # the images of the last stop did not make it: that stop is taken again on resume
        writer.shutdown()
        _close_scan(session, rig.clock.now() - t_start, finished=False)
        raise
    writer.shutdown()
    _close_scan(session, rig.clock.now() - t_start, finished=True)
    return session


def discard_xy_images(session_path) -> int:
    """Delete the images of an x-y session that has been processed; return the bytes freed.

    For a session scanned with ``image_storage="none"`` (or any other whose images are no longer
    wanted): its records, metadata and ``xy_results.csv`` stay, so the error maps can still be
    built, but the images cannot be processed again nor reviewed (notebook 04).

    Parameters
    ----------
    session_path : path-like
        The x-y session folder.

    Returns
    -------
    int
        Bytes of the deleted image files [B] (0 if there were none).

    Raises
    ------
    FileNotFoundError
        The session has no ``xy_results.csv`` yet: process it first
        (:func:`pkmcal.workflow.xyprocess.process_xy_session`), the images are all it has.
    SessionError
        The folder is not a session, or another process has it open.
    """
    session = Session.load(session_path)
    folder = session.path
    # The results table written by pkmcal.workflow.xyprocess.process_xy_session.
    if not (folder / "xy_results.csv").is_file():
        raise FileNotFoundError(f"{folder / 'xy_results.csv'}: not found; process the session "
                                "(process_xy_session) before its images are deleted: they are all it holds")
    images = folder / "images"
    if not images.is_dir():
        return 0
    freed = sum(f.stat().st_size for f in images.rglob("*") if f.is_file())
    # Renamed first (atomic): an interrupted deletion leaves no half-deleted images/ behind.
    doomed = folder / f".images-deleted-{os.getpid()}"
    images.rename(doomed)
    shutil.rmtree(doomed)
    return freed


def _comp_name(comp):
    """How a session names the compensation it ran with: schemes and a hash of the fit,
    so that resuming with another compensation is refused."""
    if comp is None:
        return None
    name = getattr(comp, "name", None)
    if name is None and hasattr(comp, "fitters"):
        name = "+".join(f"{d}:{f.name}" for d, f in comp.fitters.items() if f is not None) or "identity"
    out = {"name": name or type(comp).__name__}
    if hasattr(comp, "to_dict"):
        text = json.dumps(comp.to_dict(), sort_keys=True, default=str)
        out["sha256"] = hashlib.sha256(text.encode()).hexdigest()
    return out


def take_image_pair(machine, camera, settings: XYScanSettings | None = None, *, where=None):
    """The two images of one stop: laser on and LEDs off, then laser off and LEDs on.

    Parameters
    ----------
    machine : Machine
        Switches the outputs (the paper switches the light sources from the controller).
    camera : Camera
    settings : XYScanSettings, optional
        The output names.
    where : (int, (3,) array), optional
        Grid point index and position, named in the error if the camera fails.

    Returns
    -------
    (laser image, LED image), each (height, width) uint8.
    """
    s = settings or XYScanSettings()
    machine.set_output(s.led_output, 0.0)
    machine.set_output(s.laser_output, 1.0)
    laser = _grab(camera, where, "laser")
    machine.set_output(s.laser_output, 0.0)
    machine.set_output(s.led_output, 1.0)
    led = _grab(camera, where, "LED")
    machine.set_output(s.led_output, 0.0)
    return laser, led


def _grab(camera, where, which: str) -> np.ndarray:
    at = ""
    if where is not None:
        point, p = where
        at = f" at grid point {point} ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f})"
    try:
        img = camera.grab()
    except DeviceError as exc:
        raise DeviceError(f"{exc} (grabbing the {which} image{at}); check the camera, then resume the "
                          "session") from None
    if img is None:
        raise DeviceError(f"the camera returned no frame for the {which} image{at}; check the camera, then "
                          "resume the session")
    return img
