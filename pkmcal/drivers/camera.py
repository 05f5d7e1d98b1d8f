"""Real cameras behind the ``Camera`` Protocol: OpenCV (V4L2 on Linux) and, optionally, picamera2.

The x-y measurement needs a camera whose image does not change between the
two images of one stop except for the light: automatic exposure, automatic
white balance and autofocus must be off (the paper switches them off on its
Raspberry Pi camera). :class:`OpenCVCamera` switches them off and *checks* every
setting it makes, reading each one back, because OpenCV's ``set()`` often
returns True for a control the driver ignored, and the resolution a camera
delivers is not always the one asked for.

Auto exposure in OpenCV is a backend-specific value: the native V4L2 backend
passes the V4L2 menu value through (``V4L2_EXPOSURE_MANUAL`` = 1,
``V4L2_EXPOSURE_APERTURE_PRIORITY`` = 3, the usual "auto" of a UVC webcam),
while DirectShow and Media Foundation take 0.25 for manual and 0.75 for auto.
:data:`MANUAL_EXPOSURE` holds these; ``manual_exposure=`` overrides it.

:func:`list_cameras` and :func:`list_serial_ports` show what a computer can
see (notebook 00).
"""

from __future__ import annotations

import glob
import math
import re
import sys

import cv2
import numpy as np
from serial.tools import list_ports

from pkmcal.common.checks import whole
from pkmcal.drivers.base import DeviceError

__all__ = ["OpenCVCamera", "Picamera2Camera", "list_cameras", "list_serial_ports", "MANUAL_EXPOSURE",
           "backend_id"]


def backend_id(backend) -> int:
    """OpenCV capture backend: an int (``cv2.CAP_V4L2``) or a name ("v4l2", "any", "dshow", "msmf",
    "gstreamer", "avfoundation")."""
    if backend is None:
        return cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
    if isinstance(backend, str):
        name = "CAP_" + backend.strip().upper()
        if not hasattr(cv2, name):
            raise ValueError(f"unknown OpenCV capture backend {backend!r}; use e.g. 'v4l2', 'any', 'dshow', "
                             "'msmf', 'gstreamer' or 'avfoundation'")
        return int(getattr(cv2, name))
    return int(backend)


MANUAL_EXPOSURE = {"v4l2": 1.0, "dshow": 0.25, "msmf": 0.25, "any": 0.25}
"""Value of ``CAP_PROP_AUTO_EXPOSURE`` that means *manual* per backend (V4L2: the menu value 1)."""


def _default_manual_exposure(backend: int) -> float:
    names = {cv2.CAP_V4L2: "v4l2", cv2.CAP_DSHOW: "dshow", cv2.CAP_MSMF: "msmf"}
    return MANUAL_EXPOSURE[names.get(backend, "any")]

AUTO = ("exposure", "white_balance", "focus")


class OpenCVCamera:
    """A USB or CSI camera read through ``cv2.VideoCapture`` (the ``Camera`` Protocol).

    Parameters
    ----------
    index_or_path : int or str
        Camera index (0 = ``/dev/video0``) or a device path / URL.
    width, height : int, optional
        Resolution [px]; set and read back (a camera that gives another size
        is refused). None keeps the camera's own and reads it back.
    backend : int or str, optional
        OpenCV backend; default ``cv2.CAP_V4L2`` on Linux, ``cv2.CAP_ANY`` elsewhere.
    exposure, gain, focus, white_balance : float, optional
        Fixed exposure (backend units: V4L2 ``exposure_absolute`` in 100 us),
        gain, focus position and white-balance temperature [K]. None leaves the
        camera's current value (with its automatic switched off).
    auto_off : sequence of str
        Automatics to switch off: any of "exposure", "white_balance", "focus".
        Leave one out for a camera that lacks that control (a fixed-focus
        lens has no autofocus to switch off).
    manual_exposure : float, optional
        ``CAP_PROP_AUTO_EXPOSURE`` value meaning manual; default per backend
        (:data:`MANUAL_EXPOSURE`: 1 on V4L2, 0.25 on DirectShow/MSMF).
    flush : int
        Frames grabbed and dropped before each :meth:`grab`, so the frame
        returned was exposed after the call (drivers queue a few frames).
    tolerance : float
        Largest accepted difference between a value set and the value read back.
    capture : object, optional
        A ``cv2.VideoCapture``-like object to use instead of opening one (tests).

    Raises
    ------
    DeviceError
        The camera cannot be opened, refuses a setting, reads back another value
        than the one set, or delivers frames of another size. The message names
        the camera, the setting and both values.
    """

    def __init__(self, index_or_path: int | str = 0, *, width: int | None = None, height: int | None = None,
                 backend=None, exposure: float | None = None, gain: float | None = None,
                 focus: float | None = None, white_balance: float | None = None, auto_off=AUTO,
                 manual_exposure: float | None = None, flush: int = 4, tolerance: float = 0.5, capture=None):
        self.source = index_or_path
        self.backend = backend_id(backend)
        self.flush = whole(flush, "'flush'", f"camera {index_or_path!r}", minimum=0,
                           hint="stale frames dropped before a grab")
        bad = [a for a in auto_off if a not in AUTO]
        if bad:
            raise ValueError(f"camera {index_or_path!r}: unknown automatic(s) {bad} in auto_off; use any of {AUTO}")
        self.auto_off = tuple(auto_off)
        self.tolerance = float(tolerance)
        if manual_exposure is None:
            manual_exposure = _default_manual_exposure(self.backend)
        self.manual_exposure = float(manual_exposure)
        self._name = f"camera {index_or_path!r}"
        if capture is None:
            capture = cv2.VideoCapture(index_or_path, self.backend)
        self.capture = capture
        opened = getattr(capture, "isOpened", None)
        if callable(opened) and not opened():
            self.close()
            raise DeviceError(f"{self._name}: cannot open it (backend {self._backend_name()}); check that it is "
                              "plugged in and that no other program uses it. pkmcal.drivers.list_cameras() "
                              "lists the cameras this computer sees.")
        try:
            self._configure(width, height, exposure, gain, focus, white_balance)
        except BaseException:
            self.close()
            raise
        self.settings = {"exposure": exposure, "gain": gain, "focus": focus, "white_balance": white_balance}

    def _backend_name(self) -> str:
        for n in ("CAP_V4L2", "CAP_ANY", "CAP_DSHOW", "CAP_MSMF", "CAP_GSTREAMER", "CAP_FFMPEG", "CAP_AVFOUNDATION",
                  *dir(cv2)):
            if n.startswith("CAP_") and not n.startswith("CAP_PROP") and getattr(cv2, n) == self.backend:
                return n
        return str(self.backend)

    # ------------------------------------------------------------ settings
    def _set(self, prop: int, value: float, what: str, hint: str = "") -> None:
        cap = self.capture
        ok = cap.set(prop, float(value))
        if not ok:
            raise DeviceError(f"{self._name}: the camera refused {what} = {value:g} (VideoCapture.set returned "
                              f"False){hint}")
        got = cap.get(prop)
        if got is None or not math.isfinite(float(got)) or abs(float(got) - float(value)) > self.tolerance:
            raise DeviceError(f"{self._name}: {what} was set to {value:g} but reads back {got!r}: the camera "
                              f"ignored the setting{hint}")

    def _configure(self, width, height, exposure, gain, focus, white_balance) -> None:
        cap = self.capture
        if (width is None) != (height is None):
            raise ValueError(f"{self._name}: give both width and height, or neither")
        if width is not None:
            for prop, v, n in ((cv2.CAP_PROP_FRAME_WIDTH, width, "width"),
                               (cv2.CAP_PROP_FRAME_HEIGHT, height, "height")):
                if not cap.set(prop, float(v)):
                    raise DeviceError(f"{self._name}: the camera refused the frame {n} {v} px "
                                      "(VideoCapture.set returned False)")
            got = (int(round(cap.get(cv2.CAP_PROP_FRAME_WIDTH))), int(round(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))))
            if got != (int(width), int(height)):
                raise DeviceError(f"{self._name}: asked for {int(width)} x {int(height)} px but the camera gives "
                                  f"{got[0]} x {got[1]} px; use a resolution it supports (on Linux: "
                                  "v4l2-ctl --list-formats-ext)")
            self.width, self.height = int(width), int(height)
        else:
            self.width = int(round(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
            self.height = int(round(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            if self.width <= 0 or self.height <= 0:
                raise DeviceError(f"{self._name}: the camera reports a frame size of {self.width} x "
                                  f"{self.height} px; give width and height")
        skip = " (if this camera has no such control, leave '{}' out of auto_off)"
        if "exposure" in self.auto_off:
            self._set(cv2.CAP_PROP_AUTO_EXPOSURE, self.manual_exposure, "auto exposure (manual mode)",
                      skip.format("exposure") + "; for another backend set manual_exposure (V4L2: 1, "
                      "DirectShow/MSMF: 0.25)")
        if "white_balance" in self.auto_off:
            self._set(cv2.CAP_PROP_AUTO_WB, 0.0, "auto white balance", skip.format("white_balance"))
        if "focus" in self.auto_off:
            self._set(cv2.CAP_PROP_AUTOFOCUS, 0.0, "autofocus", skip.format("focus"))
        for prop, v, what in ((cv2.CAP_PROP_EXPOSURE, exposure, "exposure"), (cv2.CAP_PROP_GAIN, gain, "gain"),
                              (cv2.CAP_PROP_FOCUS, focus, "focus"),
                              (cv2.CAP_PROP_WB_TEMPERATURE, white_balance, "white balance temperature")):
            if v is not None:
                self._set(prop, float(v), what)

    # ------------------------------------------------------------ Camera Protocol
    def _read(self):
        ok, frame = self.capture.read()
        return frame if ok and frame is not None and getattr(frame, "size", 0) else None

    def grab(self) -> np.ndarray:
        """A fresh frame, (height, width) uint8 grey [grey levels].

        ``flush`` queued frames are dropped first. A colour frame (BGR or BGRA)
        is converted to grey.

        Raises
        ------
        DeviceError
            No frame after one retry, or a frame of another size or type.
        """
        if self.capture is None:
            raise DeviceError(f"{self._name}: the camera is closed")
        for _ in range(self.flush):
            self.capture.grab()
        frame = self._read()
        if frame is None:
            frame = self._read()
        if frame is None:
            raise DeviceError(f"{self._name}: the camera returned no frame (twice); check the cable and that no "
                              "other program holds the camera")
        frame = np.asarray(frame)
        if frame.dtype != np.uint8:
            raise DeviceError(f"{self._name}: frames are {frame.dtype}, expected 8-bit (uint8); choose an 8-bit "
                              "pixel format")
        if frame.ndim == 3 and frame.shape[2] == 3:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        elif frame.ndim == 3 and frame.shape[2] == 4:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY)
        elif frame.ndim == 3 and frame.shape[2] == 1:
            frame = frame[:, :, 0]
        if frame.ndim != 2:
            raise DeviceError(f"{self._name}: a frame of shape {frame.shape} is neither grey nor colour")
        if frame.shape != (self.height, self.width):
            raise DeviceError(f"{self._name}: a frame of {frame.shape[1]} x {frame.shape[0]} px, but the camera "
                              f"was set to {self.width} x {self.height} px")
        return np.ascontiguousarray(frame)

    def close(self) -> None:
        """Release the camera (safe to call twice)."""
        cap, self.capture = self.capture, None
        release = getattr(cap, "release", None)
        if callable(release):
            release()

    def describe(self) -> dict:
        """Settings for session metadata."""
        return {"driver": "opencv", "source": self.source, "backend": self._backend_name(), "width": self.width,
                "height": self.height, "auto_off": list(self.auto_off), **self.settings}


class Picamera2Camera:
    """A Raspberry Pi camera through ``picamera2`` (only if it is installed; never a dependency).

    The grey image is the luminance plane of a YUV420 stream, so no colour
    conversion can shift it.

    Parameters
    ----------
    width, height : int
        Resolution [px].
    exposure_us : int, optional
        Exposure time [us]; with ``gain`` fixed, automatic exposure is off.
    gain : float, optional
        Analogue gain.
    lens_position : float, optional
        Manual focus in dioptres (cameras with autofocus, e.g. module 3); None
        for a fixed-focus camera.
    colour_gains : (float, float), optional
        Red and blue gains; automatic white balance is always off.
    camera_num : int
        Which camera.
    flush : int
        Frames dropped before each grab.
    camera : object, optional
        A ``Picamera2``-like object to use instead of opening one (tests).

    Raises
    ------
    DeviceError
        picamera2 is not installed, or the camera cannot be opened, or a
        control does not read back as set.
    """

    def __init__(self, *, width: int, height: int, exposure_us: int | None = None, gain: float | None = None,
                 lens_position: float | None = None, colour_gains=None, camera_num: int = 0, flush: int = 2,
                 camera=None):
        if camera is None:
            try:
                from picamera2 import Picamera2   # optional: only on a Raspberry Pi (python3-picamera2)
            except ImportError:
                raise DeviceError("the picamera2 camera driver needs the 'picamera2' package (Raspberry Pi OS: "
                                  "sudo apt install python3-picamera2, and a virtual environment made with "
                                  "--system-site-packages); or use camera driver 'opencv'") from None
            try:
                camera = Picamera2(camera_num)
            except Exception as exc:
                raise DeviceError(f"picamera2 camera {camera_num}: cannot open it ({exc})") from None
        self.picam = camera
        self.width, self.height = int(width), int(height)
        self.flush = int(flush)
        self._name = f"picamera2 camera {camera_num}"
        controls = {"AeEnable": False, "AwbEnable": False}
        if exposure_us is not None:
            controls["ExposureTime"] = int(exposure_us)
        if gain is not None:
            controls["AnalogueGain"] = float(gain)
        if colour_gains is not None:
            controls["ColourGains"] = tuple(float(g) for g in colour_gains)
        if lens_position is not None:
            controls["AfMode"] = 0   # controls.AfModeEnum.Manual
            controls["LensPosition"] = float(lens_position)
        self.controls = controls
        try:
            config = camera.create_still_configuration(main={"size": (self.width, self.height),
                                                             "format": "YUV420"})
            camera.configure(config)
            camera.set_controls(controls)
            camera.start()
            meta = camera.capture_metadata()
        except DeviceError:
            raise
        except Exception as exc:
            self.close()
            raise DeviceError(f"{self._name}: configuring it failed ({exc})") from None
        size = tuple(camera.camera_configuration()["main"]["size"])
        if size != (self.width, self.height):
            self.close()
            raise DeviceError(f"{self._name}: asked for {self.width} x {self.height} px but the camera gives "
                              f"{size[0]} x {size[1]} px")
        if exposure_us is not None and abs(int(meta.get("ExposureTime", -1)) - int(exposure_us)) > max(
                50, 0.05 * exposure_us):
            self.close()
            raise DeviceError(f"{self._name}: exposure set to {exposure_us} us but the frames report "
                              f"{meta.get('ExposureTime')!r} us")

    def grab(self) -> np.ndarray:
        """A fresh frame, (height, width) uint8 grey (the Y plane)."""
        if self.picam is None:
            raise DeviceError(f"{self._name}: the camera is closed")
        frame = None
        for _ in range(2):
            try:
                for _ in range(self.flush):
                    self.picam.capture_array("main")
                frame = self.picam.capture_array("main")
            except Exception:
                frame = None
            if frame is not None:
                break
        if frame is None:
            raise DeviceError(f"{self._name}: the camera returned no frame (twice); check the ribbon cable")
        frame = np.asarray(frame)
        return np.ascontiguousarray(frame[: self.height, : self.width]).astype(np.uint8, copy=False)

    def close(self) -> None:
        cam, self.picam = self.picam, None
        if cam is not None:
            for name in ("stop", "close"):
                fn = getattr(cam, name, None)
                if callable(fn):
                    try:
                        fn()
                    except Exception:
                        pass

    def describe(self) -> dict:
        return {"driver": "picamera2", "width": self.width, "height": self.height,
                "controls": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.controls.items()}}


# ---------------------------------------------------------------- discovery

def list_cameras(max_index: int = 8, *, open_them: bool = True) -> list[dict]:
    """Cameras this computer sees.

    On Linux the ``/dev/video*`` nodes are listed (none: an empty list); with
    ``open_them`` each is opened with OpenCV (V4L2) to read its default frame
    size (metadata-only nodes of UVC cameras do not open). Elsewhere the
    indices ``0 .. max_index - 1`` are tried. Never raises.

    Returns
    -------
    list of dict
        ``{"index", "path", "opens", "width", "height"}`` per camera.
    """
    out = []
    try:
        if sys.platform.startswith("linux"):
            nodes = []
            for path in glob.glob("/dev/video*"):
                m = re.fullmatch(r"/dev/video(\d+)", path)
                if m and int(m.group(1)) < max_index:
                    nodes.append((int(m.group(1)), path))
            candidates = sorted(nodes)
        else:
            candidates = [(i, None) for i in range(max_index)]
        for index, path in candidates:
            entry = {"index": index, "path": path, "opens": None, "width": None, "height": None}
            if open_them:
                entry.update(_probe(index))
                if path is None and not entry["opens"]:
                    continue
            out.append(entry)
    except Exception:
        pass
    return out


def _probe(index: int) -> dict:
    try:
        cap = cv2.VideoCapture(index, backend_id(None))
        try:
            if not cap.isOpened():
                return {"opens": False}
            return {"opens": True, "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                    "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))}
        finally:
            cap.release()
    except Exception:
        return {"opens": False}


def list_serial_ports() -> list[dict]:
    """Serial ports this computer sees (``serial.tools.list_ports``): controller boards and converters.

    Returns
    -------
    list of dict
        ``{"device", "description", "hwid"}`` per port; empty when there are none.
    """
    try:
        ports = list_ports.comports()
    except Exception:
        return []
    return [{"device": p.device, "description": p.description, "hwid": p.hwid}
            for p in sorted(ports, key=lambda p: p.device)]
