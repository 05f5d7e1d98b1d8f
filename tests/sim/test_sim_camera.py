"""Tests of pkmcal.sim.camera: the printed board, the lights and the simulated eye-in-hand camera."""

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pkmcal.drivers.base import Camera, DeviceError
from pkmcal.sim import MachineSpec, SimWorld
from pkmcal.drivers.sim import SimCamera, camera_for_world
from pkmcal.sim.camera import BoardSpec, CameraPose, CameraSpec, LightSpec
from pkmcal.workspace import PAPER_RADIUS, CircularGrid

S = BoardSpec().square
WHITE = (17, 17)          # i + j even
BLACK = (18, 17)


# -- helpers -------------------------------------------------------------------------

def ideal_world():
    """A machine without errors: the TCP goes exactly where it is commanded."""
    return SimWorld(MachineSpec(seed=3))


def spot_to(world, cam, uv, z=0.0):
    """Command the ideal machine so that the laser spot lands on board point ``uv`` [mm]."""
    xy = cam.board.machine_from_board(np.asarray(uv, float)[None, :])[0] - np.asarray(cam.lights.laser_offset)
    world.move((xy[0], xy[1], z))
    world.settle()
    np.testing.assert_allclose(cam.true_spot_board(), uv, atol=1e-6)


def centre_of(ij):
    return (np.asarray(ij, float) + 0.5) * S


def laser_only(cam):
    """Laser image minus a dark image of the same stop: the spot alone [grey levels]."""
    laser = cam.render(laser=1.0, leds=0.0).astype(float)
    dark = cam.render(laser=0.0, leds=0.0).astype(float)
    return laser - dark


def centroid(img, centre, half=40, floor=4.0):
    x0, y0 = int(centre[0]) - half, int(centre[1]) - half
    w = np.clip(img[y0:y0 + 2 * half, x0:x0 + 2 * half] - floor, 0, None)
    ys, xs = np.mgrid[y0:y0 + 2 * half, x0:x0 + 2 * half]
    return np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()


def peak(img, centre, half=12):
    x, y = int(round(centre[0])), int(round(centre[1]))
    return float(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.5)[y - half:y + half, x - half:x + half].max())


@pytest.fixture
def ideal():
    world = ideal_world()
    cam = SimCamera(world, rng=np.random.default_rng(5))
    return world, cam


# -- the board -----------------------------------------------------------------------

@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 400), st.floats(-50, 400)), min_size=1, max_size=20),
       st.floats(-5, 5), st.floats(0.9, 1.1), st.floats(0.9, 1.1))
def test_board_machine_round_trip(uv, rotation, sx, sy):
    board = BoardSpec(rotation=rotation, print_scale=(sx, sy))
    uv = np.array(uv)
    np.testing.assert_allclose(board.board_from_machine(board.machine_from_board(uv)), uv, atol=1e-9)


def test_board_default_is_centred_with_a_small_offset():
    board = BoardSpec()
    centre = board.machine_from_board(np.array([board.size]) / 2)[0]
    assert 0.5 < np.linalg.norm(centre) < 3.0
    # the board covers the workspace circle plus the camera's view
    ring = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 90)), np.sin(np.linspace(0, 2 * np.pi, 90))])
    uv = board.board_from_machine((PAPER_RADIUS + 25.0) * ring)
    assert np.all(uv > 0) and np.all(uv < np.array(board.size))


def test_print_scale_changes_board_coordinates():
    nominal = BoardSpec(rotation=0.0, origin=(0.0, 0.0))
    shrunk = dataclasses.replace(nominal, print_scale=(1.0, 0.97))
    a, b = np.array([[0.0, 0.0]]), np.array([[0.0, 100.0]])
    # 100 nominal mm along v are 97 mm on the machine
    assert np.linalg.norm(shrunk.machine_from_board(b) - shrunk.machine_from_board(a)) == pytest.approx(97.0)
    # a machine point 97 mm along y reads 100 mm on the shrunken board
    np.testing.assert_allclose(shrunk.board_from_machine([[0.0, 97.0]]), [[0.0, 100.0]], atol=1e-9)
    np.testing.assert_allclose(nominal.board_from_machine([[30.0, 97.0]]), [[30.0, 97.0]], atol=1e-9)
    np.testing.assert_allclose(shrunk.board_from_machine([[30.0, 97.0]]), [[30.0, 100.0]], atol=1e-9)


def test_reflectance_convention():
    board = BoardSpec()
    black, white = board.reflectance
    uv = np.array([centre_of((0, 0)), centre_of((1, 0)), centre_of((1, 1)), centre_of((0, 1)),
                   centre_of(WHITE), centre_of(BLACK)])
    np.testing.assert_allclose(board.reflectance_at(uv), [white, black, white, black, white, black])
    # the margin is unprinted paper, the table lies beyond
    np.testing.assert_allclose(board.reflectance_at([[-5.0, 50.0], [-board.margin - 5.0, 50.0]]),
                               [white, board.background])
    assert board.is_white([[0, 0], [3, 1], [2, 1]]).tolist() == [True, True, False]


def test_specs_reject_bad_values():
    with pytest.raises(ValueError, match="square"):
        BoardSpec(square=0.0)
    with pytest.raises(ValueError, match="print_scale"):
        BoardSpec(print_scale=(1.0, -0.97))
    with pytest.raises(ValueError, match="dist"):
        CameraSpec(dist=(0.1, 0.0))
    with pytest.raises(ValueError, match="laser_sigma"):
        LightSpec(laser_sigma=0.0)


# -- the camera ----------------------------------------------------------------------

def test_image_format_and_protocol(ideal):
    world, cam = ideal
    assert isinstance(cam, Camera)
    spot_to(world, cam, centre_of(WHITE))
    world.outputs.update(laser=1.0, leds=0.0)
    img = cam.grab()
    assert img.shape == (cam.height, cam.width) == (875, 700)
    assert img.dtype == np.uint8
    np.testing.assert_allclose(cam.intrinsics.K, cam.spec.K)
    np.testing.assert_allclose(cam.intrinsics.dist, cam.spec.dist)


def test_grab_takes_simulated_time_and_can_fail(ideal):
    world, cam = ideal
    t = world.time
    cam.grab()
    assert world.time == pytest.approx(t + cam.spec.frame_time)
    cam.fail_next = 1
    with pytest.raises(DeviceError, match="no frame"):
        cam.grab()
    assert cam.grab().shape == (875, 700)


def test_led_image_shows_the_board(ideal):
    world, cam = ideal
    spot_to(world, cam, centre_of(WHITE))
    img = cam.render(laser=0.0, leds=1.0)
    squares = [WHITE, BLACK, (17, 18), (18, 18), (16, 17), (17, 16)]
    px = cam.project_board(np.array([centre_of(ij) for ij in squares]))
    values = [float(img[int(round(y)), int(round(x))]) for x, y in px]
    whites = [v for ij, v in zip(squares, values) if sum(ij) % 2 == 0]
    blacks = [v for ij, v in zip(squares, values) if sum(ij) % 2 == 1]
    assert min(whites) > 160 and max(whites) < 235          # white paper under the LEDs: ~200
    assert max(blacks) < 40
    assert min(whites) - max(blacks) > 120
    # LEDs off: only the room light, a dim board
    dim = cam.render(laser=0.0, leds=0.0)
    assert dim.max() < 50


def test_laser_image_shows_the_spot_at_its_projection(ideal):
    world, cam = ideal
    spot_to(world, cam, centre_of(WHITE) + [1.2, -0.7])
    world.outputs.update(laser=1.0, leds=0.0)
    img = cam.grab()
    true_px = cam.true_spot_pixel()
    assert np.all(true_px > 0) and np.all(true_px < [cam.width, cam.height])
    blurred = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 2.0)
    y, x = np.unravel_index(np.argmax(blurred), blurred.shape)
    assert np.hypot(x - true_px[0], y - true_px[1]) < 2.0
    np.testing.assert_allclose(centroid(laser_only(cam), true_px), true_px, atol=0.3)
    assert 150 < img.max() < 255                            # bright, not saturated by default
    assert np.median(img) < 30                              # over a dim board


def test_spot_is_dimmer_on_a_black_square(ideal):
    world, cam = ideal
    spot_to(world, cam, centre_of(WHITE))
    on_white = peak(laser_only(cam), cam.true_spot_pixel())
    spot_to(world, cam, centre_of(BLACK))
    on_black = peak(laser_only(cam), cam.true_spot_pixel())
    black, white = cam.board.reflectance
    assert on_black / on_white == pytest.approx(black / white, rel=0.25)


def test_bias_free_removes_the_brightness_dependence():
    world = ideal_world()
    cam = SimCamera(world, lights=LightSpec(bias_free=True), rng=np.random.default_rng(6))
    spot_to(world, cam, centre_of(WHITE))
    on_white = peak(laser_only(cam), cam.true_spot_pixel())
    spot_to(world, cam, centre_of(BLACK))
    on_black = peak(laser_only(cam), cam.true_spot_pixel())
    assert on_black == pytest.approx(on_white, rel=0.05)


@pytest.mark.parametrize("bias_free", [False, True])
def test_spot_on_an_edge_looks_shifted_toward_white(bias_free):
    """Section 4 of the paper: near a black-white edge the detected spot moves to the white side."""
    world = ideal_world()
    cam = SimCamera(world, lights=LightSpec(bias_free=bias_free), rng=np.random.default_rng(7))
    edge = np.array([(WHITE[0] + 1) * S, (WHITE[1] + 0.5) * S])       # between WHITE and BLACK
    spot_to(world, cam, edge - [0.1, 0.0])
    true_px = cam.true_spot_pixel()
    toward_white = cam.project_board(centre_of(WHITE)[None, :])[0] - true_px
    toward_white /= np.linalg.norm(toward_white)
    shift = (centroid(laser_only(cam), true_px) - true_px) @ toward_white
    if bias_free:
        assert abs(shift) < 0.3
    else:
        assert shift > 2.0          # px; ~0.1 mm at 20 px/mm


def test_saturation_is_possible_with_a_strong_laser():
    world = ideal_world()
    cam = SimCamera(world, lights=LightSpec(laser_power=3.0), rng=np.random.default_rng(8))
    spot_to(world, cam, centre_of(WHITE))
    img = cam.render(laser=1.0, leds=0.0)
    assert (img == 255).sum() > 20


def test_jitter_changes_between_stops_not_within_one():
    world = SimWorld("paper_like")
    cam = camera_for_world(world, seed=11)
    world.move((10.0, 20.0, 0.0))
    pose = cam.true_pose()
    world.outputs.update(laser=1.0, leds=0.0)
    first = cam.project_board(cam.true_spot_board()[None, :])
    cam.grab()
    world.outputs.update(laser=0.0, leds=1.0)
    cam.grab()
    again = cam.true_pose()
    np.testing.assert_array_equal(again.rotation, pose.rotation)
    np.testing.assert_array_equal(again.centre, pose.centre)
    np.testing.assert_array_equal(cam.project_board(cam.true_spot_board()[None, :]), first)
    # leave and come back: a new stop, a new pose of the loose mount
    world.move((15.0, 20.0, 0.0))
    world.move((10.0, 20.0, 0.0))
    back = cam.true_pose()
    assert not np.allclose(back.rotation, pose.rotation)
    assert not np.allclose(back.centre - world.true_tcp(), pose.centre - world.true_tcp(), atol=1e-4)
    # the jitter has the size the spec says
    shifts, tilts = [], []
    for k in range(200):
        world.move((10.0 + (k % 2), 20.0, 0.0))
        p = cam.true_pose()
        shifts.append(p.centre - world.true_tcp() - np.asarray(cam.spec.mount_offset))
        r, _ = cv2.Rodrigues(cam.spec.mount_matrix.T @ p.rotation)
        tilts.append(np.degrees(r.ravel()))
    assert np.std(shifts) == pytest.approx(cam.spec.jitter_shift, rel=0.2)
    assert np.std(tilts) == pytest.approx(cam.spec.jitter_tilt, rel=0.2)


def test_seeded_rendering_is_reproducible():
    def run(seed):
        world = SimWorld("paper_like")
        cam = camera_for_world(world, seed=seed)
        out = []
        for p in [(0.0, 0.0, 0.0), (5.0, 0.0, 0.0)]:
            world.move(p)
            world.outputs.update(laser=1.0, leds=0.0)
            out.append(cam.grab())
            world.outputs.update(laser=0.0, leds=1.0)
            out.append(cam.grab())
        return out

    a, b, c = run(1), run(1), run(2)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, z) for x, z in zip(a, c))


def test_containing_square_in_view_over_the_workspace():
    """The paper's setup condition: the spot and all sides of its square are always in the image."""
    world = SimWorld("paper_like")
    cam = camera_for_world(world, seed=12)
    board = cam.board
    margin = 5.0
    worst = np.inf
    for z in (0.0, 2.0):
        for p in CircularGrid(PAPER_RADIUS, 12.5, z=z).points:
            world.move(p)
            uv = cam.true_spot_board()
            corners = board.square_corners(board.square_index(uv[None, :])[0])
            px = cam.project_board(np.vstack([corners, uv]))
            lo = np.min(np.minimum(px, [cam.width - 1, cam.height - 1] - px))
            worst = min(worst, lo)
    assert worst > margin, f"a square came within {worst:.1f} px of the image border"


def test_rendered_board_matches_projection():
    """A corner of the board in the LED image sits where the camera model projects it."""
    world = ideal_world()
    cam = SimCamera(world, rng=np.random.default_rng(9))
    spot_to(world, cam, centre_of(WHITE))
    img = cam.render(laser=0.0, leds=1.0)
    corner = np.array([[18.0 * S, 18.0 * S]])
    px = cam.project_board(corner).astype(np.float32).reshape(-1, 1, 2)
    refined = cv2.cornerSubPix(img, px.copy(), (9, 9), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
    assert np.linalg.norm(refined - px) < 0.1


def test_pose_helpers():
    R = CameraSpec().mount_matrix
    pose = CameraPose(rotation=R, centre=np.array([1.0, 2.0, 80.0]))
    rvec, tvec = pose.rvec_tvec()
    X = np.array([[0.0, 0.0, 0.0], [3.0, -2.0, 1.0]])
    cam = pose.camera_from_parent(X)
    Rc, _ = cv2.Rodrigues(rvec)
    np.testing.assert_allclose(X @ Rc.T + tvec, cam, atol=1e-12)
    # the default mount looks down and toward the tool axis
    assert pose.optical_axis[2] < -0.9 and pose.optical_axis[0] < -0.2
