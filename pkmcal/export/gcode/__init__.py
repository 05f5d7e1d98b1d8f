"""Compensated G-code: rewrite a job so the tool follows the straight lines it asks for.

A G-code job names *physical* targets. The controller moves in straight lines
between the commands it is given, so each move p0 -> p1 is rewritten through a
compensation C = ``compensation.command_from_physical`` (eq. 11 of the paper):
the ideal command path is the curve C(p(t)), and the move is split into the
fewest pieces whose chords stay within ``tolerance`` [mm] of that curve. The
physical path of the rewritten job is then the requested straight line to
within the tolerance (the compensation error aside).

Why rewriting and not a firmware mesh: firmware bed meshes (Marlin's UBL/
bilinear, Klipper's bed_mesh) hold one z offset per x-y point; they cannot move
the tool sideways, and the x-y errors of a linear delta (about 0.65 mm mean,
2.7 mm max on the paper's machine) are as large as its z errors.

Conventions of the rewriter (each one is a decision; the README lists them):

- **Streaming, chunked.** Lines are parsed one by one (Python), the moves of a
  chunk (``chunk_lines``, default 50 000) are compensated and split together
  (numpy), then the chunk is written.
- **Non-move lines are byte-identical**, including unknown commands (M104,
  T0, ...), comments, blank lines and the line terminators.
- **Moves keep their mode.** Absolute (G90) moves are written as absolute
  compensated coordinates. Relative (G91) moves are written as relative deltas
  between the *rounded* compensated points, so rounding never accumulates.
  G90/G91/M82/M83/G92 lines pass through unchanged, so the output has the same
  modal state as the input at every line. Extruder modes follow Marlin: M82/M83
  set E only, G90/G91 set every axis including E.
- **G92 is tracked exactly.** The compensation is a function of machine
  coordinates (those of the calibration, i.e. after homing, without offsets).
  G92 on a known axis shifts the job's coordinates (the offset is tracked, as
  is the controller's own, which differs by the correction at that point).
  G92 on an axis whose position is unknown *declares* the position: the job's
  coordinates are then taken as machine coordinates. G92.1 clears the offsets.
  A bare ``G92`` (no axes) sets nothing on Marlin 2.x but all axes to zero on
  other firmwares, so it is refused by default (``bare_g92``).
- **Unknown position.** At the start and after G28/G29/G30/... (homing, probing)
  the position is unknown, unless ``home_position`` says where G28 leaves the
  tool. A move whose target is not fully known (x, y and z) is passed through
  *unchanged*, with a trailing ``; pkmcal: not compensated ...`` comment, and
  counted in the report: it moves exactly as it did before calibration. The
  first move with a fully known target is written as one segment to its
  compensated target (its start is not at a compensated point); from then on
  moves are split.
- **Splitting.** Each piece is checked at its quarter and mid points against
  the ideal command curve (distance to the chord); a failing piece is cut into
  m ~ sqrt(deviation / tolerance) equal pieces (the deviation of a chord falls
  with the square of its length) and checked again. Short moves stay one
  segment. Pieces of a G0 stay G0. F stays on the first piece (it is modal);
  other words (e.g. a laser's S) are repeated on every piece. E is split in
  proportion to the physical length (relative E: integer arithmetic in the
  last decimal so the pieces add up exactly to the original; absolute E: the
  last piece carries the original value).
- **Line numbers and checksums.** If the job carries ``N`` line numbers, every
  line that a split adds is numbered too and the following numbers are shifted;
  checksums (``*nn``) are recomputed on every line whose text changed (the
  rest are byte-identical). M110 resets the shift.
- **Arcs** (G2/G3, centre I/J or radius R, plane G17 only) are turned into
  compensated G1 segments within the tolerance (``arcs="segment"``) or refused.
- **Refused with the file name and line number:** G20 (inches), G18/G19 arcs,
  G93 inverse-time feed, work coordinate systems (G53, G55-G59, G10 L...),
  G5/G6, cutter/tool-length compensation (G41/G42/G43), M206/M428 home
  offsets, targets outside the calibrated region (unless ``extrapolate``),
  binary files, malformed numbers, an already compensated file.
- **Output precision:** coordinates with ``decimals`` (default 4: 0.1 um).

A header comment names the map (file name and sha256) and the tolerance.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pkmcal.common.atomic import atomic_open

__all__ = ["GcodeError", "GcodeState", "Move", "CompensateReport", "compensate_lines", "compensate_file",
           "iter_moves", "run_gcode", "DEFAULT_TOLERANCE", "HEADER_TAG"]

DEFAULT_TOLERANCE = 0.005
"""Default chord tolerance [mm]."""

HEADER_TAG = "; pkmcal compensate:"
"""First characters of the header comment of a compensated file."""

_TWO_PI = 2.0 * math.pi
_NAN = math.nan
_BARE_G92 = ("refuse", "zero", "ignore")
_ARCS = ("segment", "refuse")

# Kinds of parsed lines.
_PASS, _MOVE, _SETPOS, _LOSE = 0, 1, 2, 3

_TOKEN = re.compile(r"([A-Za-z])[ \t]*([^A-Za-z \t]*)|(\S)")
_LINE_NO = re.compile(r"[ \t]*[Nn][ \t]*(\d+)[ \t]*")
_COMMENT = re.compile(r"\([^)]*\)|;.*|\(.*")

# G-codes after which the tool is somewhere the job does not say.
_LOSE_POSITION = {28.0, 29.0, 30.0, 12.0, 27.0, 33.0, 34.0, 80.0, 38.2, 38.3, 38.4, 38.5}
# G-codes that only set a mode: axis words next to them are a modal motion.
_MODAL_SETTINGS = {17.0, 21.0, 40.0, 49.0, 54.0, 61.0, 61.1, 64.0, 90.0, 91.0, 91.1, 94.0}
_REFUSED_G = {
    20.0: "inch units (G20) are not supported: convert the job to mm (G21) in the CAM program or slicer",
    18.0: "arcs in the XZ plane (G18) are not supported (only G17, the XY plane): convert the arcs to G1 "
          "lines in the CAM program",
    19.0: "arcs in the YZ plane (G19) are not supported (only G17, the XY plane): convert the arcs to G1 "
          "lines in the CAM program",
    93.0: "inverse-time feed (G93) is not supported: a split move would change its duration; use G94 "
          "(feed per minute)",
    53.0: "machine-coordinate moves (G53) are not supported: the compensation needs the job in one "
          "coordinate system; use plain G0/G1",
    90.1: "absolute arc centres (G90.1) are not supported: use the default incremental I/J (G91.1)",
    5.0: "splines (G5) are not supported: export the job with lines (G1) or arcs (G2/G3)",
    5.1: "splines (G5.1) are not supported: export the job with lines (G1) or arcs (G2/G3)",
    6.0: "direct stepping (G6) bypasses the motion commands and cannot be compensated; remove it",
    41.0: "cutter radius compensation (G41) is not supported: let the CAM program offset the tool path",
    42.0: "cutter radius compensation (G42) is not supported: let the CAM program offset the tool path",
    43.0: "tool length offsets (G43) are not supported: the z of the job must be the machine's z",
    92.2: "G92.2 (suspend G92 offsets) is not supported: use G92 or G92.1",
    92.3: "G92.3 (restore G92 offsets) is not supported: use G92 or G92.1",
}
for _g in (55.0, 56.0, 57.0, 58.0, 59.0, 59.1, 59.2, 59.3):
    _REFUSED_G[_g] = (f"work coordinate system G{_g:g} is not supported: the compensation is a function of "
                      "the machine coordinates used in the calibration (G54 with zero offset); use G54")
_REFUSED_M = {
    206.0: "home offsets (M206) shift the coordinates in a way pkmcal cannot follow: remove M206 from the "
           "job and set the offsets in the firmware, as during the calibration",
    428.0: "M428 (home offsets here) shifts the coordinates in a way pkmcal cannot follow: remove it from the job",
}


class GcodeError(ValueError):
    """A G-code file cannot be compensated or run.

    Attributes
    ----------
    path : str
        The file (or ``"<lines>"``).
    line : int or None
        1-based line number.
    offset : int or None
        Byte offset in the file (binary content), if known.
    """

    def __init__(self, path, line: int | None, message: str, *, offset: int | None = None):
        where = f"{path}" if line is None else f"{path}, line {line}"
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.line = line
        self.offset = offset


class Move(NamedTuple):
    """One straight piece of a program's physical path.

    Attributes
    ----------
    line : int
        1-based line number of the command.
    start, end : (3,) ndarray
        Machine coordinates [mm]; NaN where the position is not known.
    feed : float or None
        Modal feedrate F [mm/min] in force for the move.
    extrude : float
        Extruder motion during the move [mm of filament] (0 if none).
    rapid : bool
        True for G0.
    """

    line: int
    start: np.ndarray
    end: np.ndarray
    feed: float | None
    extrude: float
    rapid: bool


@dataclass
class CompensateReport:
    """What :func:`compensate_lines` / :func:`compensate_file` did.

    Attributes
    ----------
    source, output : str
        Input and output names.
    map : str
        Description of the compensation (file name and sha256).
    tolerance : float
        Chord tolerance [mm].
    lines : int
        Input lines.
    moves : int
        Lines that move x, y or z (G0/G1/G2/G3).
    compensated : int
        Moves written through the compensation.
    uncompensated : int
        Moves passed through unchanged because their target was not fully known.
    first_uncompensated_line : int or None
    split : int
        Moves written as more than one segment.
    segments : int
        Move lines written for the compensated moves.
    arcs : int
        G2/G3 arcs converted to segments.
    max_deviation : float
        Largest chord deviation found at the check points of the written
        segments, in command space [mm] (an estimate of the true maximum).
    """

    source: str = "<lines>"
    output: str | None = None
    map: str = ""
    tolerance: float = DEFAULT_TOLERANCE
    lines: int = 0
    moves: int = 0
    compensated: int = 0
    uncompensated: int = 0
    first_uncompensated_line: int | None = None
    split: int = 0
    segments: int = 0
    arcs: int = 0
    max_deviation: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        """One line for a terminal."""
        s = (f"{self.output or '<output>'}: {self.lines} lines, {self.compensated} of {self.moves} moves "
             f"compensated ({self.split} split, {self.segments} segments written"
             + (f", {self.arcs} arcs segmented" if self.arcs else "")
             + f"), max chord deviation {self.max_deviation:.4f} mm (tolerance {self.tolerance:g} mm)")
        if self.uncompensated:
            s += (f"; {self.uncompensated} move(s) passed through uncompensated, position unknown "
                  f"(first at line {self.first_uncompensated_line})")
        return s


# ---------------------------------------------------------------------------
# Lexing


def _split_terminator(text: str) -> tuple[str, str]:
    if text.endswith("\n"):
        if text.endswith("\r\n"):
            return text[:-2], "\r\n"
        return text[:-1], "\n"
    if text.endswith("\r"):
        return text[:-1], "\r"
    return text, ""


def _split_comments(body: str) -> tuple[str, str, bool]:
    """(code, comments, unclosed paren) of a line body."""
    if "(" not in body:
        i = body.find(";")
        if i < 0:
            return body, "", False
        return body[:i], body[i:], False
    code, comments, pos, unclosed = [], [], 0, False
    for m in _COMMENT.finditer(body):
        code.append(body[pos:m.start()])
        c = m.group(0)
        if c.startswith("(") and not c.endswith(")"):
            unclosed = True
        comments.append(c)
        pos = m.end()
    code.append(body[pos:])
    return " ".join(code), " ".join(comments), unclosed


def _checksum(text: str) -> int:
    cs = 0
    for b in text.encode("utf-8"):
        cs ^= b
    return cs


def _decimals(tok: str) -> int:
    i = tok.find(".")
    return 0 if i < 0 else len(tok) - i - 1


class _Line:
    """An interpreted (non pass-through) line: its text and what numbering needs."""

    __slots__ = ("no", "text", "term", "code", "comment", "n", "cs")

    def __init__(self, no, text, term, code, comment, n, cs):
        self.no, self.text, self.term, self.code, self.comment, self.n, self.cs = no, text, term, code, comment, n, cs

    def numbered(self, body: str, n: int, comment: str | None = None) -> str:
        """``body`` as line number ``n`` (checksum if the original had one), with a comment."""
        line = f"N{n} {body}"
        if self.cs:
            line += f"*{_checksum(line)}"
        c = self.comment if comment is None else comment
        return line + (" " + c if c else "") + self.term


class _MoveRec:
    """A parsed motion line (G0/G1/G2/G3)."""

    __slots__ = ("line", "rapid", "arc", "start", "end", "given", "vals", "rel", "e_tok", "e_start", "e_end",
                 "e_rel", "f_tok", "extras", "prefix", "feed", "arcp", "known")

    def __init__(self):
        self.arc = 0
        self.arcp = None


# ---------------------------------------------------------------------------
# The modal state


class GcodeState:
    """Modal state of a G-code interpreter (Marlin semantics, millimetres only).

    Parameters
    ----------
    source : str
        File name used in error messages.
    home_position : (3,) floats or None
        Where G28 leaves the tool, in machine coordinates [mm] (e.g. ``(0, 0,
        z_max)`` on a delta). None: unknown after G28.
    bare_g92 : {"refuse", "zero", "ignore"}
        What a ``G92`` without axes means: refused (default, because firmwares
        disagree), all axes to zero (RepRap wiki), or nothing (Marlin 2.x).
    arcs : {"segment", "refuse"}
        Whether G2/G3 are accepted.

    Attributes
    ----------
    position : list of 3 floats
        Current position in the job's coordinates [mm], NaN where unknown.
    offset : list of 3 floats
        Machine minus job coordinates (the G92 shift) [mm].
    e : float
        Extruder position [mm] (0 at the start, as after a firmware reset).
    feed : float or None
        Modal feedrate [mm/min].
    relative : bool
        G91 in force.
    e_mode : None, "abs" or "rel"
        M82/M83 override of the extruder mode, cleared by G90/G91.
    motion : int or None
        Modal motion (0, 1, 2, 3) for lines that give only axis words.
    """

    def __init__(self, *, source: str = "<lines>", home_position=None, bare_g92: str = "refuse",
                 arcs: str = "segment"):
        if bare_g92 not in _BARE_G92:
            raise ValueError(f"bare_g92 must be one of {', '.join(_BARE_G92)}, got {bare_g92!r}")
        if arcs not in _ARCS:
            raise ValueError(f"arcs must be 'segment' or 'refuse', got {arcs!r}")
        if home_position is not None:
            h = np.asarray(home_position, dtype=float)
            if h.shape != (3,) or not np.isfinite(h).all():
                raise ValueError(f"home_position must be three finite numbers (x, y, z) [mm], got {home_position!r}")
            home_position = [float(v) for v in h]
        self.source = str(source)
        self.home_position = home_position
        self.bare_g92 = bare_g92
        self.arcs = arcs
        self.position = [_NAN, _NAN, _NAN]
        self.offset = [0.0, 0.0, 0.0]
        self.e = 0.0
        self.feed: float | None = None
        self.relative = False
        self.e_mode: str | None = None
        self.motion: int | None = None

    # -- helpers -------------------------------------------------------------

    def error(self, line: int, message: str) -> GcodeError:
        return GcodeError(self.source, line, message)

    @property
    def e_relative(self) -> bool:
        return self.e_mode == "rel" or (self.e_mode is None and self.relative)

    def machine_position(self) -> list[float]:
        """Current position in machine coordinates [mm] (NaN where unknown)."""
        p, o = self.position, self.offset
        return [p[0] + o[0], p[1] + o[1], p[2] + o[2]]

    def set_machine_position(self, xyz) -> None:
        """Declare the current position (machine coordinates [mm]); clears the G92 offsets."""
        self.position = [float(v) for v in xyz]
        self.offset = [0.0, 0.0, 0.0]

    def _num(self, line: int, letter: str, v: str) -> float:
        if not v:
            raise self.error(line, f"word {letter} has no number; write e.g. {letter}10.5")
        try:
            if "_" in v:
                raise ValueError
            return float(v)
        except ValueError:
            raise self.error(line, f"malformed number {letter}{v!r}: expected a decimal number such as "
                                   f"{letter}12.5 (fix the line in the job)") from None

    # -- parsing ---------------------------------------------------------------

    def parse(self, no: int, text: str):
        """Interpret one line and update the state.

        Returns
        -------
        parsed : tuple
            ``(kind, line, extra)``: kind 0 pass-through (line None or a
            :class:`_Line` if numbered; extra = command such as ``"M3"`` and its
            word text), 1 move (extra = :class:`_MoveRec`), 2 set position
            (extra = per-axis values or ``"reset"``), 3 position lost (extra =
            True when offsets are cleared, i.e. homing).
        """
        body, term = _split_terminator(text)
        if no == 1 and body.startswith("\ufeff"):
            body = body[1:]
        if "\x00" in body:
            raise GcodeError(self.source, no, f"NUL character at column {body.index(chr(0)) + 1}: this is not "
                                              "a text G-code file (convert binary G-code to text first)")
        code, comment, unclosed = _split_comments(body)
        n = None
        cs = False
        star = code.find("*")
        if star >= 0:
            cs = True
            code = code[:star]
        if code[:1] in "Nn " or code[:1] == "\t":
            m = _LINE_NO.match(code)
            if m:
                n = int(m.group(1))
                code = code[m.end():]
        code = code.strip()
        if not code:
            return (_PASS, None if n is None else _Line(no, text, term, code, comment, n, cs), None)
        c0 = code[0].upper()
        if c0 == "G":
            pass
        elif c0 == "M":
            m = _TOKEN.match(code)
            try:
                mv = float(m.group(2))
            except (ValueError, TypeError):
                return (_PASS, None if n is None else _Line(no, text, term, code, comment, n, cs), None)
            if mv in _REFUSED_M:
                raise self.error(no, _REFUSED_M[mv])
            if mv == 82.0:
                self.e_mode = "abs"
            elif mv == 83.0:
                self.e_mode = "rel"
            rec = None if n is None else _Line(no, text, term, code, comment, n, cs)
            return (_PASS, rec, (f"M{mv:g}", code[m.end():]))
        elif c0 in "XYZIJRF":
            pass
        else:
            return (_PASS, None if n is None else _Line(no, text, term, code, comment, n, cs), None)
        if unclosed:
            raise self.error(no, "unclosed '(' comment: close it with ')' or use ';'")
        return self._parse_words(no, text, term, code, comment, n, cs)

    def _parse_words(self, no, text, term, code, comment, n, cs):
        motion = None
        gcodes = []
        prefix = []
        xyz = [None, None, None]
        e_tok = f_tok = None
        arcw = {}
        extras = []
        for letter, v, stray in _TOKEN.findall(code):
            if stray:
                raise self.error(no, f"unexpected character {stray!r} in {code!r}; remove it")
            L = letter.upper()
            if L == "G":
                g = self._num(no, L, v)
                if g in (0.0, 1.0, 2.0, 3.0):
                    if motion is not None:
                        raise self.error(no, "two motion commands on one line; put each on its own line")
                    motion = int(g)
                else:
                    gcodes.append(g)
                    prefix.append(L + v)
            elif L == "X" or L == "Y" or L == "Z":
                k = "XYZ".index(L)
                if xyz[k] is not None:
                    raise self.error(no, f"axis {L} given twice; keep one")
                xyz[k] = self._num(no, L, v)
            elif L == "E":
                self._num(no, L, v)
                e_tok = v
            elif L == "F":
                self._num(no, L, v)
                f_tok = v
            elif L in "IJRPK":
                arcw[L] = (v, self._num(no, L, v) if v else None)
            elif L in "ABCUVW":
                raise self.error(no, f"axis {L}: this is a 3-axis machine (X, Y, Z, E); remove the {L} word")
            elif L == "N":
                raise self.error(no, "a line number N must come first on the line")
            elif L in "MT":
                prefix.append(L + v)
            else:
                extras.append(L + v)
        # Modal words first, as an interpreter executes them before the motion.
        lose = None
        setpos = None
        for g in gcodes:
            if g in _REFUSED_G:
                raise self.error(no, _REFUSED_G[g])
            if g == 90.0:
                self.relative, self.e_mode = False, None
            elif g == 91.0:
                self.relative, self.e_mode = True, None
            elif g == 10.0 and "L" in [p[:1].upper() for p in extras]:
                raise self.error(no, "G10 L... sets work coordinate offsets, which the compensation cannot "
                                     "follow; remove it (the job must use the calibration's coordinates)")
            elif g in _LOSE_POSITION:
                lose = g
            elif g == 92.0 or g == 92.1:
                setpos = g
        if f_tok is not None:
            self.feed = self._num(no, "F", f_tok)
        if (motion is None and all(g in _MODAL_SETTINGS for g in gcodes)
                and (xyz != [None, None, None] or (self.motion in (2, 3) and ("I" in arcw or "J" in arcw
                                                                              or "R" in arcw)))):
            # Modal motion (grbl, LinuxCNC, Marlin's GCODE_MOTION_MODES): axis
            # words alone repeat the last G0/G1/G2/G3; a G-code that takes
            # words of its own (G4 P, G10 L, ...) is not a motion.
            if self.motion is None:
                raise self.error(no, "axis words without a motion command (no G0/G1/G2/G3 so far); "
                                     "add G1 in front")
            motion = self.motion
        if lose is not None or setpos is not None:
            if motion is not None:
                raise self.error(no, f"G{(lose if lose is not None else setpos):g} and a move on one line; "
                                     "put them on separate lines")
            rec = _Line(no, text, term, code, comment, n, cs)
            if lose is not None:
                return self._lose(rec, lose == 28.0)
            return self._setpos(rec, setpos, xyz, e_tok)
        if motion is None:
            return (_PASS, None if n is None else _Line(no, text, term, code, comment, n, cs),
                    (f"G{gcodes[0]:g}" if gcodes else "", code))
        self.motion = motion
        return self._move(no, _Line(no, text, term, code, comment, n, cs), motion, xyz, e_tok, f_tok, arcw,
                          extras, prefix)

    def _lose(self, rec, home):
        if home:
            self.offset = [0.0, 0.0, 0.0]
            self.position = list(self.home_position) if self.home_position else [_NAN, _NAN, _NAN]
        else:
            self.position = [_NAN, _NAN, _NAN]
        return (_LOSE, rec, home)

    def _setpos(self, rec, g, xyz, e_tok):
        if g == 92.1:
            self.position = self.machine_position()
            self.offset = [0.0, 0.0, 0.0]
            return (_SETPOS, rec, "reset")
        if xyz == [None, None, None] and e_tok is None:
            if self.bare_g92 == "refuse":
                raise self.error(rec.no, "G92 without axes: Marlin 2.x ignores it, other firmwares set every "
                                         "axis to 0; write the axes you mean (e.g. G92 X0 Y0 Z0 E0), or choose "
                                         "bare_g92='zero' or 'ignore' (--bare-g92)")
            if self.bare_g92 == "ignore":
                return (_PASS, rec if rec.n is not None else None, ("G92", ""))
            xyz, e_tok = [0.0, 0.0, 0.0], "0"
        for k in range(3):
            v = xyz[k]
            if v is None:
                continue
            p = self.position[k]
            if not math.isnan(p):             # known: G92 shifts the coordinates
                self.offset[k] = p + self.offset[k] - v
            self.position[k] = v              # unknown: G92 declares the position
        if e_tok is not None:
            self.e = float(e_tok)
        return (_SETPOS, rec, xyz)

    def _move(self, no, rec, motion, xyz, e_tok, f_tok, arcw, extras, prefix):
        mv = _MoveRec()
        mv.line = no
        mv.rapid = motion == 0
        mv.rel = self.relative
        mv.vals = xyz
        mv.extras = " ".join(extras)
        mv.prefix = " ".join(prefix)
        mv.f_tok = f_tok
        mv.feed = self.feed
        pos, off = self.position, self.offset
        x, y, z = xyz
        given = (x is not None) | (y is not None) << 1 | (z is not None) << 2
        if self.relative:
            new = [pos[0] if x is None else pos[0] + x, pos[1] if y is None else pos[1] + y,
                   pos[2] if z is None else pos[2] + z]
        else:
            new = [pos[0] if x is None else x, pos[1] if y is None else y, pos[2] if z is None else z]
        mv.given = given
        mv.start = [pos[0] + off[0], pos[1] + off[1], pos[2] + off[2]]
        mv.end = [new[0] + off[0], new[1] + off[1], new[2] + off[2]]
        self.position = new
        mv.e_tok = e_tok
        mv.e_start = self.e
        mv.e_rel = self.e_relative
        if e_tok is not None:
            v = float(e_tok)
            self.e = self.e + v if mv.e_rel else v
        mv.e_end = self.e
        if motion >= 2:
            if self.arcs == "refuse":
                raise self.error(no, f"arc (G{motion}) refused (arcs='refuse'): convert the arcs to G1 lines in "
                                     "the CAM program or slicer (e.g. turn off arc fitting), or let pkmcal "
                                     "segment them (--arcs segment)")
            mv.arc = motion
            if "K" in arcw:
                raise self.error(no, "K (z offset of the arc centre) belongs to the G18/G19 planes; "
                                     "only G17 (XY) arcs are supported")
            if "P" in arcw:
                raise self.error(no, "P (number of turns) on an arc is read differently by firmwares; write "
                                     "the full turns as separate arcs")
            if given & 3 == 0 and "I" not in arcw and "J" not in arcw:
                raise self.error(no, f"G{motion} without end point or centre; give X/Y and I/J or R")
            start = mv.start
            mv.known = not (any(math.isnan(v) for v in mv.end) or math.isnan(start[0]) or math.isnan(start[1]))
            if mv.known:
                mv.arcp = self._arc(no, motion, start, mv.end, arcw)
        else:
            mv.known = not (math.isnan(mv.end[0]) or math.isnan(mv.end[1]) or math.isnan(mv.end[2]))
        return (_MOVE, rec, mv)

    def _arc(self, no, motion, start, end, arcw):
        """(cx, cy, r0, r1, th0, dth) of an XY arc in machine coordinates."""
        x0, y0, x1, y1 = start[0], start[1], end[0], end[1]
        if "R" in arcw:
            if "I" in arcw or "J" in arcw:
                raise self.error(no, "arc with both R and I/J; give one of them")
            R = arcw["R"][1]
            if R is None:
                raise self.error(no, "word R has no number; write e.g. R10")
            dx, dy = x1 - x0, y1 - y0
            d = math.hypot(dx, dy)
            if d < 1e-9:
                raise self.error(no, "an R-form arc cannot be a full circle (start = end); use I/J")
            hh = R * R - d * d / 4.0
            if hh < 0:
                if d / 2.0 - abs(R) > max(0.005, 1e-3 * abs(R)):
                    raise self.error(no, f"arc radius R{R:g} is smaller than half the distance to the end point "
                                         f"({d / 2:.4f} mm); fix R or the end point")
                hh = 0.0
            h = math.sqrt(hh) / d
            # G2 with R > 0 (under 180 degrees): centre to the right of start -> end.
            sgn = 1.0 if (motion == 2) == (R > 0) else -1.0
            cx = x0 + dx / 2.0 + sgn * h * dy
            cy = y0 + dy / 2.0 - sgn * h * dx
        else:
            i = arcw.get("I", (None, 0.0))[1]
            j = arcw.get("J", (None, 0.0))[1]
            if i is None or j is None:
                raise self.error(no, "word I or J has no number; write e.g. I10 J0")
            cx, cy = x0 + i, y0 + j
        r0 = math.hypot(x0 - cx, y0 - cy)
        r1 = math.hypot(x1 - cx, y1 - cy)
        if r0 < 1e-9:
            raise self.error(no, "arc of zero radius (centre on the start point); fix I/J")
        dr = abs(r1 - r0)
        if dr > 0.5 or (dr > 0.005 and dr > 1e-3 * r0):
            raise self.error(no, f"arc end point is not on the circle: radius {r0:.4f} mm at the start, "
                                 f"{r1:.4f} mm at the end; fix the end point or I/J")
        ax0, ay0, ax1, ay1 = x0 - cx, y0 - cy, x1 - cx, y1 - cy
        dth = math.atan2(ax0 * ay1 - ay0 * ax1, ax0 * ax1 + ay0 * ay1)
        if motion == 2:
            if dth >= -5e-7:
                dth -= _TWO_PI
        elif dth <= 5e-7:
            dth += _TWO_PI
        return (cx, cy, r0, r1, math.atan2(ay0, ax0), dth)


# ---------------------------------------------------------------------------
# Paths and their compensation


class _Paths:
    """Vectorised physical paths p(t), t in [0, 1], of a batch of moves."""

    def __init__(self, start: np.ndarray, end: np.ndarray, arcp: np.ndarray | None, is_arc: np.ndarray):
        self.a = start
        self.d = end - start
        self.is_arc = is_arc
        self.arcp = arcp                      # (n, 6): cx, cy, r0, r1, th0, dth (rows of lines unused)
        self.any_arc = bool(is_arc.any())

    def __call__(self, idx: np.ndarray, t: np.ndarray) -> np.ndarray:
        p = self.a[idx] + t[:, None] * self.d[idx]
        if self.any_arc:
            sel = self.is_arc[idx]
            if sel.any():
                q = self.arcp[idx[sel]]
                ts = t[sel]
                th = q[:, 4] + ts * q[:, 5]
                r = q[:, 2] + ts * (q[:, 3] - q[:, 2])
                p[sel, 0] = q[:, 0] + r * np.cos(th)
                p[sel, 1] = q[:, 1] + r * np.sin(th)
        return p


def _chord_deviation(Ca: np.ndarray, Cb: np.ndarray, Ct: np.ndarray) -> np.ndarray:
    """Largest distance of points Ct (n, m, 3) from the chords Ca -> Cb (n, 3) [mm]."""
    u = Cb - Ca
    L = np.sqrt(np.einsum("ij,ij->i", u, u))
    w = Ct - Ca[:, None, :]
    safe = L > 1e-12
    un = np.where(safe[:, None], u / np.where(safe, L, 1.0)[:, None], 0.0)
    along = np.einsum("imj,ij->im", w, un)
    perp = w - along[:, :, None] * un[:, None, :]
    return np.sqrt(np.einsum("imj,imj->im", perp, perp)).max(axis=1)


_QUARTERS = np.array([0.25, 0.5, 0.75])


def _refine(paths: _Paths, C0: np.ndarray, C1: np.ndarray, init: np.ndarray, command, tol: float,
            max_segments: int, lines: np.ndarray, source: str):
    """Split each path until every chord is within ``tol`` of the compensated curve.

    Parameters
    ----------
    paths : _Paths
        n physical paths.
    C0, C1 : (n, 3) ndarray
        Compensated start and end points [mm].
    init : (n,) ndarray of int
        Initial number of equal pieces (1 for lines, more for arcs).
    command : callable
        (M, 3) physical points -> (M, 3) commands.

    Returns
    -------
    move, t, C, dev : ndarray
        Accepted pieces sorted by move and parameter: move index (K,), end
        parameter (K,), compensated end point (K, 3), deviation estimate (K,).
    """
    n = len(C0)
    pm, ta, tb, Ca, Cb = _subdivide(paths, np.arange(n), np.zeros(n), np.ones(n), C0, C1, init, command)
    count = np.bincount(pm, minlength=n)
    acc = []
    while pm.size:
        t = ta[:, None] + (tb - ta)[:, None] * _QUARTERS
        Ct = command(paths(np.repeat(pm, 3), t.ravel())).reshape(-1, 3, 3)
        finite = np.isfinite(Ct).all(axis=(1, 2)) & np.isfinite(Cb).all(axis=1)
        if not finite.all():
            raise GcodeError(source, int(lines[pm[np.flatnonzero(~finite)[0]]]),
                             "the compensation gives no finite command along this move: its maps do not "
                             "cover the path; keep the job inside the region")
        dev = _chord_deviation(Ca, Cb, Ct)
        ok = dev <= tol
        acc.append((pm[ok], tb[ok], Cb[ok], dev[ok]))
        bad = ~ok
        if not bad.any():
            break
        m = np.clip(np.ceil(np.sqrt(dev[bad] / tol) * 1.15), 2, 64).astype(np.int64)
        np.add.at(count, pm[bad], m - 1)
        worst = int(np.argmax(count))
        if count[worst] > max_segments:
            raise GcodeError(source, int(lines[worst]),
                             f"the compensation bends this move so much that it needs more than {max_segments} "
                             f"segments for a chord deviation of {tol:.3g} mm; check the map (is the move far outside "
                             "the calibrated region?) or use a larger tolerance")
        pm, ta, tb, Ca, Cb = _subdivide(paths, pm[bad], ta[bad], tb[bad], Ca[bad], Cb[bad], m, command)
    move = np.concatenate([a[0] for a in acc])
    tt = np.concatenate([a[1] for a in acc])
    order = np.lexsort((tt, move))
    return (move[order], tt[order], np.concatenate([a[2] for a in acc])[order],
            np.concatenate([a[3] for a in acc])[order])


def _subdivide(paths, pm, ta, tb, Ca, Cb, m, command):
    """Cut pieces into m[i] equal parts; returns the new pieces with compensated ends."""
    if (m == 1).all():
        return pm, ta, tb, Ca, Cb
    rep = np.repeat(np.arange(len(pm)), m)
    first = np.repeat(np.cumsum(m) - m, m)
    j = np.arange(rep.size) - first
    mm = m[rep]
    span = (tb - ta)[rep]
    nta = ta[rep] + span * (j / mm)
    ntb = np.where(j + 1 == mm, tb[rep], ta[rep] + span * ((j + 1) / mm))
    inner = j + 1 < mm
    nCb = Cb[rep].copy()
    if inner.any():
        nCb[inner] = command(paths(pm[rep[inner]], ntb[inner]))
    nCa = np.empty_like(nCb)
    start = j == 0
    nCa[start] = Ca[rep[start]]
    nCa[~start] = nCb[np.flatnonzero(~start) - 1]
    return pm[rep], nta, ntb, nCa, nCb


def _arc_pieces(arcp: np.ndarray, tol: float) -> np.ndarray:
    """Initial piece counts of arcs: chord sagitta within tol, at most 45 degrees each."""
    r = np.maximum(arcp[:, 2], arcp[:, 3])
    step = np.minimum(np.sqrt(8.0 * tol / np.maximum(r, 1e-9)), math.pi / 4)
    return np.maximum(np.ceil(np.abs(arcp[:, 5]) / step), 1).astype(np.int64)


def _arc_max_radius(cx, cy, r, th0, dth, qx, qy) -> float:
    """Largest distance from (qx, qy) of an arc of radius <= r [mm]."""
    dc = math.hypot(cx - qx, cy - qy)
    if abs(dth) >= _TWO_PI or dc < 1e-12:
        return dc + r
    phi = math.atan2(cy - qy, cx - qx)      # direction of the farthest point of the circle
    s = (phi - th0) % _TWO_PI if dth > 0 else (th0 - phi) % _TWO_PI
    if s <= abs(dth):
        return dc + r
    return -1.0                               # the end points decide


# ---------------------------------------------------------------------------
# The compensator


def _describe_compensation(compensation) -> str:
    to_dict = getattr(compensation, "to_dict", None)
    if callable(to_dict):
        try:
            import json

            text = json.dumps(to_dict(), sort_keys=True, allow_nan=False)
            return f"<in memory> (sha256 of its JSON {hashlib.sha256(text.encode()).hexdigest()})"
        except (TypeError, ValueError):
            pass
    return f"<{type(compensation).__name__} object>"


class _Compensator:
    def __init__(self, compensation, *, tolerance, extrapolate, arcs, home_position, bare_g92, source, header,
                 map_label, chunk_lines, decimals, max_segments, report):
        if not callable(getattr(compensation, "command_from_physical", None)):
            raise TypeError("compensation must have a command_from_physical(targets, extrapolate=...) method "
                            f"(e.g. a pkmcal.compensation.Compensation), got {type(compensation).__name__}")
        if isinstance(decimals, bool) or int(decimals) != decimals or not 2 <= decimals <= 8:
            raise ValueError(f"decimals must be a whole number from 2 to 8, got {decimals!r}")
        try:
            tol = float(tolerance)
        except (TypeError, ValueError):
            raise ValueError(f"tolerance must be a number [mm], got {tolerance!r}") from None
        resolution = 10.0 ** -int(decimals)
        if not (math.isfinite(tol) and tol >= 2 * resolution):
            raise ValueError(f"tolerance must be a finite number >= {2 * resolution:g} mm (twice the output "
                             f"resolution with {decimals} decimals), got {tolerance!r}")
        if int(chunk_lines) < 1 or int(max_segments) < 1:
            raise ValueError("chunk_lines and max_segments must be >= 1")
        self.comp = compensation
        self.tol = tol
        self.extrapolate = bool(extrapolate)
        self.region = getattr(compensation, "region", None)
        self.state = GcodeState(source=source, home_position=home_position, bare_g92=bare_g92, arcs=arcs)
        self.source = str(source)
        self.header = header
        self.map_label = map_label if map_label is not None else _describe_compensation(compensation)
        self.arcs = arcs
        self.chunk_lines = int(chunk_lines)
        self.dec = int(decimals)
        self.scale = 10.0 ** self.dec
        self.max_segments = int(max_segments)
        # The chords are checked against a tighter target than the tolerance:
        # the written coordinates are rounded (up to sqrt(3)/2 units of the
        # last decimal), and the physical path is the command path through
        # the machine, whose Jacobian differs from the identity by the
        # gradient of the deviation maps (a few percent).
        self.target = (tol - 0.5 * math.sqrt(3.0) * resolution) * 0.95
        self.rep = report if report is not None else CompensateReport()
        self.rep.source, self.rep.map, self.rep.tolerance = self.source, self.map_label, tol
        self.start_ok = False                 # the controller is at the compensated current position
        self.prevC = None                     # that compensated position (3,) [mm]
        # Controller side, in units of 10^-decimals mm: its commanded machine
        # position (None if unknown) and its G92 offset.
        self.km = [None, None, None]
        self.oc = [0, 0, 0]
        self.shift = 0                        # added line numbers

    # -- commands -------------------------------------------------------------

    def _command(self, pts: np.ndarray) -> np.ndarray:
        if self.region is not None:
            return np.asarray(self.comp.command_from_physical(pts, extrapolate=True), dtype=float)
        try:
            return np.asarray(self.comp.command_from_physical(pts, extrapolate=self.extrapolate), dtype=float)
        except ValueError as exc:
            raise GcodeError(self.source, None, f"the compensation refused a target: {exc}") from None

    def _check_region(self, mv) -> None:
        reg = self.region
        if reg is None or self.extrapolate:
            return
        qx, qy = reg.center
        lim = reg.radius + 1e-9
        x, y, z = mv.end
        if math.hypot(x - qx, y - qy) > lim:
            where = f"(x={x:.4f}, y={y:.4f}, z={z:.4f}) mm"
        elif mv.arc and mv.arcp is not None:
            cx, cy, r0, r1, th0, dth = mv.arcp
            if _arc_max_radius(cx, cy, max(r0, r1), th0, dth, qx, qy) <= lim:
                return
            where = f"an arc about (x={cx:.4f}, y={cy:.4f}) of radius {r0:.4f} mm that leaves it"
        else:
            return
        raise GcodeError(self.source, mv.line,
                         f"move target {where} is outside the calibrated region ({reg}); the compensation "
                         "there would be extrapolated: keep the job inside the region, or allow it with "
                         "extrapolate=True (--extrapolate)")

    # -- streaming --------------------------------------------------------------

    def run(self, lines: Iterable[str]) -> Iterator[list[str]]:
        chunk: list = []
        moves: list = []
        no = 0
        st = self.state
        rep = self.rep
        first = True
        for text in lines:
            no += 1
            if first:
                first = False
                head = self._header_lines(text)
                if head is not None:
                    lead, text = head
                    chunk.extend(lead)
            kind, rec, extra = st.parse(no, text)
            if kind == _PASS:
                m110 = extra is not None and extra[0] == "M110"
                if rec is None and not m110:
                    if text[:1] == ";" and text.startswith(HEADER_TAG):
                        raise GcodeError(self.source, no, "this file was already compensated by pkmcal; "
                                                          "compensate the original job instead")
                    chunk.append(text)
                else:
                    # M110 sets the firmware's line counter: numbering restarts there.
                    chunk.append((5, rec if rec is not None else text, m110))
            elif kind == _MOVE:
                self._pass1_move(no, rec, extra, chunk, moves)
            elif kind == _SETPOS:
                # G92 never moves the tool, so start_ok is unchanged: a
                # declaration (G92 on an unknown axis) only happens while no
                # compensated move has been made since the position was lost.
                chunk.append((3, rec, extra))
            else:
                self.start_ok = False
                chunk.append((4, rec, extra))
            if no % self.chunk_lines == 0:
                yield self._flush(chunk, moves)
                chunk, moves = [], []
        rep.lines = no
        if first and self.header:
            chunk.extend(self._header_text("\n"))
        yield self._flush(chunk, moves)

    def _header_text(self, term: str) -> list[str]:
        return [(f"{HEADER_TAG} moves rewritten through {self.map_label}, tolerance {self.tol:g} mm, "
                 f"arcs {self.arcs}, extrapolate {'on' if self.extrapolate else 'off'}{term}"),
                ("; pkmcal: coordinates are compensated commands for physical targets (eq. 11); "
                 f"do not compensate this file again{term}")]

    def _header_lines(self, text):
        if not self.header:
            return None
        body, term = _split_terminator(text)
        term = term or ""
        bom = ""
        if body.startswith("\ufeff"):
            bom, body = "\ufeff", body[1:]
            text = text[1:]
        head = self._header_text(term if term else "")
        if bom:
            head[0] = bom + head[0]
        if body.strip() == "%":
            return [text] + head, ""
        return head, text

    def _pass1_move(self, no, rec, mv, chunk, moves):
        rep = self.rep
        if mv.given == 0 and not mv.arc:
            # Only E and/or F: the tool stays where it is, so the line is unchanged.
            chunk.append(rec.text if rec.n is None else (5, rec, False))
            return
        rep.moves += 1
        if not mv.known:
            rep.uncompensated += 1
            if rep.first_uncompensated_line is None:
                rep.first_uncompensated_line = no
            self.start_ok = False
            chunk.append((2, rec, mv))
            return
        self._check_region(mv)
        chunk.append((1, rec, len(moves)))
        moves.append((mv, self.start_ok))
        self.start_ok = True
        if mv.arc:
            rep.arcs += 1

    # -- batch compensation and pass 2 -----------------------------------------------

    def _flush(self, chunk, moves) -> list[str]:
        pieces = self._compensate_moves(moves) if moves else None
        return self._pass2(chunk, moves, pieces)

    def _compensate_moves(self, moves):
        n = len(moves)
        end = np.array([mv.end for mv, _ in moves], dtype=float)
        C1 = self._command(end)
        finite = np.isfinite(C1).all(axis=1)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            x, y, z = moves[i][0].end
            raise GcodeError(self.source, moves[i][0].line,
                             f"the compensation gives no finite command for the target (x={x:.4f}, y={y:.4f}, "
                             f"z={z:.4f}) mm: its maps do not cover that point; keep the job inside the region")
        ok = np.array([s for _, s in moves], dtype=bool)
        is_arc = np.array([mv.arc != 0 for mv, _ in moves], dtype=bool)
        # Start of a move at a compensated point: the previous compensated end.
        C0 = np.empty_like(C1)
        C0[1:] = C1[:-1]
        C0[0] = self.prevC if self.prevC is not None else C1[0]
        self.prevC = C1[-1].copy()
        # Arcs that start where the controller is not yet compensated are still
        # followed from their compensated start point.
        fresh = is_arc & ~ok
        start = np.array([mv.start for mv, _ in moves], dtype=float)
        if fresh.any():
            C0[fresh] = self._command(start[fresh])
        sel = np.flatnonzero(ok | is_arc)
        out_t = [None] * n
        if sel.size:
            arcp = np.zeros((n, 6))
            if is_arc.any():
                for i in np.flatnonzero(is_arc):
                    arcp[i] = moves[i][0].arcp
            paths = _Paths(start[sel], end[sel], arcp[sel], is_arc[sel])
            init = np.ones(sel.size, dtype=np.int64)
            arc_sel = is_arc[sel]
            if arc_sel.any():
                init[arc_sel] = _arc_pieces(arcp[sel][arc_sel], self.tol)
            lines = np.array([moves[i][0].line for i in sel])
            mi, tt, CC, dev = _refine(paths, C0[sel], C1[sel], init, self._command, self.target,
                                      self.max_segments, lines, self.source)
            if dev.size:
                self.rep.max_deviation = max(self.rep.max_deviation, float(dev.max()))
            counts = np.bincount(mi, minlength=sel.size)
            bounds = np.concatenate([[0], np.cumsum(counts)])
            ints = np.rint(CC * self.scale).astype(np.int64).tolist()
            tl = tt.tolist()
            for q, i in enumerate(sel.tolist()):
                a, b = bounds[q], bounds[q + 1]
                out_t[i] = (tl[a:b], ints[a:b])
        one = np.rint(C1 * self.scale).astype(np.int64).tolist()
        for i in range(n):
            if out_t[i] is None:
                out_t[i] = ([1.0], [one[i]])
        return out_t

    def _renumber(self, rec: _Line, body: str | None = None, comment: str | None = None) -> str:
        n = rec.n + self.shift
        return rec.numbered(rec.code if body is None else body, n, comment)

    def _pass2(self, chunk, moves, pieces) -> list[str]:
        out: list[str] = []
        app = out.append
        km, oc = self.km, self.oc
        scale = self.scale
        for item in chunk:
            if item.__class__ is str:
                app(item)
                continue
            kind, rec = item[0], item[1]
            if kind == 1:
                mv, _ = moves[item[2]]
                ts, pts = pieces[item[2]]
                self._emit(out, rec, mv, ts, pts)
                continue
            if kind == 5:
                if rec.__class__ is str:
                    app(rec)
                else:
                    app(rec.text if self.shift == 0 else self._renumber(rec))
                if item[2]:
                    self.shift = 0
                continue
            if kind == 2:
                mv = item[2]
                for k in range(3):
                    v = mv.vals[k]
                    if v is None:
                        continue
                    vi = round(v * scale)
                    if mv.rel:
                        km[k] = None if km[k] is None else km[k] + vi
                    else:
                        km[k] = vi + oc[k]
                missing = " ".join(a for k, a in enumerate("XYZ") if mv.end[k] != mv.end[k]) or "X Y"
                note = f"; pkmcal: not compensated, position of {missing} not known yet"
                if rec.n is None:
                    body, term = _split_terminator(rec.text)
                    app(f"{body} {note}{term}")
                else:
                    comment = (rec.comment + " " + note) if rec.comment else note
                    app(self._renumber(rec, comment=comment))
                continue
            if kind == 3:
                vals = item[2]
                if vals == "reset":
                    for k in range(3):
                        oc[k] = 0
                else:
                    for k in range(3):
                        v = vals[k]
                        if v is None:
                            continue
                        vi = round(v * scale)
                        if km[k] is not None:
                            oc[k] = km[k] - vi
                        else:
                            km[k] = vi + oc[k]
            elif kind == 4:
                home = item[2]
                if home:
                    oc[0] = oc[1] = oc[2] = 0
                    hp = self.state.home_position
                    km[:] = [round(v * scale) for v in hp] if hp else [None, None, None]
                else:
                    km[:] = [None, None, None]
            app(rec.text if rec.n is None or self.shift == 0 else self._renumber(rec))
        return out

    def _fmt(self, v: int) -> str:
        return repr(v / self.scale)

    def _emit(self, out, rec, mv, ts, pts):
        """Write one compensated move as len(pts) lines."""
        km, oc = self.km, self.oc
        k = len(pts)
        rep = self.rep
        rep.compensated += 1
        rep.segments += k
        if k > 1:
            rep.split += 1
        g = "G0" if mv.rapid else "G1"
        given = mv.given if not mv.arc else (mv.given | 3)
        rel = mv.rel
        fmt = self._fmt
        # E words of the pieces.
        e_words = None
        if mv.e_tok is not None:
            if k == 1:
                e_words = ["E" + mv.e_tok]
            else:
                d = max(_decimals(mv.e_tok), 5)
                s = 10 ** d
                if mv.e_rel:
                    tot = round(float(mv.e_tok) * s)
                    cum = [round(tot * t) for t in ts[:-1]] + [tot]
                    prev = 0
                    e_words = []
                    for c in cum:
                        e_words.append("E" + repr((c - prev) / s) if c != prev else "")
                        prev = c
                else:
                    e0, de = mv.e_start, mv.e_end - mv.e_start
                    e_words = ["E" + repr(round((e0 + de * t) * s) / s) for t in ts[:-1]] + ["E" + mv.e_tok]
        lines = []
        if mv.prefix:
            lines.append(mv.prefix)
        for j in range(k):
            p = pts[j]
            words = [g]
            for a in range(3):
                target = p[a]
                cur = km[a]
                if rel:
                    if cur is None:
                        raise GcodeError(self.source, mv.line, "internal error: relative move from an unknown "
                                                               "controller position")
                    dv = target - cur
                    if dv != 0 or given >> a & 1:
                        words.append("XYZ"[a] + fmt(dv))
                elif target != cur or given >> a & 1:
                    words.append("XYZ"[a] + fmt(target - oc[a]))
                km[a] = target
            if e_words is not None and e_words[j]:
                words.append(e_words[j])
            if j == 0 and mv.f_tok is not None:
                words.append("F" + mv.f_tok)
            if mv.extras:
                words.append(mv.extras)
            lines.append(" ".join(words))
        term = rec.term
        if rec.n is None:
            if rec.comment:
                lines[0] += " " + rec.comment
            out.extend(line + term for line in lines)
        else:
            for j, body in enumerate(lines):
                out.append(rec.numbered(body, rec.n + self.shift + j, rec.comment if j == 0 else ""))
            self.shift += len(lines) - 1


# ---------------------------------------------------------------------------
# Public functions


def compensate_lines(lines: Iterable[str], compensation, *, tolerance: float = DEFAULT_TOLERANCE,
                     extrapolate: bool = False, arcs: str = "segment", home_position=None,
                     bare_g92: str = "refuse", source: str = "<lines>", header: bool = True,
                     map_label: str | None = None, report: CompensateReport | None = None,
                     chunk_lines: int = 50_000, decimals: int = 4, max_segments: int = 100_000) -> Iterator[str]:
    """Rewrite the moves of a G-code program through a compensation.

    Parameters
    ----------
    lines : iterable of str
        The program, one line per item, with or without line terminators
        (each output line keeps the terminator of the input line it comes from).
    compensation : Compensation or duck-typed object
        Anything with ``command_from_physical(targets (N, 3), extrapolate=...)
        -> (N, 3)`` [mm] and optionally a ``region`` (a
        :class:`~pkmcal.compensation.Region`), e.g. the simulator's
        ``OracleCompensation``.
    tolerance : float
        Largest distance [mm] of a written chord from the ideal command curve
        C(p(t)), at least the output resolution ``10**-decimals``.
    extrapolate : bool
        Allow targets outside ``compensation.region``.
    arcs : {"segment", "refuse"}
        Turn G2/G3 into compensated G1 segments, or refuse them.
    home_position : (3,) floats or None
        Machine position after G28 [mm]; None: unknown (see the module notes).
    bare_g92 : {"refuse", "zero", "ignore"}
        Meaning of a G92 without axes.
    source : str
        Name of the input in error messages.
    header : bool
        Start the output with the ``; pkmcal compensate:`` header comment.
    map_label : str, optional
        Description of the map for the header (default: from ``to_dict``).
    report : CompensateReport, optional
        Filled in as the output is consumed.
    chunk_lines : int
        Lines compensated together.
    decimals : int
        Decimals of the written coordinates (4: 0.1 um).
    max_segments : int
        Refuse a move that needs more segments than this.

    Yields
    ------
    line : str

    Raises
    ------
    GcodeError
        (a ValueError) naming the line, for the inputs listed in the module notes.
    """
    comp = _Compensator(compensation, tolerance=tolerance, extrapolate=extrapolate, arcs=arcs,
                        home_position=home_position, bare_g92=bare_g92, source=source, header=header,
                        map_label=map_label, chunk_lines=chunk_lines, decimals=decimals,
                        max_segments=max_segments, report=report)
    return _flatten(comp.run(lines))


def _flatten(blocks) -> Iterator[str]:
    for block in blocks:
        yield from block


def _make_compensator(compensation, report, *, tolerance=DEFAULT_TOLERANCE, extrapolate=False, arcs="segment",
                      home_position=None, bare_g92="refuse", source="<lines>", header=True, map_label=None,
                      chunk_lines=50_000, decimals=4, max_segments=100_000) -> _Compensator:
    return _Compensator(compensation, tolerance=tolerance, extrapolate=extrapolate, arcs=arcs,
                        home_position=home_position, bare_g92=bare_g92, source=source, header=header,
                        map_label=map_label, chunk_lines=chunk_lines, decimals=decimals,
                        max_segments=max_segments, report=report)


def _read_lines(fh, path: str) -> Iterator[str]:
    """Lines of a binary file handle as str, refusing NUL bytes and invalid UTF-8."""
    offset = 0
    for no, raw in enumerate(fh, start=1):
        if b"\x00" in raw:
            off = offset + raw.index(b"\x00")
            raise GcodeError(path, no, f"NUL byte at byte offset {off}: this is not a text G-code file "
                                       "(binary G-code such as .bgcode must be converted to text first)",
                             offset=off)
        try:
            yield raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            off = offset + exc.start
            raise GcodeError(path, no, f"invalid UTF-8 at byte offset {off} (byte 0x{raw[exc.start]:02x}): "
                                       "this is not a text G-code file, or it uses another encoding; save it "
                                       "as UTF-8 or ASCII", offset=off) from None
        offset += len(raw)


def _same_file(a: Path, b: Path) -> bool:
    try:
        if b.exists() and os.path.samefile(a, b):
            return True
    except OSError:
        pass
    return a.resolve() == b.resolve()


def compensate_file(src, dst, compensation, **kwargs) -> CompensateReport:
    """Compensate a G-code file into a new file, atomically.

    Parameters
    ----------
    src : str or os.PathLike
        The job (text G-code, UTF-8 or ASCII). Never modified.
    dst : str or os.PathLike
        Output file; must not be ``src``. Written through a temporary file, so
        an error leaves no output (and an existing ``dst`` unchanged).
    compensation : Compensation, duck-typed object, or path
        A path is read with :meth:`pkmcal.compensation.Compensation.load` and
        named in the header with its sha256.
    **kwargs
        As for :func:`compensate_lines` (tolerance, extrapolate, arcs, ...).

    Returns
    -------
    report : CompensateReport
    """
    src, dst = Path(src), Path(dst)
    if _same_file(src, dst):
        raise GcodeError(src, None, "the output is the input file; write the compensated job to another file "
                                    "(e.g. -o job.compensated.gcode): the input is never modified")
    if not src.is_file():
        if not src.exists():
            raise FileNotFoundError(f"{src}: no such G-code file")
        raise GcodeError(src, None, "not a regular file")
    if isinstance(compensation, (str, os.PathLike)):
        from pkmcal.compensation import Compensation

        map_path = Path(compensation)
        raw = map_path.read_bytes()
        kwargs.setdefault("map_label", f"{map_path.name} (sha256 {hashlib.sha256(raw).hexdigest()})")
        compensation = Compensation.load(map_path)
    report = kwargs.pop("report", None) or CompensateReport()
    report.output = str(dst)
    kwargs.setdefault("source", str(src))
    comp = _make_compensator(compensation, report, **kwargs)
    with open(src, "rb") as fin, atomic_open(dst) as fout:
        for block in comp.run(_read_lines(fin, str(src))):
            fout.write("".join(block).encode("utf-8"))
    return report


def _expand(mv: _MoveRec, arc_tolerance: float):
    """Physical chord points (k, 3) and their parameters (k,) of a parsed move (end included)."""
    end = np.asarray(mv.end, dtype=float)
    if not mv.arc or mv.arcp is None:
        return np.array([1.0]), end[None, :]
    cx, cy, r0, r1, th0, dth = mv.arcp
    k = int(_arc_pieces(np.array([mv.arcp]), arc_tolerance)[0])
    t = np.arange(1, k + 1) / k
    th = th0 + t * dth
    r = r0 + t * (r1 - r0)
    pts = np.column_stack([cx + r * np.cos(th), cy + r * np.sin(th),
                           mv.start[2] + t * (mv.end[2] - mv.start[2])])
    pts[-1] = end
    return t, pts


def iter_moves(lines: Iterable[str], *, source: str = "<lines>", home_position=None, bare_g92: str = "refuse",
               arc_tolerance: float = 0.001, state: GcodeState | None = None) -> Iterator[Move]:
    """The physical path of a program, move by move.

    Parameters
    ----------
    lines : iterable of str
    source, home_position, bare_g92
        As for :func:`compensate_lines`.
    arc_tolerance : float
        Arcs are given as chords within this distance of the arc [mm].
    state : GcodeState, optional
        Interpreter state to start from (its position, modes); default a fresh one.

    Yields
    ------
    move : Move
        One per G0/G1 line (also pure E moves, with start == end) and several
        per arc; coordinates are machine coordinates (G92 offsets applied),
        NaN where unknown.
    """
    st = state if state is not None else GcodeState(source=source, home_position=home_position,
                                                    bare_g92=bare_g92)
    for no, text in enumerate(lines, start=1):
        kind, _, mv = st.parse(no, text)
        if kind != _MOVE:
            continue
        ext = mv.e_end - mv.e_start if mv.e_tok is not None else 0.0
        start = np.asarray(mv.start, dtype=float)
        ts, pts = _expand(mv, arc_tolerance)
        prev_t = 0.0
        for t, p in zip(ts.tolist(), pts):
            yield Move(no, start, p.copy(), mv.feed, ext * (t - prev_t), mv.rapid)
            start, prev_t = p.copy(), t


def _word_value(words: str, letter: str) -> float | None:
    for L, v, _ in _TOKEN.findall(words):
        if L.upper() == letter and v:
            try:
                return float(v)
            except ValueError:
                return None
    return None


def run_gcode(machine, lines: Iterable[str], *, source: str = "<lines>", spindle_max: float = 1000.0,
              arc_tolerance: float = 0.001, progress: bool = False) -> int:
    """Execute a program on a :class:`pkmcal.drivers.Machine`.

    The program's coordinates are sent as they are (``machine.move_to``): a
    compensated file goes to the raw machine, an uncompensated job to a
    :class:`~pkmcal.drivers.CompensatedMachine`.

    Supported: G0/G1 (and G2/G3 as chords within ``arc_tolerance``), G90/G91,
    G92, M82/M83, G28 (``machine.home()``), G4 (waits until stopped), M3/M4
    (laser on, power S / ``spindle_max``, default full), M5 (off), M106 (power
    S / 255, default full), M107 (off). Outputs are switched after
    ``wait_until_stopped`` so they change where the program says. Other
    commands are ignored.

    Parameters
    ----------
    machine : Machine
    lines : iterable of str
    spindle_max : float
        S value of full laser power for M3/M4 (grbl's default 1000).
    arc_tolerance : float
        Chord tolerance of arcs [mm].
    progress : bool
        Show a progress bar (lines).

    Returns
    -------
    moves : int
        Number of ``move_to`` calls.

    Raises
    ------
    GcodeError
        For the inputs :class:`GcodeState` refuses, and for a probing command
        (G29, G30, ...) whose end position the program does not say.
    """
    st = GcodeState(source=source)
    st.set_machine_position(machine.position)
    count = 0
    it = lines
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(lines, desc="G-code", unit=" lines")
    for no, text in enumerate(it, start=1):
        kind, _, extra = st.parse(no, text)
        if kind == _PASS:
            if extra is None:
                continue
            code, words = extra
            if code in ("M3", "M4", "M106"):
                full = spindle_max if code != "M106" else 255.0
                s = _word_value(words, "S")
                power = 1.0 if s is None else min(max(s / full, 0.0), 1.0)
                machine.wait_until_stopped()
                machine.set_output("laser", power)
            elif code in ("M5", "M107"):
                machine.wait_until_stopped()
                machine.set_output("laser", 0.0)
            elif code == "G4":
                machine.wait_until_stopped()
        elif kind == _LOSE:
            if not extra:
                raise st.error(no, "probing/parking commands are not supported by run_gcode: the program does "
                                   "not say where they leave the tool")
            machine.home()
            st.set_machine_position(machine.position)
        elif kind == _MOVE:
            mv = extra
            if mv.given == 0 and not mv.arc:
                continue
            end = np.asarray(mv.end, dtype=float)
            if not np.isfinite(end).all():
                raise st.error(no, "move to a position that is not fully known")
            speed = None if mv.rapid or mv.feed is None else mv.feed / 60.0
            for p in _expand(mv, arc_tolerance)[1]:
                machine.move_to(p, speed=speed)
                count += 1
    machine.wait_until_stopped()
    return count
