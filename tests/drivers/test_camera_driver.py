"""Tests of pkmcal.drivers.camera over a fake cv2.VideoCapture: every setting checked, every failure named."""

import cv2
import numpy as np
import pytest

from pkmcal.drivers import Camera, DeviceError
from pkmcal.drivers import camera as camera_mod
from pkmcal.drivers.camera import MANUAL_EXPOSURE, OpenCVCamera, Picamera2Camera, list_cameras, list_serial_ports

W, H = 64, 48


class FakeCapture:
    """A cv2.VideoCapture stand-in.

    refuse: properties whose set() returns False; ignore: properties whose set()
    returns True but changes nothing; sizes: the resolutions it can deliver
    (others snap to the first); frames: what read() returns in turn (None: no
    frame), then ``default`` frames.
    """

    def __init__(self, *, refuse=(), ignore=(), sizes=((W, H), (640, 480)), frames=(), default="grey",
                 opened=True):
        self.refuse, self.ignore, self.sizes = set(refuse), set(ignore), list(sizes)
        self.props = {cv2.CAP_PROP_FRAME_WIDTH: 640.0, cv2.CAP_PROP_FRAME_HEIGHT: 480.0,
                      cv2.CAP_PROP_AUTO_EXPOSURE: 3.0, cv2.CAP_PROP_AUTO_WB: 1.0, cv2.CAP_PROP_AUTOFOCUS: 1.0}
        self.sets, self.grabs, self.reads, self.released = [], 0, 0, False
        self.frames = list(frames)
        self.default = default
        self.opened = opened

    def isOpened(self):
        return self.opened

    def set(self, prop, value):
        self.sets.append((prop, value))
        if prop in self.refuse:
            return False
        if prop in self.ignore:
            return True
        self.props[prop] = float(value)
        w, h = self.props[cv2.CAP_PROP_FRAME_WIDTH], self.props[cv2.CAP_PROP_FRAME_HEIGHT]
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT) and (w, h) not in self.sizes:
            if not any(s[0] == w or s[1] == h for s in self.sizes):
                self.props[cv2.CAP_PROP_FRAME_WIDTH], self.props[cv2.CAP_PROP_FRAME_HEIGHT] = self.sizes[-1]
        return True

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def grab(self):
        self.grabs += 1
        return True

    def frame(self, kind):
        w, h = int(self.props[cv2.CAP_PROP_FRAME_WIDTH]), int(self.props[cv2.CAP_PROP_FRAME_HEIGHT])
        rng = np.random.default_rng(self.reads)
        if kind == "grey":
            return rng.integers(0, 256, (h, w), dtype=np.uint8)
        if kind == "bgr":
            return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        if kind == "bgra":
            return rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
        if kind == "u16":
            return rng.integers(0, 4096, (h, w), dtype=np.uint16)
        if kind == "small":
            return rng.integers(0, 256, (h // 2, w // 2), dtype=np.uint8)
        raise AssertionError(kind)

    def read(self):
        self.reads += 1
        kind = self.frames.pop(0) if self.frames else self.default
        if kind is None:
            return False, None
        return True, self.frame(kind)

    def release(self):
        self.released = True


def cam(capture=None, **kw):
    kw.setdefault("width", W)
    kw.setdefault("height", H)
    kw.setdefault("backend", "v4l2")
    capture = capture or FakeCapture()
    return OpenCVCamera(0, capture=capture, **kw), capture


def test_automatics_are_switched_off_and_every_setting_checked():
    c, cap = cam(exposure=150, gain=4, focus=30, white_balance=4500)
    assert isinstance(c, Camera)
    assert (c.width, c.height) == (W, H)
    sets = dict(cap.sets)
    assert sets[cv2.CAP_PROP_FRAME_WIDTH] == W and sets[cv2.CAP_PROP_FRAME_HEIGHT] == H
    assert sets[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0          # V4L2: V4L2_EXPOSURE_MANUAL
    assert sets[cv2.CAP_PROP_AUTO_WB] == 0.0 and sets[cv2.CAP_PROP_AUTOFOCUS] == 0.0
    assert (sets[cv2.CAP_PROP_EXPOSURE], sets[cv2.CAP_PROP_GAIN], sets[cv2.CAP_PROP_FOCUS],
            sets[cv2.CAP_PROP_WB_TEMPERATURE]) == (150, 4, 30, 4500)
    # the automatics go off before the manual values are set (a UVC camera ignores exposure in auto mode)
    order = [p for p, _ in cap.sets]
    assert order.index(cv2.CAP_PROP_AUTO_EXPOSURE) < order.index(cv2.CAP_PROP_EXPOSURE)
    assert order.index(cv2.CAP_PROP_AUTOFOCUS) < order.index(cv2.CAP_PROP_FOCUS)
    d = c.describe()
    assert d["driver"] == "opencv" and d["backend"] == "CAP_V4L2" and d["exposure"] == 150


def test_other_backends_use_their_manual_exposure_value():
    c, cap = cam(backend="dshow")
    assert dict(cap.sets)[cv2.CAP_PROP_AUTO_EXPOSURE] == MANUAL_EXPOSURE["dshow"] == 0.25
    c, cap = cam(manual_exposure=0.5)
    assert dict(cap.sets)[cv2.CAP_PROP_AUTO_EXPOSURE] == 0.5


def test_a_refused_setting_names_it():
    with pytest.raises(DeviceError, match=r"camera 0: the camera refused autofocus = 0.*leave 'focus' out of "
                                          "auto_off") as info:
        cam(FakeCapture(refuse={cv2.CAP_PROP_AUTOFOCUS}))
    assert "VideoCapture.set returned False" in str(info.value)
    # a fixed-focus camera: leave focus out and it opens
    c, cap = cam(FakeCapture(refuse={cv2.CAP_PROP_AUTOFOCUS}), auto_off=("exposure", "white_balance"))
    assert cv2.CAP_PROP_AUTOFOCUS not in dict(cap.sets)


def test_a_refused_setting_releases_the_camera():
    cap = FakeCapture(refuse={cv2.CAP_PROP_GAIN})
    with pytest.raises(DeviceError, match="refused gain = 3"):
        cam(cap, gain=3)
    assert cap.released


@pytest.mark.parametrize("prop, kw, words", [
    (cv2.CAP_PROP_AUTO_EXPOSURE, {}, "auto exposure \\(manual mode\\) was set to 1 but reads back 3.0"),
    (cv2.CAP_PROP_AUTO_WB, {}, "auto white balance was set to 0 but reads back 1.0"),
    (cv2.CAP_PROP_EXPOSURE, {"exposure": 200}, "exposure was set to 200 but reads back 0.0"),
])
def test_a_setting_that_does_not_read_back_is_refused(prop, kw, words):
    with pytest.raises(DeviceError, match=words):
        cam(FakeCapture(ignore={prop}), **kw)


def test_a_resolution_mismatch_names_both():
    with pytest.raises(DeviceError, match=r"asked for 1920 x 1080 px but the camera gives 640 x 480 px"):
        cam(width=1920, height=1080)
    with pytest.raises(DeviceError, match="refused the frame width 64"):
        cam(FakeCapture(refuse={cv2.CAP_PROP_FRAME_WIDTH}))
    with pytest.raises(ValueError, match="both width and height"):
        cam(width=64, height=None)


def test_no_size_given_keeps_the_cameras_own():
    c, _ = cam(width=None, height=None)
    assert (c.width, c.height) == (640, 480)
    assert c.grab().shape == (480, 640)


def test_grab_flushes_stale_frames_and_returns_grey():
    c, cap = cam(flush=4)
    img = c.grab()
    assert img.shape == (H, W) and img.dtype == np.uint8
    assert cap.grabs == 4 and cap.reads == 1
    c.grab()
    assert cap.grabs == 8 and cap.reads == 2


@pytest.mark.parametrize("kind, code", [("bgr", cv2.COLOR_BGR2GRAY), ("bgra", cv2.COLOR_BGRA2GRAY)])
def test_colour_frames_become_grey(kind, code):
    c, cap = cam(FakeCapture(default=kind))
    img = c.grab()
    np.testing.assert_array_equal(img, cv2.cvtColor(cap.frame(kind), code))   # same seed: the same frame
    assert img.shape == (H, W) and img.flags["C_CONTIGUOUS"]


def test_no_frame_is_retried_once_then_an_error():
    c, cap = cam(FakeCapture(frames=[None]))
    assert c.grab().shape == (H, W)
    assert cap.reads == 2
    c, cap = cam(FakeCapture(frames=[None, None]))
    with pytest.raises(DeviceError, match="the camera returned no frame"):
        c.grab()
    assert cap.reads == 2


def test_wrong_frames_are_refused():
    c, _ = cam(FakeCapture(default="u16"))
    with pytest.raises(DeviceError, match="uint16, expected 8-bit"):
        c.grab()
    c, _ = cam(FakeCapture(default="small"))
    with pytest.raises(DeviceError, match=f"a frame of {W // 2} x {H // 2} px, but the camera was set to {W} x {H}"):
        c.grab()


def test_a_camera_that_does_not_open_is_an_error():
    cap = FakeCapture(opened=False)
    with pytest.raises(DeviceError, match="camera 0: cannot open it.*list_cameras"):
        cam(cap)
    assert cap.released


def test_close_releases_and_grab_after_close_fails():
    c, cap = cam()
    c.close()
    c.close()
    assert cap.released
    with pytest.raises(DeviceError, match="closed"):
        c.grab()


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown automatic"):
        cam(auto_off=("iso",))
    with pytest.raises(ValueError, match="flush"):
        cam(flush=-1)
    with pytest.raises(ValueError, match="unknown OpenCV capture backend 'webcam'"):
        cam(backend="webcam")


def test_a_real_device_that_is_missing_is_a_clear_error():
    with pytest.raises(DeviceError, match="cannot open it"):
        OpenCVCamera("/dev/video-none-42", width=W, height=H)


# ------------------------------------------------------------------ picamera2

class FakePicamera2:
    def __init__(self, size=(W, H), exposure_reported=None):
        self.size, self.exposure_reported, self.controls, self.started, self.closed = size, exposure_reported, {}, \
            False, False
        self.captures = 0

    def create_still_configuration(self, main):
        return {"main": dict(main)}

    def configure(self, config):
        self.config = config

    def set_controls(self, controls):
        self.controls.update(controls)

    def start(self):
        self.started = True

    def capture_metadata(self):
        e = self.controls.get("ExposureTime")
        return {"ExposureTime": self.exposure_reported if self.exposure_reported is not None else e}

    def camera_configuration(self):
        return {"main": {"size": self.size}}

    def capture_array(self, name):
        self.captures += 1
        w, h = self.size
        yuv = np.zeros((h * 3 // 2, w), np.uint8)
        yuv[:h] = 100
        yuv[h:] = 7
        return yuv

    def stop(self):
        self.started = False

    def close(self):
        self.closed = True


def test_picamera2_switches_the_automatics_off_and_grabs_the_y_plane():
    fake = FakePicamera2()
    c = Picamera2Camera(width=W, height=H, exposure_us=8000, gain=1.5, lens_position=2.0, camera=fake, flush=2)
    assert isinstance(c, Camera)
    assert fake.controls["AeEnable"] is False and fake.controls["AwbEnable"] is False
    assert fake.controls["ExposureTime"] == 8000 and fake.controls["LensPosition"] == 2.0
    assert fake.config["main"] == {"size": (W, H), "format": "YUV420"}
    img = c.grab()
    assert img.shape == (H, W) and (img == 100).all()
    assert fake.captures == 3
    c.close()
    assert fake.closed


def test_picamera2_mismatches_are_refused():
    with pytest.raises(DeviceError, match=f"asked for {W} x {H} px but the camera gives 640 x 480"):
        Picamera2Camera(width=W, height=H, camera=FakePicamera2(size=(640, 480)))
    with pytest.raises(DeviceError, match="exposure set to 8000 us but the frames report 33000"):
        Picamera2Camera(width=W, height=H, exposure_us=8000, camera=FakePicamera2(exposure_reported=33000))


def test_picamera2_missing_is_a_clear_error():
    try:
        import picamera2  # noqa: F401
    except ImportError:
        with pytest.raises(DeviceError, match="needs the 'picamera2' package.*or use camera driver 'opencv'"):
            Picamera2Camera(width=W, height=H)
    else:  # pragma: no cover
        pytest.skip("picamera2 is installed here")


# ------------------------------------------------------------------ discovery

def test_list_cameras_probes_the_video_nodes(monkeypatch):
    monkeypatch.setattr(camera_mod.sys, "platform", "linux")
    monkeypatch.setattr(camera_mod.glob, "glob", lambda pattern: ["/dev/video2", "/dev/video0", "/dev/video11"])

    def fake_capture(index, backend):
        return FakeCapture(opened=index == 0)

    monkeypatch.setattr(cv2, "VideoCapture", fake_capture)
    found = list_cameras(max_index=8)
    assert [c["index"] for c in found] == [0, 2]              # /dev/video11 is beyond max_index
    assert found[0] == {"index": 0, "path": "/dev/video0", "opens": True, "width": 640, "height": 480}
    assert found[1]["opens"] is False
    assert [c["opens"] for c in list_cameras(open_them=False)] == [None, None]


def test_list_cameras_never_fails(monkeypatch):
    monkeypatch.setattr(camera_mod.sys, "platform", "linux")
    monkeypatch.setattr(camera_mod.glob, "glob", lambda pattern: [])
    assert list_cameras() == []

    def broken(*a):
        raise RuntimeError("backend crashed")

    monkeypatch.setattr(camera_mod.glob, "glob", lambda pattern: ["/dev/video0"])
    monkeypatch.setattr(cv2, "VideoCapture", broken)
    assert list_cameras() == [{"index": 0, "path": "/dev/video0", "opens": False, "width": None, "height": None}]


def test_list_serial_ports(monkeypatch):
    from serial.tools import list_ports

    class P:
        def __init__(self, device, description):
            self.device, self.description, self.hwid = device, description, "USB VID:PID=2341:0042"

    monkeypatch.setattr(list_ports, "comports", lambda: [P("/dev/ttyUSB0", "FT232R"), P("/dev/ttyACM0", "Mega")])
    assert list_serial_ports() == [
        {"device": "/dev/ttyACM0", "description": "Mega", "hwid": "USB VID:PID=2341:0042"},
        {"device": "/dev/ttyUSB0", "description": "FT232R", "hwid": "USB VID:PID=2341:0042"}]
    monkeypatch.setattr(list_ports, "comports", lambda: [])
    assert list_serial_ports() == []
