"""Tests of pkmcal.export.gcode: parsing, compensated rewriting, bad input, run_gcode, the CLI."""

import hashlib
import os
from decimal import Decimal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pkmcal.cli import main
from pkmcal.compensation import Compensation, Region
from pkmcal.drivers import open_sim_rig
from pkmcal.fitting import PolynomialFitter
from pkmcal.export.gcode import (
    HEADER_TAG,
    CompensateReport,
    GcodeError,
    GcodeState,
    compensate_file,
    compensate_lines,
    iter_moves,
    run_gcode,
)
from pkmcal.sim import OracleCompensation
from pkmcal.workspace import CircularGrid

REGION = Region((0.0, 0.0), 127.49)
IDENTITY = Compensation.identity(Region((0.0, 0.0), 130.0))


def _curvy():
    """A cubic xyz compensation with large curvature (chords of 100 mm deviate ~0.1 mm)."""
    g = CircularGrid(127.49, 10.0).points[:, :2]
    u, v = g[:, 0] / 100.0, g[:, 1] / 100.0
    fx = PolynomialFitter(3).fit(g, 1.0 * (u ** 2 - v ** 2) + 0.3 * u ** 3 + 0.2)
    fy = PolynomialFitter(3).fit(g, 0.8 * u * v - 0.4 * v ** 3)
    fz = PolynomialFitter(3).fit(g, 0.5 * (u ** 2 + v ** 2) - 0.3 * u * v ** 2)
    return Compensation(x=fx, y=fy, z=fz, region=REGION)


CURVY = _curvy()


def lines_of(text):
    return text.splitlines(keepends=True)


def comp_text(text, comp=CURVY, **kw):
    return "".join(compensate_lines(lines_of(text), comp, **kw))


def body(out):
    """Output lines without the header comment."""
    return [ln for ln in lines_of(out) if not ln.startswith(HEADER_TAG) and not ln.startswith("; pkmcal: coord")]


def physical_from_command(comp, c):
    """Invert eq. 11 by fixed-point iteration (the compensation is a small correction)."""
    c = np.atleast_2d(np.asarray(c, dtype=float))
    p = c.copy()
    for _ in range(60):
        p += c - comp.command_from_physical(p, extrapolate=True)
    return p


def point_polyline_distance(points, poly):
    """Distance [mm] of each point (P, 3) from a polyline (K+1, 3)."""
    a, b = poly[:-1], poly[1:]
    d = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-30)
    w = points[:, None, :] - a[None, :, :]
    h = np.clip(np.einsum("pkj,kj->pk", w, d) / L2, 0.0, 1.0)
    r = w - h[:, :, None] * d[None, :, :]
    return np.sqrt(np.einsum("pkj,pkj->pk", r, r)).min(axis=1)


def move_groups(out):
    """Command polylines of the output, one per input move tagged ';m<i>' (first piece carries the tag)."""
    outl = lines_of(out)
    tag_of_line = {}
    cur = None
    for no, ln in enumerate(outl, start=1):
        if ";m" in ln:
            cur = int(ln.split(";m")[1].split()[0])
        elif not ln.lstrip().upper().startswith(("G0", "G1")):
            cur = None
        tag_of_line[no] = cur
    groups = {}
    for m in iter_moves(outl):
        t = tag_of_line[m.line]
        if t is None:
            continue
        if t not in groups:
            groups[t] = [m.start]
        groups[t].append(m.end)
    return {k: np.array(v) for k, v in groups.items()}


def path_job(points, header="G90\n", tag=True, extra=""):
    lines = [header]
    for i, p in enumerate(points):
        lines.append(f"G1 X{p[0]:.3f} Y{p[1]:.3f} Z{p[2]:.3f}{extra}" + (f" ;m{i}" if tag else "") + "\n")
    return "".join(lines)


def random_points(n, seed, radius=120.0):
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(size=n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.round(np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0, 5, n)]), 3)


# -- parsing --------------------------------------------------------------------


def test_iter_moves_absolute_relative_case_and_no_spaces():
    ms = list(iter_moves(lines_of("G90\ng1x10y5z1 f1200\nG1 X20 ; c\n(paren) G91 (more)\nG1 X-5 Y2\n"
                                  "X1\nG0 Z3\n")))
    assert [m.line for m in ms] == [2, 3, 5, 6, 7]
    assert np.isnan(ms[0].start).all()
    np.testing.assert_allclose([m.end for m in ms], [[10, 5, 1], [20, 5, 1], [15, 7, 1], [16, 7, 1], [16, 7, 4]])
    assert [m.feed for m in ms] == [1200.0] * 5
    assert [m.rapid for m in ms] == [False, False, False, False, True]


def test_line_numbers_checksums_and_comments_are_parsed():
    ms = list(iter_moves(["N10 G1 X1 Y2 Z3*82\n", "N11 G1 X4 (move) Y5 ; done\n", "N12 G1 X6*85 ; c\n"]))
    np.testing.assert_allclose([m.end for m in ms], [[1, 2, 3], [4, 5, 3], [6, 5, 3]])


def test_extruder_modes_follow_marlin():
    ms = list(iter_moves(lines_of("G1 X0 Y0 Z0\nM83\nG1 X1 E2\nG1 X2 E2\nM82\nG1 X3 E6\nM83\nG91\nG90\n"
                                  "G1 X4 E7\nG91\nG1 X1 E1\nG92 E0\nG90\nG1 X6 E0.5\n")))
    assert [m.extrude for m in ms] == [0.0, 2.0, 2.0, 2.0, 1.0, 1.0, 0.5]


def test_g92_shifts_declares_and_resets():
    st_ = GcodeState()
    for no, ln in enumerate(["G92 X0 Y0 Z10", "G1 X50 Y10", "G92 X0 Y0", "G1 X5 Y5", "G92.1"], start=1):
        st_.parse(no, ln)
    assert st_.machine_position() == [55.0, 15.0, 10.0]
    assert st_.position == [55.0, 15.0, 10.0] and st_.offset == [0.0, 0.0, 0.0]
    ms = list(iter_moves(["G92 X0 Y0 Z10", "G1 X50 Y10", "G92 X0 Y0 E0", "G1 X5 Y5 E1"]))
    np.testing.assert_allclose(ms[1].start, [50, 10, 10])
    np.testing.assert_allclose(ms[1].end, [55, 15, 10])
    assert ms[1].extrude == 1.0


def test_bare_g92_policies():
    with pytest.raises(GcodeError, match="G92 without axes") as e:
        list(iter_moves(["G1 X5 Y5 Z5", "G92", "G1 X6"], source="job.gcode"))
    assert e.value.line == 2 and "job.gcode, line 2" in str(e.value)
    zero = list(iter_moves(["G1 X5 Y5 Z5", "G92", "G1 X6"], bare_g92="zero"))
    np.testing.assert_allclose(zero[1].end, [11, 5, 5])      # X6 in the shifted frame = machine 11
    ignore = list(iter_moves(["G1 X5 Y5 Z5", "G92", "G1 X6"], bare_g92="ignore"))
    np.testing.assert_allclose(ignore[1].end, [6, 5, 5])


def test_homing_makes_the_position_unknown_unless_home_is_given():
    ms = list(iter_moves(["G1 X1 Y2 Z3", "G28", "G1 Z5"]))
    assert np.isnan(ms[1].end[:2]).all() and ms[1].end[2] == 5
    ms = list(iter_moves(["G28", "G1 Z5"], home_position=(0, 0, 300)))
    np.testing.assert_allclose(ms[0].start, [0, 0, 300])
    np.testing.assert_allclose(ms[0].end, [0, 0, 5])


def test_modal_motion_and_missing_motion():
    ms = list(iter_moves(["G0 X0 Y0 Z0", "X10 Y5", "G1 X1", "Y7"]))
    assert [m.rapid for m in ms] == [True, True, False, False]
    np.testing.assert_allclose(ms[-1].end, [1, 7, 0])
    with pytest.raises(GcodeError, match="without a motion command") as e:
        list(iter_moves(["; start", "X10 Y5"]))
    assert e.value.line == 2


def test_arcs_in_both_forms_and_directions():
    ms = list(iter_moves(["G1 X0 Y0 Z0", "G2 X10 Y0 I5 J0 E3"], arc_tolerance=0.001))
    pts = np.array([m.end for m in ms[1:]])
    np.testing.assert_allclose(np.hypot(pts[:, 0] - 5, pts[:, 1]), 5.0, atol=1e-9)
    assert (pts[:-1, 1] > 0).all()                                   # clockwise from (0,0) passes over the top
    assert sum(m.extrude for m in ms[1:]) == pytest.approx(3.0)
    ms = list(iter_moves(["G1 X0 Y0 Z0", "G3 X10 Y0 R5"]))
    assert (np.array([m.end for m in ms[1:]])[:-1, 1] < 0).all()     # counter-clockwise passes below
    ms = list(iter_moves(["G1 X0 Y0 Z0", "G2 X10 Y0 R-10"]))          # R < 0: the long way round
    pts = np.array([m.end for m in ms[1:]])
    assert pts[:, 1].max() > 10.0
    np.testing.assert_allclose(np.hypot(pts[:, 0] - 5, pts[:, 1] - np.sqrt(75)), 10.0, atol=1e-9)
    full = list(iter_moves(["G1 X10 Y0 Z0", "G3 I-10 J0 Z2"]))       # full helical circle
    ang = np.unwrap(np.arctan2([m.end[1] for m in full[1:]], [m.end[0] for m in full[1:]]))
    assert ang[-1] - ang[0] == pytest.approx(2 * np.pi, abs=0.05) and full[-1].end[2] == pytest.approx(2.0)


# -- rewriting ----------------------------------------------------------------


PASS_LINES = ["; a comment with ünïcödé\n", "M104 S200 ; heat\r\n", "T0\n", "   \n", "\n", "(paren comment)\n",
              "M117 Hello 1.2.3 (x\n", "G4 P100\n", "G21\n", "M107\n", "G1 F1200\n", "G1 E-1.5 F2400\n",
              "G92 E0\n", "M83\n", "G90\n", "@pause\n", "$H\n", "G28\n", "N5 M105*34\n", "M110 N7\n"]


def test_pass_through_lines_are_byte_identical():
    job = ["G1 X0 Y0 Z1 ;m0\n"]
    for i, ln in enumerate(PASS_LINES):
        job.append(ln)
        if ln != "G28\n":
            job.append(f"G1 X{5 * i + 5} Y{(-1) ** i * 40} Z1 ;m{i + 1}\n")
    out = list(compensate_lines(job, CURVY))
    kept = [ln for ln in out if not (";m" in ln or ln.startswith(("G1 X", "G1 Y", "G1 Z", HEADER_TAG,
                                                                   "; pkmcal: coord")))]
    assert kept == PASS_LINES
    assert out[0].startswith(HEADER_TAG)


def test_identity_leaves_coordinates_unchanged():
    job = ("G90\nM82\nG92 E0\nG1 X0 Y0 Z0.3 F3000\nG1 X100 Y-20 E5\nG0 X-100 Y60 Z2\nG91\nG1 X10 Y-5 E1\n"
           "G90\nG1 X-50.25 Y30.125\n")
    out = comp_text(job, IDENTITY)
    a, b = list(iter_moves(lines_of(job))), list(iter_moves(body(out)))
    assert len(a) == len(b)
    for m, n in zip(a, b):
        np.testing.assert_allclose(n.end, m.end, atol=1e-12)
        assert n.extrude == m.extrude and n.feed == m.feed and n.rapid == m.rapid
    assert "G1 X100.0 Y-20.0 E5\n" in out and "G1 X10.0 Y-5.0 E1\n" in out


def test_compensated_points_are_the_compensation_of_the_targets():
    pts = random_points(30, seed=1)
    out = comp_text(path_job(pts))
    groups = move_groups(out)
    ends = np.array([groups[i][-1] for i in range(len(pts))])
    np.testing.assert_allclose(ends, CURVY.command_from_physical(pts), atol=0.6e-4)
    assert sum(len(g) - 1 for g in groups.values()) > len(pts)     # long moves were split


def test_relative_and_absolute_jobs_give_the_same_compensated_path():
    pts = random_points(25, seed=2)
    absj = path_job(pts, tag=False)
    d = np.diff(pts, axis=0)
    relj = (f"G90\nG1 X{pts[0, 0]:.3f} Y{pts[0, 1]:.3f} Z{pts[0, 2]:.3f}\nG91\n"
            + "".join(f"G1 X{v[0]:.3f} Y{v[1]:.3f} Z{v[2]:.3f}\n" for v in d))
    a = np.array([m.end for m in iter_moves(body(comp_text(absj)))])
    r = np.array([m.end for m in iter_moves(body(comp_text(relj)))])
    assert a.shape == r.shape and len(a) > len(pts)
    np.testing.assert_allclose(r, a, atol=1e-9)
    assert any(ln.startswith("G1 X-") or ln.startswith("G1 X0.") for ln in body(comp_text(relj))[3:])


def test_g92_shift_is_followed_in_the_controller_frame():
    job = "G1 X50 Y50 Z1\nG92 X0 Y0\nG1 X10 Y0\nG91\nG1 X5 Y5\nG90\nG92.1\nG1 X-20 Y40\n"
    out = comp_text(job)
    ends = [m.end for m in iter_moves(body(out))]
    want = CURVY.command_from_physical(np.array([[50, 50, 1], [60, 50, 1], [65, 55, 1], [-20, 40, 1.0]]))
    for w in want:
        assert min(np.abs(np.asarray(ends) - w).max(axis=1)) < 1e-4
    np.testing.assert_allclose(ends[-1], want[-1], atol=1e-4)
    assert "G92 X0 Y0\n" in out and "G92.1\n" in out


def test_pure_z_move_is_corrected_without_xy_words():
    out = body(comp_text("G1 X10 Y10 Z1\nG1 Z5\n"))
    assert out[-1].startswith("G1 Z") and "X" not in out[-1] and "Y" not in out[-1]
    z = float(out[-1].split("Z")[1])
    assert z == pytest.approx(CURVY.command_from_physical([10, 10, 5])[2], abs=1e-4)
    assert z != pytest.approx(5.0, abs=1e-3)


def test_unknown_position_rule():
    rep = CompensateReport()
    out = body(comp_text("G28\nG1 Z15 F6000\nG1 X-100 Y10\nG1 X100 Y10\n", report=rep))
    assert out[1] == "G1 Z15 F6000 ; pkmcal: not compensated, position of X Y not known yet\n"
    c = CURVY.command_from_physical([-100, 10, 15])
    want = f"G1 X{round(float(c[0]), 4)!r} Y{round(float(c[1]), 4)!r} Z{round(float(c[2]), 4)!r}\n"
    assert out[2] == want                                                                # one segment
    assert len(out) > 4                                                                  # the next one is split
    assert (rep.uncompensated, rep.first_uncompensated_line, rep.compensated, rep.moves) == (1, 2, 2, 3)
    out = body(comp_text("G28\nG1 Z15\n", home_position=(0, 0, 300)))
    assert len(out) == 2 and "pkmcal" not in out[1]
    ms = list(iter_moves(out, home_position=(0, 0, 300)))
    np.testing.assert_allclose(ms[0].end, CURVY.command_from_physical([0, 0, 15]), atol=0.6e-4)


def test_e_is_split_exactly_in_relative_mode_and_in_proportion():
    pts = random_points(12, seed=3)
    job = "M83\n" + "".join(f"G1 X{p[0]:.3f} Y{p[1]:.3f} Z1 E{0.5 + i / 7:.5f} F1800 ;m{i}\n"
                            for i, p in enumerate(pts))
    out = comp_text(job)
    groups, lines_out = {}, lines_of(out)
    cur = None
    for ln in lines_out:
        if ";m" in ln:
            cur = int(ln.split(";m")[1])
            groups[cur] = []
        if cur is not None and ln.startswith("G1"):
            groups[cur].append(ln)
    split = 0
    for i in range(len(pts)):
        es = [Decimal(w[1:]) for ln in groups[i] for w in ln.split(";")[0].split() if w.startswith("E")]
        assert sum(es) == Decimal(f"{0.5 + i / 7:.5f}")
        assert sum("F1800" in ln for ln in groups[i]) == 1 and "F1800" in groups[i][0]
        split += len(groups[i]) > 1
        if i and len(groups[i]) > 2:
            # E follows the physical length of each piece.
            cmd = np.array([m.end for m in iter_moves(groups[i - 1][-1:] + groups[i])])
            phys = physical_from_command(CURVY, cmd)
            seg = np.linalg.norm(np.diff(phys, axis=0), axis=1)
            np.testing.assert_allclose(np.array(es, dtype=float) / float(sum(es)), seg / seg.sum(), atol=2e-5)
    assert split >= 6


def test_e_is_split_in_absolute_mode():
    out = body(comp_text("M82\nG92 E2\nG1 X0 Y-40 Z1\nG2 X0 Y40 I0 J40 E10\n", IDENTITY, tolerance=0.01))
    es = [float(w[1:]) for ln in out if ln.startswith("G1") for w in ln.split() if w.startswith("E")]
    assert len(es) > 10 and es[-1] == 10.0 and out[-1].rstrip().endswith("E10")
    np.testing.assert_allclose(es, 2 + 8 * np.arange(1, len(es) + 1) / len(es), atol=1e-5)


def test_rapids_stay_rapid_and_extra_words_repeat():
    out = body(comp_text("G1 X-100 Y0 Z1\nG0 X100 Y0\nG1 X-100 Y10 S500 F900\n"))
    g0 = [ln for ln in out if ln.startswith("G0")]
    g1 = [ln for ln in out[2:] if ln.startswith("G1")]
    assert len(g0) > 1 and len(g1) > 1
    assert all(ln.rstrip().endswith("S500") for ln in g1[1:]) and sum("F900" in ln for ln in g1) == 1


def test_line_numbers_are_renumbered_with_checksums():
    def cs(s):
        x = 0
        for b in s.encode():
            x ^= b
        return x

    raw = ["M110 N0", "G1 X-100 Y0 Z1", "G1 X100 Y5", "M105", "G1 X-100 Y-5"]
    job = [f"N{i} {s}*{cs(f'N{i} {s}')}\n" for i, s in enumerate(raw)]
    out = body("".join(compensate_lines(job, CURVY)))
    assert out[0] == job[0]                          # pass-through, nothing added before it
    assert out[1].startswith("N1 G1 X") and out[1] != job[1]
    nums = [int(ln.split()[0][1:]) for ln in out]
    assert nums == list(range(len(out))) and len(out) > len(job)
    for ln in out:
        text, c = ln.rstrip("\n").rsplit("*", 1)
        assert int(c) == cs(text)


def test_m110_restarts_the_numbering():
    job = ["N1 G1 X-100 Y0 Z1*79\n", "N2 G1 X100 Y5\n", "M110 N10\n", "N11 M105\n", "N12 G1 X0 Y0\n"]
    out = body("".join(compensate_lines(job, CURVY)))
    i = out.index("M110 N10\n")
    assert i > 2 and out[i + 1] == "N11 M105\n" and out[i + 2].startswith("N12 G1")
    assert [int(ln.split()[0][1:]) for ln in out[:i]] == list(range(1, i + 1))


def test_chunking_does_not_change_the_output():
    pts = random_points(40, seed=4)
    job = path_job(pts, extra=" E0.1") + "G92 X0 Y0\nG91\nG1 X5 Y5\nG90\nG1 X10 Y-30\nG28\nG1 X1 Y1 Z1\n"
    assert comp_text(job, chunk_lines=3) == comp_text(job)


def test_header_names_the_map_file_and_its_sha256(tmp_path):
    mp = tmp_path / "cal.json"
    CURVY.save(mp)
    src, dst = tmp_path / "job.gcode", tmp_path / "job.compensated.gcode"
    src.write_text("G1 X0 Y0 Z1\nG1 X50 Y50\n")
    rep = compensate_file(src, dst, mp, tolerance=0.002)
    first = dst.read_text().splitlines()[0]
    assert first.startswith(HEADER_TAG) and "cal.json" in first
    assert hashlib.sha256(mp.read_bytes()).hexdigest() in first and "tolerance 0.002 mm" in first
    assert rep.moves == 2 and rep.output == str(dst) and rep.max_deviation <= 0.002
    with pytest.raises(GcodeError, match="already compensated") as e:
        compensate_file(dst, tmp_path / "again.gcode", mp)
    assert e.value.line == 1


# -- tolerance ------------------------------------------------------------------


def _check_tolerance(comp, pts, tol, out):
    groups = move_groups(out)
    for i in range(1, len(pts)):
        poly = groups[i].copy()
        poly[0] = groups[i - 1][-1]
        t = np.linspace(0, 1, 600)[:, None]
        curve = comp.command_from_physical(pts[i - 1] + t * (pts[i] - pts[i - 1]), extrapolate=True)
        assert point_polyline_distance(curve, poly).max() <= tol
        s = np.linspace(0, 1, 25)[:, None, None]
        chord_pts = (poly[:-1] + s * (poly[1:] - poly[:-1])).reshape(-1, 3)
        assert point_polyline_distance(chord_pts, curve).max() <= tol
        # Through the exact inverse, the physical path is the requested line.
        phys = physical_from_command(comp, chord_pts)
        w = phys - pts[i - 1]
        length = np.linalg.norm(pts[i] - pts[i - 1])
        if length > 0:
            u = (pts[i] - pts[i - 1]) / length
            w = w - (w @ u)[:, None] * u
        assert np.linalg.norm(w, axis=1).max() <= tol


@pytest.mark.parametrize("tol", [0.005, 0.001])
def test_segments_stay_within_the_tolerance(tol):
    pts = random_points(16, seed=5)
    out = comp_text(path_job(pts), tolerance=tol)
    _check_tolerance(CURVY, pts, tol, out)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-85, 85), st.floats(-85, 85), st.floats(0, 10)), min_size=2, max_size=5),
       st.sampled_from([0.001, 0.003, 0.02]))
def test_tolerance_property(points, tol):
    pts = np.round(np.array(points), 3)
    _check_tolerance(CURVY, pts, tol, comp_text(path_job(pts), tolerance=tol))


def test_compensated_arc_stays_within_the_tolerance():
    tol = 0.002
    out = comp_text("G1 X60 Y0 Z2 ;m0\nG3 I-60 J0 E5 ;m1\n; end\n", tolerance=tol)
    poly = move_groups(out)[1]
    th = np.linspace(0, 2 * np.pi, 1500)
    curve = CURVY.command_from_physical(np.column_stack([60 * np.cos(th), 60 * np.sin(th), np.full_like(th, 2)]))
    assert point_polyline_distance(curve, poly).max() <= tol
    s = np.array([0.25, 0.5, 0.75])[:, None, None]
    assert point_polyline_distance((poly[:-1] + s * (poly[1:] - poly[:-1])).reshape(-1, 3), curve).max() <= tol
    es = [Decimal(w[1:]) for ln in body(out)[1:] for w in ln.split(";")[0].split() if w.startswith("E")]
    assert len(es) == len(poly) - 1 and es[-1] == Decimal(5)                 # absolute E (G90, no M83)


def test_relative_job_after_homing_is_passed_through_and_reported():
    rep = CompensateReport()
    out = body(comp_text("G28\nG91\nG1 X10 Y5\nG1 Z-2\n", report=rep))
    assert out[2].startswith("G1 X10 Y5 ; pkmcal: not compensated") and out[3].startswith("G1 Z-2 ; pkmcal")
    assert (rep.moves, rep.compensated, rep.uncompensated, rep.first_uncompensated_line) == (2, 0, 2, 3)


class NanCompensation:
    def command_from_physical(self, targets, *, extrapolate=False):
        t = np.array(targets, dtype=float)
        t[t[:, 0] > 50] = np.nan
        return t


def test_non_finite_compensation_is_refused_with_the_line():
    with pytest.raises(GcodeError, match="no finite command") as e:
        comp_text("G1 X0 Y0 Z0\nG1 X40\nG1 X60\n", NanCompensation())
    assert e.value.line == 3
    with pytest.raises(GcodeError, match="no finite command along") as e:       # the ends are fine, the path not
        comp_text("G1 X45 Y10 Z0\nG2 X45 Y-10 I0 J-10\n", NanCompensation())
    assert e.value.line == 2


@pytest.fixture(scope="module")
def rig():
    return open_sim_rig("paper_like")


def test_oracle_ground_truth_path_is_straight(rig):
    oracle = OracleCompensation(rig.world, directions=(0.0, 0.0, 0.0))
    segs = np.array([[[-110, -30, 0], [105, 50, 0]], [[0, 120, 2], [10, -118, 2]], [[-60, 90, 1], [-40, -100, 1]]])
    job = "".join(f"G0 X{a[0]} Y{a[1]} Z{a[2]}\nG1 X{b[0]} Y{b[1]} Z{b[2]} ;m{i}\n; end\n"
                  for i, (a, b) in enumerate(segs))
    out = comp_text(job, oracle, tolerance=0.002, extrapolate=True)
    groups = move_groups(out)
    for i, (a, b) in enumerate(segs):
        poly = groups[i]
        assert len(poly) > 3
        s = np.linspace(0, 1, 30)[:, None, None]
        phys = oracle.physical_from_command((poly[:-1] + s * (poly[1:] - poly[:-1])).reshape(-1, 3))
        u = (b - a) / np.linalg.norm(b - a)
        w = phys - a
        assert np.linalg.norm(w - (w @ u)[:, None] * u, axis=1).max() <= 0.002
        np.testing.assert_allclose(oracle.physical_from_command(poly[-1:])[0], b, atol=2e-4)


# -- bad input --------------------------------------------------------------------


@pytest.mark.parametrize("arc", ["G2 X10 Y0 I5 J0", "G3 X10 Y0 I5 J0", "G2 X10 Y0 R5", "G3 X10 Y0 R-5"])
def test_arcs_refused_on_request(arc):
    with pytest.raises(GcodeError, match=r"arc \(G[23]\) refused") as e:
        comp_text(f"G1 X0 Y0 Z0\n; x\n{arc}\n", arcs="refuse", source="job.gcode")
    assert e.value.line == 3 and str(e.value).startswith("job.gcode, line 3:")
    assert comp_text(f"G1 X0 Y0 Z0\n{arc}\n").count("\n") > 10            # segmented by default


@pytest.mark.parametrize("text,match", [
    ("G18\n", "G18"), ("G19\n", "G19"), ("G1 X0 Y0 Z0\nG2 X10 Y0 I5 J0 K1\n", "G17"),
    ("G20\n", r"convert the job to mm \(G21\)"), ("G1 X1.2.3\n", "malformed number"),
    ("G1 X0 Y0 Z0\nG2 X10 Y3 I5 J0\n", "not on the circle"), ("G1 X0 Y0 Z0\nG2 X10 Y0 R2\n", "smaller than half"),
    ("G55\n", "work coordinate system"), ("G1 X0 Y0 Z0 A4\n", "3-axis"), ("G93\n", "inverse-time"),
    ("M206 X10\n", "M206"), ("G1 X0 G0 Y0\n", "two motion"), ("G1 X1 X2\n", "twice"),
    ("G1 X0 Y0 Z0 (open\n", "unclosed"), ("G1 X\n", "has no number"), ("G28 G1 X1\n", "separate lines")])
def test_bad_input_is_refused_with_the_line(text, match):
    with pytest.raises(GcodeError, match=match) as e:
        comp_text("; job\n" + text, source="job.gcode")
    assert e.value.line == text.count("\n") + 1 and "job.gcode, line" in str(e.value)


def test_outside_region_is_refused_unless_extrapolating():
    with pytest.raises(GcodeError, match=r"x=129\.0000, y=0\.0000.*outside the calibrated region") as e:
        comp_text("G1 X0 Y0 Z0\nG1 X129 Y0\n")
    assert e.value.line == 2
    assert "X129" not in comp_text("G1 X0 Y0 Z0\nG1 X129 Y0\n", extrapolate=True)
    small = Compensation.identity(Region((0, 0), 50))
    with pytest.raises(GcodeError, match="arc about") as e:                # end points inside, arc outside
        comp_text("G1 X30 Y0 Z0\nG2 X-30 Y0 I-30 J-20\n", small)
    assert e.value.line == 2
    comp_text("G1 X30 Y0 Z0\nG3 X-30 Y0 I-30 J-20\n", small)             # the short way stays inside


def test_binary_files_are_refused_with_the_byte_offset(tmp_path):
    src = tmp_path / "job.bgcode"
    src.write_bytes(b"G1 X0 Y0 Z0\nG1 X1\x00\x01\x02\n")
    with pytest.raises(GcodeError, match="byte offset 17") as e:
        compensate_file(src, tmp_path / "out.gcode", IDENTITY)
    assert e.value.line == 2 and e.value.offset == 17
    src.write_bytes(b"; ok\nG1 X0 Y0 Z0 ; caf\xe9\n")
    with pytest.raises(GcodeError, match="invalid UTF-8 at byte offset 22") as e:
        compensate_file(src, tmp_path / "out.gcode", IDENTITY)
    assert e.value.line == 2
    assert not (tmp_path / "out.gcode").exists()


def test_output_equal_to_input_is_refused(tmp_path):
    src = tmp_path / "job.gcode"
    src.write_text("G1 X0 Y0 Z0\nG1 X10\n")
    before = src.read_bytes()
    for dst in (src, tmp_path / "sub" / ".." / "job.gcode"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        with pytest.raises(GcodeError, match="the output is the input file"):
            compensate_file(src, dst, IDENTITY)
    os.link(src, tmp_path / "hard.gcode")
    with pytest.raises(GcodeError, match="the output is the input file"):
        compensate_file(src, tmp_path / "hard.gcode", IDENTITY)
    assert src.read_bytes() == before


def test_failure_leaves_no_output_and_keeps_the_old_one(tmp_path):
    src = tmp_path / "job.gcode"
    good = "".join(f"G1 X{i % 50} Y{(i * 7) % 50} Z1\n" for i in range(400))
    src.write_text(good + "G1 X1.2.3\n")
    before = src.read_bytes()
    dst = tmp_path / "out.gcode"
    with pytest.raises(GcodeError) as e:
        compensate_file(src, dst, CURVY, chunk_lines=50)
    assert e.value.line == 401
    assert not dst.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["job.gcode"]
    dst.write_text("old output\n")
    with pytest.raises(GcodeError):
        compensate_file(src, dst, CURVY, chunk_lines=50)
    assert dst.read_text() == "old output\n" and src.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.gcode", "out.gcode"]


def test_parameters_are_validated():
    for kw in ({"tolerance": 0.0}, {"tolerance": 1e-5}, {"tolerance": float("nan")}, {"arcs": "fit"},
               {"bare_g92": "maybe"}, {"home_position": (0, 0)}):
        with pytest.raises(ValueError):
            comp_text("G1 X0 Y0 Z0\n", **kw)
    with pytest.raises(TypeError, match="command_from_physical"):
        comp_text("G1 X0 Y0 Z0\n", object())


# -- run_gcode ------------------------------------------------------------------------


class RecordingMachine:
    def __init__(self):
        self.calls = []
        self._pos = np.array([0.0, 0.0, 50.0])

    def home(self):
        self.calls.append(("home",))
        self._pos = np.array([0.0, 0.0, 100.0])

    def move_to(self, commanded, *, speed=None):
        self.calls.append(("move", tuple(np.round(commanded, 9)), speed))
        self._pos = np.asarray(commanded, dtype=float)

    def wait_until_stopped(self):
        self.calls.append(("wait",))

    def set_output(self, name, value):
        self.calls.append(("out", name, value))

    @property
    def position(self):
        return self._pos.copy()


def test_run_gcode_executes_moves_and_outputs():
    m = RecordingMachine()
    job = ("G1 Z5 F600\nG28\nG1 X10 Y0 Z5\nM3 S500\nG1 X20\nM5\nG4 P10\nM106 S127.5\nG0 X0\nM107\nG91\n"
           "G1 Y5\nM104 S200\n")
    n = run_gcode(m, lines_of(job))
    assert n == 5
    assert m.calls == [
        ("move", (0.0, 0.0, 5.0), 10.0), ("home",), ("move", (10.0, 0.0, 5.0), 10.0), ("wait",),
        ("out", "laser", 0.5), ("move", (20.0, 0.0, 5.0), 10.0), ("wait",), ("out", "laser", 0.0), ("wait",),
        ("wait",), ("out", "laser", 0.5), ("move", (0.0, 0.0, 5.0), None), ("wait",), ("out", "laser", 0.0),
        ("move", (0.0, 5.0, 5.0), 10.0), ("wait",)]
    with pytest.raises(GcodeError, match="probing"):
        run_gcode(m, ["G29"])


def test_run_gcode_drives_the_simulator_with_a_compensated_job(rig):
    oracle = OracleCompensation(rig.world, directions=(0.0, 0.0, 0.0))
    out = comp_text("G1 X-50 Y-50 Z5 F1200\nM106 S255\nG1 X60 Y40\nM107\n", oracle, extrapolate=True)
    n = run_gcode(rig.machine, lines_of(out))
    assert n == len([m for m in iter_moves(body(out))])
    np.testing.assert_allclose(oracle.physical_from_command(rig.world.commanded[None])[0], [60, 40, 5], atol=2e-4)
    assert rig.world.outputs["laser"] == 0.0


# -- CLI --------------------------------------------------------------------------------


def test_cli_compensate(tmp_path, capsys):
    mp = tmp_path / "cal.json"
    CURVY.save(mp)
    src = tmp_path / "job.gcode"
    src.write_text("G28\nG1 Z5\nG1 X0 Y0\nG1 X100 Y20 E3\n")
    dst = tmp_path / "job.compensated.gcode"
    assert main(["compensate", str(src), "-o", str(dst), "--map", str(mp), "--tolerance", "0.002"]) == 0
    cap = capsys.readouterr()
    assert "2 of 3 moves compensated" in cap.out
    assert "line 2" in cap.err and "--home" in cap.err
    assert dst.read_text().startswith(HEADER_TAG)
    assert main(["compensate", str(src), "-o", str(dst), "--map", str(mp), "--home", "0", "0", "300"]) == 0
    assert "3 of 3 moves compensated" in capsys.readouterr().out
    src.write_text("G1 X0 Y0 Z0\nG20\n")
    assert main(["compensate", str(src), "-o", str(tmp_path / "x.gcode"), "--map", str(mp)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pkmcal compensate: error:") and "line 2" in err and "G21" in err
    assert main(["compensate", str(src), "-o", str(src), "--map", str(mp)]) == 2
    assert "the output is the input file" in capsys.readouterr().err
    assert main(["compensate", str(src), "-o", str(dst), "--map", str(tmp_path / "missing.json")]) == 2
    src.write_text("G1 X10 Y20 Z1\nG1 Z3\n")
    assert main(["compensate", str(src), "-o", str(dst), "--map", str(mp), "--xy-only"]) == 0
    text = dst.read_text()
    assert "x and y only" in text.splitlines()[0] and hashlib.sha256(mp.read_bytes()).hexdigest() in text
    c = CURVY.command_from_physical([10, 20, 1])
    end = next(iter_moves(lines_of(text))).end
    np.testing.assert_allclose(end, [c[0], c[1], 1.0], atol=0.6e-4)            # x, y compensated, z as asked
    assert text.splitlines()[-1] == "G1 Z3.0"


# -- bad input that was read quietly (issue 12) ------------------------------------


def _cs(text):
    x = 0
    for b in text.encode():
        x ^= b
    return x


@pytest.mark.parametrize("term", ["", "\n", "\r\n", "\r"])
@pytest.mark.parametrize("first", ["G1 X10 Y10 Z5", "\ufeffG1 X10 Y10 Z5",
                                   f"N7 G1 X10 Y10 Z5*{_cs('N7 G1 X10 Y10 Z5')}", "G1 X10 Y10 Z5 ; a move", "%"])
def test_a_one_line_job_keeps_its_move_out_of_the_header(first, term):
    rep = CompensateReport()
    out = "".join(compensate_lines([first + term], CURVY, report=rep))
    lines = out.splitlines(keepends=True)
    assert lines[0].lstrip("\ufeff").startswith(HEADER_TAG if first != "%" else "%")
    head = [ln for ln in lines if "pkmcal" in ln and ln.lstrip("\ufeff%").startswith(";")]
    assert len(head) == 2 and all(ln.endswith(term or "\n") for ln in head)
    assert all("G1" not in ln for ln in head)
    if first == "%":
        assert lines[0] == "%" + (term or "\n") and rep.moves == 0
        return
    assert rep.moves == rep.compensated == 1
    move = [ln for ln in lines if "G1" in ln]
    assert len(move) == 1 and move[0].endswith(term) and not move[0].startswith(";")
    np.testing.assert_allclose(next(iter_moves(move)).end, CURVY.command_from_physical([10, 10, 5]), atol=1e-4)


def test_a_one_line_file_without_final_newline(tmp_path, capsys):
    mp = tmp_path / "cal.json"
    CURVY.save(mp)
    src = tmp_path / "one.gcode"
    src.write_bytes(b"G1 X10 Y10 Z5")
    assert main(["compensate", str(src), "-o", str(tmp_path / "one.out"), "--map", str(mp)]) == 0
    assert "1 of 1 moves compensated" in capsys.readouterr().out
    text = (tmp_path / "one.out").read_text()
    assert text.count("\n") == 2 and text.splitlines()[2].startswith("G1 X10.") and not text.endswith("\n")


@pytest.mark.parametrize("line,why", [
    ("N2 G1 X50 Y10 Z5*7", "does not match"),                            # the example of the issue
    (f"N2 G1 X50 Y10 Z5*{_cs('N2 G1 X50 Y10 Z5') ^ 1}", "does not match"),
    (f"N2 M105*{_cs('N2 M105') ^ 64}", "does not match"),                 # a line passed through
    (f"N2 G92 E0*{_cs('N2 G92 E0') ^ 3}", "does not match"),
    (f"N2 G1 X5 (c) Y1*{_cs('N2 G1 X5 Y1')}", "does not match"),          # the comment is part of the line
    (f"N2 G1 X50 Y10 Z5*{_cs('N2 G1 X50 Y10 Z5')} ; ok*{_cs('N2 G1 X50 Y10 Z5') ^ 5}", None),
    (f"G1 X50 Y10 Z5*{_cs('G1 X50 Y10 Z5') ^ 9}", "does not match"),     # no line number
    ("N2 G1 X50 Y10 Z5*abc", "not a number"), ("N2 G1 X50 Y10 Z5*", "not a number"),
    ("N2 G1 X50 Y10 Z5*300", "not a number"), ("N2 G1 X50 Y10 Z5*7 G1 X1", "not a number"),
    ("N2 G1 X50 Y10 Z5*１２", "not a number")])
def test_a_wrong_checksum_is_refused_never_resigned(line, why):
    job = [f"N1 G1 X0 Y0 Z5*{_cs('N1 G1 X0 Y0 Z5')}\n", line + "\n", "G1 X1 Y1\n"]
    if why is None:                                                      # a checksum inside a comment is text
        assert "; ok*" in "".join(compensate_lines(job, CURVY))
        return
    with pytest.raises(GcodeError, match=why) as e:
        "".join(compensate_lines(job, CURVY, source="job.gcode"))
    assert e.value.line == 2 and str(e.value).startswith("job.gcode, line 2:")
    assert why != "does not match" or "never re-signs" in str(e.value)
    with pytest.raises(GcodeError):
        list(iter_moves(job))


def test_good_checksums_pass_and_a_comment_before_the_star_counts():
    text = "N3 G1 X5 (note) Y1"
    out = "".join(compensate_lines([f"N1 G1 X0 Y0 Z5*{_cs('N1 G1 X0 Y0 Z5')}\n", f"{text}*{_cs(text)}\n"], IDENTITY))
    assert out.count("*") == 2


# Lines that Marlin reads as another command (or as no command) and grbl as a move.
MIXED = {
    "T1 G1 X10 Y5": (None, (10, 5)), "S500 G1 X10 Y5": (None, (10, 5)), "M3 S500 G1 X10 Y5": (None, (10, 5)),
    "M4 G0 X10 Y5": (None, (10, 5)), "M5 X10 Y5": (None, (10, 5)), "G91 G1 X10 Y5": (None, (10, 5)),
    "G91 X10 Y5": (None, (10, 5)), "G4 G0 X10": (None, "refused"), "G1 X10 Y5 M3": ((10, 5), (10, 5)),
    "G1 X10 Y5 T1": ((10, 5), (10, 5)), "E1 G1 X10 Y5": ("refused", (10, 5)), "X10 G1 Y5": ("refused", (10, 5)),
    "F900 G1 X10 Y5": ("refused", (10, 5)),
}


@pytest.mark.parametrize("line", list(MIXED))
def test_a_line_firmwares_read_differently_is_refused_by_default(line):
    job = ["G1 X0 Y0 Z1\n", "G91\n", line + "\n", "G1 X1 Y1\n"]
    with pytest.raises(GcodeError) as e:
        "".join(compensate_lines(job, IDENTITY, source="job.gcode"))
    assert e.value.line == 3 and "job.gcode, line 3" in str(e.value)
    msg = str(e.value)
    assert "separate lines" in msg or ("--dialect" in msg and ("Marlin" in msg and "grbl" in msg))


@pytest.mark.parametrize("dialect", ["marlin", "grbl"])
@pytest.mark.parametrize("line", list(MIXED))
def test_a_line_firmwares_read_differently_follows_the_dialect(line, dialect):
    """Under G91 a hidden move would shift every later relative move: the next move lands where the
    dialect's firmware would put it."""
    want = MIXED[line][0 if dialect == "marlin" else 1]
    job = ["G1 X0 Y0 Z1\n", "G91\n", line + "\n", "G1 X1 Y1\n"]
    if want == "refused":
        with pytest.raises(GcodeError) as e:
            "".join(compensate_lines(job, CURVY, dialect=dialect))
        assert e.value.line == 3
        return
    rep = CompensateReport()
    out = "".join(compensate_lines(job, CURVY, dialect=dialect, report=rep))
    last = list(iter_moves(body(out), dialect=dialect))[-1].end
    if want is None:                         # Marlin does not move there; the line passes unchanged
        assert line + "\n" in body(out) and rep.moves == 2
        target = [1, 1, 1]
    else:
        assert rep.moves == rep.compensated == 3
        target = [want[0] + 1, want[1] + 1, 1]
    np.testing.assert_allclose(last, CURVY.command_from_physical(target), atol=2e-4)


def test_lines_firmwares_read_alike_are_unchanged():
    """A mode that changes nothing, several modes, a text message, configuration words: as before."""
    job = ("G90 G21\nG17 G94\nG1 X0 Y0 Z1\nG0 G90 X10 Y10\nM117 G1 X10 now\nM92 X80 Y80\nM104 S200 T1\n"
           "M118 G0 done\nT0\n")
    out = comp_text(job, IDENTITY)
    for ln in ("G90 G21\n", "G17 G94\n", "M117 G1 X10 now\n", "M92 X80 Y80\n", "M104 S200 T1\n", "T0\n"):
        assert ln in out
    assert "G90\nG0 X10.0 Y10.0\n" in out
    with pytest.raises(ValueError, match="dialect"):
        comp_text(job, IDENTITY, dialect="reprap")


@pytest.mark.parametrize("line", ["$J=G91 X10 F100", "/G1 X10", "/ G0 Y5"])
def test_a_jog_or_block_delete_with_move_words_is_refused(line):
    with pytest.raises(GcodeError) as e:
        comp_text(f"G1 X0 Y0 Z1\n{line}\n", dialect="grbl")
    assert e.value.line == 2


@pytest.mark.parametrize("word,why", [
    ("X1e308", "exponent"), ("X1E3", "exponent"), ("X1.5e-3", "exponent"), ("X10E5", "exponent"),
    ("Y2e+1", "exponent"), ("F1000E2", "exponent"), ("E1e3", "exponent"), ("X.5e1", "exponent"),
    ("X１０", "non-ASCII"), ("X١٠", "non-ASCII"), ("X1\u00a0", "non-ASCII"), ("Z5\u2009", "non-ASCII"),
    ("X1\x0c", "malformed"), ("X\x0b1", "malformed"), ("X1_0", "malformed"), ("X1.2.3", "malformed"),
    ("X--1", "malformed"), ("X+-1", "malformed"), ("X.", "malformed"), ("X-", "malformed"), ("X1-", "malformed"),
    ("Xnan", "no number"), ("Xinf", "no number"), ("Rnan", "no number"), ("X", "no number"), ("Fnan", "no number"),
    ("YZ1", "no number")])
def test_every_malformed_number_is_refused_naming_it(word, why):
    # (the lines are given as a list: str.splitlines would cut at \x0b and \x0c, which no firmware does)
    line = f"G2 Y5 I0 J2.5 {word} F100\n" if word.startswith("R") else f"G1 {word} F100\n"
    with pytest.raises(GcodeError, match=why) as e:
        "".join(compensate_lines(["G1 X0 Y0 Z1\n", line], CURVY, source="job.gcode"))
    assert e.value.line == 2
    assert "line number" not in str(e.value) and "smaller than half" not in str(e.value)


@pytest.mark.parametrize("line", ["G１ X1", "M８３", "N１ G1 X1", "G1 X1 F１"])
def test_non_ascii_digits_in_commands_are_refused(line):
    with pytest.raises(GcodeError, match="ASCII") as e:
        comp_text(f"G1 X0 Y0 Z1\n{line}\n", dialect="grbl")
    assert e.value.line == 2


@pytest.mark.parametrize("words", ["X0E5", "X0.0e7 Y1", "Y5E0.5", "X1 E5"])
def test_an_exponent_that_changes_nothing_is_read_as_the_next_word(words):
    ms = list(iter_moves(["G1 X0 Y0 Z1\n", f"G1 {words}\n"]))
    assert ms[-1].end[0] in (0.0, 1.0)


@pytest.mark.parametrize("words", ["X1 E1 E50", "X1 F1 F2", "X1 S1 S2", "Y5 I0 J2.5 I1", "Y5 R3 R4", "X1 X2",
                                   "X1 P1 P2", "Y1 y2"])
def test_every_duplicated_word_is_refused(words):
    cmd = "G2" if ("I" in words or "R" in words) else "G1"
    with pytest.raises(GcodeError, match="twice") as e:
        comp_text(f"G1 X0 Y0 Z1\n{cmd} {words}\n")
    assert e.value.line == 2


@pytest.mark.parametrize("job,line", [
    ("G1 X0 Y0 Z99999999\n", 1), ("G1 X20000 Y0 Z1\n", 1), ("G1 X0 Y-10001 Z1\n", 1),
    ("G1 X0 Y0 Z1\nG91\nG1 Z5000\nG1 Z5001\n", 4), ("G92 Z100000\n", 1), ("G1 X0 Y0 Z1\nG92 X-20000\nG1 X1\n", 2),
    ("G1 X0 Y0 Z1\nG92 X0\nG1 X-5000\nG1 X-10001\n", 4), ("G1 X0 Y0 Z1\nG2 X0 Y0 I20000 J0\n", 2),
    ("G1 X0 Y0 Z1 E10000000000\n", 1), ("G1 Z20000\n", 1), ("G92 E2000000000\n", 1)])
def test_coordinates_beyond_the_limit_are_refused(job, line):
    with pytest.raises(GcodeError, match=r"beyond ±") as e:
        comp_text(job, extrapolate=True)
    assert e.value.line == line
    with pytest.raises(GcodeError, match=r"beyond ±"):
        list(iter_moves(lines_of(job)))


def test_coordinates_up_to_the_limit_pass():
    out = comp_text("G1 X0 Y0 Z9999\nG1 Z-9999\n", IDENTITY)
    assert "Z9999.0" in out and "Z-9999.0" in out


@pytest.mark.parametrize("line", ["G28 X", "G28 X Y Z", "G28 X0", "G29 X Y", "G30 Z"])
def test_homing_takes_axes_without_numbers(line):
    rep = CompensateReport()
    out = body(comp_text(f"G1 X0 Y0 Z1\n{line}\nG1 X5 Y5 Z5\n", report=rep))
    assert out[1] == line + "\n" and rep.moves == rep.compensated == 2


def test_a_cr_only_file_is_read_line_by_line(tmp_path):
    src = tmp_path / "cr.gcode"
    src.write_bytes(b"G1 X0 Y0 Z1\rG1 X10 Y10\rM5\r")
    rep = compensate_file(src, tmp_path / "cr.out", IDENTITY)
    out = (tmp_path / "cr.out").read_bytes()
    assert rep.lines == 3 and rep.compensated == 2
    assert out.endswith(b"G1 X10.0 Y10.0\rM5\r") and b"\n" not in out
    with pytest.raises(GcodeError, match="carriage return") as e:          # a CR inside a line given as one
        list(compensate_lines(["G1 X0 Y0 Z1\n", "G1 X1\rG1 X2\n"], IDENTITY))
    assert e.value.line == 2 and "two motion" not in str(e.value)


def test_a_broken_compensation_is_named_as_such(tmp_path):
    mp = tmp_path / "cal.json"
    CURVY.save(mp)
    d = __import__("json").loads(mp.read_text())
    d["fitters"]["x"]["coefficients"][0] = float("nan")
    mp.write_text(__import__("json").dumps(d))
    src = tmp_path / "job.gcode"
    src.write_text("G1 X0 Y0 Z1\nG1 X10 Y10\n")
    with pytest.raises(ValueError, match="NaN or infinite coefficients") as e:
        compensate_file(src, tmp_path / "out.gcode", mp)
    assert "cal.json" in str(e.value) and "keep the job inside" not in str(e.value)
    assert not (tmp_path / "out.gcode").exists()


def test_a_full_disk_names_the_output_not_the_input(tmp_path, monkeypatch):
    src = tmp_path / "job.gcode"
    src.write_text("G1 X0 Y0 Z1\nG1 X10 Y10\n")
    dst = tmp_path / "out.gcode"

    def fsync(fd):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(ValueError, match="No space left") as e:
        compensate_file(src, dst, IDENTITY)
    assert str(e.value).startswith(f"{dst}: cannot write the compensated job") and str(src) + ":" not in str(e.value)
    assert not dst.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["job.gcode"]


@pytest.mark.parametrize("how", ["map", "map symlink", "map hard link", "folder"])
def test_the_output_may_not_be_the_map_or_a_folder(tmp_path, how):
    mp = tmp_path / "cal.json"
    IDENTITY.save(mp)
    src = tmp_path / "job.gcode"
    src.write_text("G1 X0 Y0 Z1\n")
    before = mp.read_bytes()
    dst = {"map": lambda: mp, "map symlink": lambda: (tmp_path / "l").symlink_to(mp) or tmp_path / "l",
           "map hard link": lambda: os.link(mp, tmp_path / "h") or tmp_path / "h",
           "folder": lambda: (tmp_path / "d").mkdir() or tmp_path / "d"}[how]()
    with pytest.raises(GcodeError, match="existing folder" if how == "folder" else "the output is the input file"):
        compensate_file(src, dst, mp)
    assert mp.read_bytes() == before


@pytest.mark.parametrize("last,end", [("G1 X100 Y0", 100), ("N2 G1 X100 Y0", 100), ("G2 X0 Y0 I50 J0", 0),
                                      ("G90 G1 X100 Y0", 100)])
def test_a_last_line_without_newline_split_in_pieces_keeps_them_apart(last, end):
    """The pieces of a split move end with a newline, except the very last (found by the fuzz test)."""
    for term in ("\n", "\r\n"):
        job = [f"N1 G1 X-100 Y0 Z1{term}" if last.startswith("N") else f"G1 X-100 Y0 Z1{term}", last]
        out = "".join(compensate_lines(job, CURVY, dialect="grbl"))
        pieces = out.split(term)
        assert not out.endswith(term) and len(pieces) > 4
        assert all(p.count("G1") <= 1 for p in pieces)
        np.testing.assert_allclose(list(iter_moves(out.splitlines(keepends=True)))[-1].end,
                                   CURVY.command_from_physical([end, 0, 1]), atol=1e-4)


def test_an_arc_from_an_unknown_height_is_passed_through_and_reported():
    """Its helix climbs from a z nobody knows (found by the fuzz test)."""
    rep = CompensateReport()
    out = body(comp_text("G1 X0 Y0\nG2 I5 J0 Z1\nG1 X1 Y1\n", report=rep))
    assert out[1].startswith("G2 I5 J0 Z1 ; pkmcal: not compensated")
    assert (rep.moves, rep.compensated, rep.uncompensated) == (3, 1, 2)
