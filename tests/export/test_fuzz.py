"""Fuzz tests of the G-code rewriter and the firmware map readers, from a seeded grammar (Hypothesis).

Each G-code job is a list of lines drawn from a grammar whose every kind of line carries what it
must do under each dialect (None, "marlin", "grbl"): a move, no move, a refusal, or either move or
refusal (the lines whose reading depends on the modes in force). The rewriter is run with the
identity compensation, so that the physical path of its output is the path of its input; then:

- no traceback: the only errors are the documented ones (GcodeError, a ValueError naming the line);
- a line that must be refused is refused (at that line or at an earlier one that may be);
- no silent change of a move: every input line that moves is in the output as moves to the same
  target (compensated, or passed through and reported as not compensated), and every line that
  does not move is in the output as it was;
- the input is never touched (the list, and the file for the command line).

Heightmaps (RepRapFirmware and Klipper) are drawn valid and then damaged in one of many ways: a
valid one reads back its values, a damaged one reads or is refused with a FirmwareMapError, and
``pkmcal firmware import`` exits 0 or 2 with its input unchanged and nothing written on 2.

The grammar is seeded (``derandomize``): every CI run draws the same few hundred cases.
"""

import math
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from pkmcal.cli import main
from pkmcal.compensation import Compensation, Region
from pkmcal.export.firmware import FirmwareMapError, read_firmware_mesh
from pkmcal.export.gcode import CompensateReport, GcodeError, compensate_lines, iter_moves

IDENTITY = Compensation.identity(Region((0.0, 0.0), 1000.0))
DIALECTS = (None, "marlin", "grbl")
FUZZ = settings(derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

MOVE, NONE, REFUSE, EITHER = "move", "none", "refuse", "either"


def _cs(text: str) -> int:
    x = 0
    for b in text.encode():
        x ^= b
    return x


# -- the G-code grammar: (text, {dialect: what it must do}) ---------------------------------------------


def _number(lo=-400, hi=400):
    return st.integers(lo, hi).flatmap(lambda v: st.sampled_from([f"{v / 10:g}", f"{v / 10:.3f}", f"{v / 10:.1f}"]))


def _axes(min_size=1):
    return st.lists(st.sampled_from("XYZ"), min_size=min_size, max_size=3, unique=True).flatmap(
        lambda ax: st.tuples(*[_number() for _ in ax]).map(lambda vs: " ".join(f"{a}{v}" for a, v in zip(ax, vs))))


@st.composite
def _plain_move(draw, extrude=True):
    """G0/G1 with axes, optional E and F: a move for every firmware."""
    words = [draw(st.sampled_from(["G1", "G0", "G01", "g1"])), draw(_axes())]
    if extrude and draw(st.booleans()):
        words.append("E" + draw(_number(0, 50)))
    if draw(st.booleans()):
        words.append(f"F{draw(st.integers(60, 9000))}")
    text = " ".join(words)
    return text.lower() if words[0] == "g1" else text


def _all(what):
    return {d: what for d in DIALECTS}


CLEAN = ["move"] * 5 + ["compact", "arc", "arc", "laser", "mode", "mode", "g92", "home", "pass", "pass", "numbered"]
HOSTILE = ["bad_cs", "mixed_first", "mixed_first", "mixed_after", "lead_word", "g0g90", "malformed", "malformed",
           "modes_two"]


@st.composite
def gcode_line(draw, kinds=tuple(CLEAN)):
    kind = draw(st.sampled_from(kinds))
    if kind == "move":
        return draw(_plain_move()), _all(MOVE)
    if kind == "compact":                      # no spaces at all (no E: X5E2 would be an exponent)
        return "G1" + draw(_axes()).replace(" ", ""), _all(MOVE)
    if kind == "arc":                          # a full circle from wherever the tool is
        i, j = draw(st.sampled_from([(5, 0), (0, -4), (-3, 2)]))
        z = draw(st.sampled_from(["", " Z1", " Z-0.5"]))
        return f"{draw(st.sampled_from(['G2', 'G3']))} I{i} J{j}{z}", _all(MOVE)
    if kind == "laser":
        return draw(_plain_move(extrude=False)) + f" S{draw(st.integers(0, 1000))}", _all(MOVE)
    if kind == "mode":
        return draw(st.sampled_from(["G90", "G91", "M82", "M83", "G21", "G17", "G94"])), _all(NONE)
    if kind == "g92":
        return "G92 " + draw(st.sampled_from(["X1 Y-2", "E0", "Z5", "X0 Y0 Z0 E0", "X-3.5"])), _all(NONE)
    if kind == "home":
        return draw(st.sampled_from(["G28", "G28 X", "G28 X Y", "G28 Z0"])), _all(NONE)
    if kind == "pass":
        return draw(st.sampled_from(["M104 S200", "M106 S255", "M107", "M117 G1 X10 going", "T0", "M400",
                                     "G4 P100", "; G1 X5 in a comment", "(paren) ", "", "   ", "M92 X80 Y80",
                                     "M104 S200 T1", "@pause", "$H"])), _all(NONE)
    if kind in ("numbered", "bad_cs"):
        n = draw(st.integers(0, 99))
        code = f"N{n} {draw(_plain_move())}"
        cs = _cs(code) if kind == "numbered" else _cs(code) ^ draw(st.integers(1, 255))
        return f"{code}*{cs}", _all(MOVE if kind == "numbered" else REFUSE)
    if kind == "mixed_first":                  # Marlin runs the first word only; grbl moves
        head = draw(st.sampled_from(["T1 ", "M3 S500 ", "S500 ", "G91 ", "M5 ", "G4 "]))
        text = head + draw(_plain_move(extrude=False))
        if head == "G4 ":                      # a dwell and a move: refused by grbl's reading
            return text, {None: REFUSE, "marlin": NONE, "grbl": REFUSE}
        return text, {None: REFUSE, "marlin": NONE, "grbl": MOVE}
    if kind == "mixed_after":                  # both move; grbl also runs the command after
        return draw(_plain_move()) + draw(st.sampled_from([" M3", " T1", " M5"])), \
            {None: REFUSE, "marlin": MOVE, "grbl": MOVE}
    if kind == "lead_word":                    # not a command first: Marlin ignores it or repeats a motion
        return draw(st.sampled_from(["E1 ", "X5 ", "F900 "])) + "G1 Y3", {None: REFUSE, "marlin": REFUSE,
                                                                         "grbl": MOVE}
    if kind == "g0g90":                        # the same for both when the job is already absolute
        return "G0 G90 " + draw(_axes()), {None: EITHER, "marlin": MOVE, "grbl": MOVE}
    if kind == "modes_two":
        return draw(st.sampled_from(["G21 G90", "G21 G91", "G17 G21 G90"])), {None: EITHER, "marlin": NONE,
                                                                             "grbl": NONE}
    return draw(st.sampled_from([
        "G1 X1e3", "G1 X10E5 Y0", "G1 Y2.5e-1", "G1 X１０", "G1 X٣", "G1 Xnan", "G1 Rinf", "G1 X1 X2",
        "G1 X1 E1 E2", "G1 X1 F1 F2", "G1 Z99999", "G1 X-20000", "G1 X1.2.3", "G1 X--1", "G1 X1_0", "G20",
        "G1 X1 A5", "G28 G1 X1", "G1 X1\rG1 X2", "G1 X", "G92", "G1 X5 (open", "G1 X1 S１", "M206 X1",
        "N１ G1 X1", "G55", "G2 X10 Y0 R1e9"])), _all(REFUSE)


@st.composite
def gcode_job(draw):
    """A job of clean lines, most with one or two lines that firmwares read differently or that are refused."""
    lines = draw(st.lists(gcode_line(), min_size=1, max_size=14))
    for _ in range(draw(st.sampled_from([0, 1, 1, 2]))):
        lines.insert(draw(st.integers(0, len(lines))), draw(gcode_line(tuple(HOSTILE))))
    terms = draw(st.lists(st.sampled_from(["\n", "\n", "\r\n", "\r"]), min_size=len(lines), max_size=len(lines)))
    if draw(st.booleans()):
        terms[-1] = ""                         # no final newline
    texts = [f"{text} ;L{i}{term}" for i, ((text, _), term) in enumerate(zip(lines, terms))]
    if draw(st.booleans()):
        texts[0] = "\ufeff" + texts[0]
    return texts, [want for _, want in lines]


def _groups(out_lines):
    """Output line indices of each input line, by its ``;L<i>`` tag (pieces follow their tagged line)."""
    groups, cur = {}, None
    for k, ln in enumerate(out_lines):
        if ";L" in ln:
            cur = int(ln.split(";L")[1].split()[0])
            groups.setdefault(cur, [])
        if cur is not None:
            groups[cur].append(k)
    return groups


def _same_point(a, b) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return bool(np.array_equal(np.isnan(a), np.isnan(b)) and np.allclose(a[~np.isnan(a)], b[~np.isnan(b)],
                                                                        atol=2e-4))


def _last_ends(moves) -> dict:
    """Line -> end point of its last move piece."""
    return {m.line: m.end for m in moves}


@settings(FUZZ, max_examples=150)
@given(job=gcode_job())
def test_fuzz_no_move_is_lost_or_changed(job):
    lines, wants = job
    original = list(lines)
    for dialect in DIALECTS:
        first_refusal = next((i + 1 for i, w in enumerate(wants) if w[dialect] == REFUSE), None)
        rep = CompensateReport()
        try:
            out = "".join(compensate_lines(lines, IDENTITY, dialect=dialect, extrapolate=True, report=rep))
        except GcodeError as exc:
            event(f"{dialect}: refused")
            assert exc.line is not None, exc
            what = wants[exc.line - 1][dialect]
            assert what in (REFUSE, EITHER), f"line {exc.line} ({lines[exc.line - 1]!r}) refused: {exc}"
            assert first_refusal is None or exc.line <= first_refusal
            continue
        assert first_refusal is None, f"line {first_refusal} ({lines[first_refusal - 1]!r}) was not refused"
        event(f"{dialect}: rewritten, {min(rep.moves, 5)}+ moves")
        assert lines == original
        assert rep.compensated + rep.uncompensated == rep.moves
        out_lines = out.splitlines(keepends=True)
        groups = _groups(out_lines)
        ins = _last_ends(iter_moves(lines, dialect=dialect))
        outs = _last_ends(iter_moves(out_lines, dialect=dialect))
        for i, want in enumerate(wants):
            what = want[dialect]
            if what == EITHER:
                what = MOVE if i + 1 in ins else NONE
            group = groups[i]
            if what == NONE:
                assert i + 1 not in ins, f"line {i + 1} {lines[i]!r} moved"
                assert [out_lines[k] for k in group] == [lines[i].lstrip("\ufeff")], \
                    (lines[i], [out_lines[k] for k in group])
            else:
                assert i + 1 in ins, f"line {i + 1} {lines[i]!r} was not read as a move"
                ends = [outs[k + 1] for k in group if k + 1 in outs]
                assert ends, f"line {i + 1} {lines[i]!r} lost its move: {[out_lines[k] for k in group]}"
                assert _same_point(ends[-1], ins[i + 1]), (lines[i], ends[-1], ins[i + 1])


@settings(FUZZ, max_examples=60)
@given(job=gcode_job(), dialect=st.sampled_from(["", "marlin", "grbl"]))
def test_fuzz_the_command_never_touches_its_input(job, dialect):
    lines, _ = job
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        IDENTITY.save(d / "cal.json")
        src = d / "job.gcode"
        src.write_bytes("".join(lines).encode("utf-8"))
        before = src.read_bytes(), (d / "cal.json").read_bytes()
        argv = ["compensate", str(src), "-o", str(d / "out.gcode"), "--map", str(d / "cal.json"), "--extrapolate"]
        code = main(argv + (["--dialect", dialect] if dialect else []))
        assert code in (0, 2)
        assert (src.read_bytes(), (d / "cal.json").read_bytes()) == before
        names = sorted(p.name for p in d.iterdir())
        assert names == (["cal.json", "job.gcode", "out.gcode"] if code == 0 else ["cal.json", "job.gcode"])


# -- the heightmap grammar -----------------------------------------------------------------------------------


@st.composite
def rrf_map(draw):
    """(text, values (ny, nx) with NaN for RRF's bare 0, damaged?)."""
    version = draw(st.integers(0, 2))
    nx, ny = draw(st.integers(2, 6)), draw(st.integers(2, 6))
    sx = draw(st.sampled_from([5.0, 10.0, 12.5, 20.0]))
    sy = sx if version == 0 else draw(st.sampled_from([5.0, 10.0, 12.5, 20.0]))
    x0, y0 = draw(st.sampled_from([-50.0, -20.0, 0.0])), draw(st.sampled_from([-50.0, -20.0, 0.0]))
    vals = np.array(draw(st.lists(st.one_of(st.none(), st.integers(-500, 500)), min_size=nx * ny,
                                  max_size=nx * ny)), dtype=object).reshape(ny, nx)
    values = np.array([[np.nan if v is None else v / 1000 for v in row] for row in vals])
    rows = [",".join("      0" if v is None else f"{v / 1000:7.3f}" for v in row) for row in vals]
    label = ("xmin,xmax,ymin,ymax,radius,spacing,xnum,ynum",
             "xmin,xmax,ymin,ymax,radius,xspacing,yspacing,xnum,ynum",
             "axis0,axis1,min0,max0,min1,max1,radius,spacing0,spacing1,num0,num1")[version]
    ext = [f"{x0:.2f}", f"{x0 + (nx - 1) * sx:.2f}", f"{y0:.2f}", f"{y0 + (ny - 1) * sy:.2f}", "-1.00"]
    sp = [f"{sx:.2f}"] if version == 0 else [f"{sx:.2f}", f"{sy:.2f}"]
    params = (["X", "Y"] if version == 2 else []) + ext + sp + [str(nx), str(ny)]
    lines = ["RepRapFirmware height map file v2 generated at 2024-05-01 10:00", label, ",".join(params)] + rows
    damage = draw(st.sampled_from(["none"] * 4 + ["xnum", "huge", "xmax", "row", "extra", "value", "nan", "short",
                                                  "empty", "binary", "header", "truncate"]))
    if damage == "xnum":
        params[-2] = str(nx + draw(st.sampled_from([-1, 1, 7])))
    elif damage == "huge":
        params[-2], params[-1] = draw(st.sampled_from([("1000000", "1000000"), ("100000000", "3"),
                                                       ("1e8", "2"), ("3", "99999999")]))
    elif damage == "xmax":
        params[-5 - len(sp) + 1] = f"{x0 + (nx + 3) * sx:.2f}"
    elif damage == "row":
        lines.pop(draw(st.integers(3, len(lines) - 1)))
    elif damage == "extra":
        lines.append(rows[0])
    elif damage in ("value", "nan"):
        r = draw(st.integers(3, len(lines) - 1))
        toks = lines[r].split(",")
        toks[draw(st.integers(0, len(toks) - 1))] = "abc" if damage == "value" else draw(st.sampled_from(
            ["nan", "inf", "-1e400", "１"]))
        lines[r] = ",".join(toks)
    elif damage == "short":
        r = draw(st.integers(3, len(lines) - 1))
        lines[r] = ",".join(lines[r].split(",")[:-1])
    if damage in ("xnum", "huge", "xmax"):
        lines[2] = ",".join(params)
    text = "\n".join(lines) + "\n"
    if damage == "empty":
        text = ""
    elif damage == "binary":
        text = text[:40] + "\x00\x01" + text[40:]
    elif damage == "header":
        text = "RepRap map\n" + text
    elif damage == "truncate":
        text = text[:draw(st.integers(0, len(text) - 1))]
    return text, values, damage != "none"


@st.composite
def klipper_map(draw):
    nx, ny = draw(st.integers(3, 6)), draw(st.integers(3, 6))
    z = np.array(draw(st.lists(st.integers(-500, 500), min_size=nx * ny, max_size=nx * ny))).reshape(ny, nx) / 1e4
    lo, hi = draw(st.sampled_from([(-50.0, 50.0), (0.0, 200.0), (-120.5, 120.5)]))
    prefix = draw(st.sampled_from(["", "#*# "]))
    body = ["[bed_mesh default]", "version = 1", "points ="] + ["\t" + ", ".join(f"{v:.6f}" for v in row)
                                                                 for row in z]
    body += [f"x_count = {nx}", f"y_count = {ny}", "mesh_x_pps = 2", "mesh_y_pps = 2", "algo = lagrange",
             "tension = 0.2", f"min_x = {lo}", f"max_x = {hi}", f"min_y = {lo}", f"max_y = {hi}"]
    damage = draw(st.sampled_from(["none"] * 4 + ["x_count", "y_count", "huge", "row", "value", "missing",
                                                  "version", "algo", "max"]))
    if damage in ("x_count", "y_count"):
        k = body.index(f"{damage} = {nx if damage == 'x_count' else ny}")
        body[k] = f"{damage} = {draw(st.sampled_from([1, 2, 9, 1000000]))}"
    elif damage == "huge":
        body[body.index(f"x_count = {nx}")] = "x_count = 1000000000000"
    elif damage == "row":
        body.pop(3)
    elif damage == "value":
        body[3] = body[3].replace(body[3].split(",")[0].strip(), draw(st.sampled_from(["abc", "nan", "inf"])), 1)
    elif damage == "missing":
        body.pop(draw(st.integers(4 + ny, len(body) - 1)))
    elif damage == "version":
        body[1] = "version = 2"
    elif damage == "algo":
        body[body.index("algo = lagrange")] = "algo = spline"
    elif damage == "max":
        body[body.index(f"max_x = {hi}")] = f"max_x = {lo}"
    text = "\n".join(prefix + ln for ln in body) + "\n"
    return text, z, damage != "none"


@FUZZ
@given(case=st.one_of(rrf_map(), klipper_map()))
def test_fuzz_heightmaps_read_back_or_are_refused(case):
    text, values, damaged = case
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "map.txt"
        p.write_bytes(text.encode("utf-8"))
        try:
            mesh = read_firmware_mesh(p)
        except FirmwareMapError as exc:
            event("damaged: refused" if damaged else "valid: refused")
            assert damaged, f"a valid map was refused: {exc}"
            assert str(p) in str(exc)
            return
        event("damaged: read" if damaged else "valid: read")
        assert mesh.values.shape == values.shape or damaged
        if not damaged:
            np.testing.assert_array_equal(np.isnan(mesh.values), np.isnan(values))
            np.testing.assert_allclose(np.nan_to_num(mesh.values), np.nan_to_num(values), atol=1e-9)
            assert np.isfinite(mesh.x).all() and np.isfinite(mesh.y).all()
        assert all(math.isfinite(v) for v in mesh.values[np.isfinite(mesh.values)])


@settings(FUZZ, max_examples=60)
@given(case=st.one_of(rrf_map(), klipper_map()))
def test_fuzz_firmware_import_never_touches_its_input(case):
    text, _, _ = case
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        src = d / "heightmap.csv"
        src.write_bytes(text.encode("utf-8"))
        code = main(["firmware", "import", str(src), "-o", str(d / "z.csv")])
        assert code in (0, 2)
        assert src.read_bytes() == text.encode("utf-8")
        names = sorted(p.name for p in d.iterdir())
        assert names == (["heightmap.csv", "z.csv", "z.csv.json"] if code == 0 else ["heightmap.csv"])
