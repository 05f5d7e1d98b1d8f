"""The G-code interpreter: lines, words, checksums, the modal state and arcs.

:class:`GcodeState` reads a program one line at a time with Marlin's semantics (millimetres
only): it splits comments, line numbers and checksums from the code, interprets the words,
follows the modal state (G90/G91, M82/M83, G92 offsets, the modal motion) and turns G2/G3 arcs
in the XY plane into their centre, radii and sweep. Each line comes back as a kind
(:data:`KIND_PASS`, :data:`KIND_MOVE`, :data:`KIND_SET_POSITION`, :data:`KIND_LOSE_POSITION`)
with a :class:`ParsedLine` and, for a move, a :class:`MoveRecord`. :func:`iter_moves` gives the
physical path of a program as :class:`Move` pieces.

This module knows nothing of compensations or machines: :mod:`pkmcal.export.gcode.rewrite`
and :mod:`pkmcal.export.gcode.run` build on it. The refused inputs and their messages are
listed in the package notes (:mod:`pkmcal.export.gcode`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator
from typing import NamedTuple

import numpy as np

from pkmcal.common.checks import finite_vector

__all__ = ["GcodeError", "GcodeState", "Move", "ParsedLine", "MoveRecord", "iter_moves", "expand_move",
           "arc_pieces", "split_terminator", "count_decimals", "word_value", "KIND_PASS", "KIND_MOVE",
           "KIND_SET_POSITION", "KIND_LOSE_POSITION"]

KIND_PASS = 0
"""Kind of a parsed line that does not move the tool or change the position (passed through)."""

KIND_MOVE = 1
"""Kind of a parsed G0/G1/G2/G3 line (also a pure E or F move); its extra is a :class:`MoveRecord`."""

KIND_SET_POSITION = 2
"""Kind of a parsed G92/G92.1 line; its extra is the per-axis values [mm] (None where not given) or
``"reset"``."""

KIND_LOSE_POSITION = 3
"""Kind of a parsed homing or probing line (G28, G29, G30, ...); its extra is True for G28 (offsets
cleared)."""

_TWO_PI = 2.0 * math.pi
_NAN = math.nan
_BARE_G92 = ("refuse", "zero", "ignore")
_ARCS = ("segment", "refuse")

# Kinds of parsed lines.
KIND_PASS, KIND_MOVE, KIND_SET_POSITION, KIND_LOSE_POSITION = 0, 1, 2, 3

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


# ---------------------------------------------------------------------------
# Lexing


def split_terminator(text: str) -> tuple[str, str]:
    """A line split into its body and its terminator (``"\\r\\n"``, ``"\\n"``, ``"\\r"`` or ``""``).

    The rewriter writes every output line with the terminator of the input line it comes from,
    so that a file keeps its line endings.
    """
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
    """The RepRap line checksum: XOR of the UTF-8 bytes of ``text``."""
    cs = 0
    for b in text.encode("utf-8"):
        cs ^= b
    return cs


def count_decimals(tok: str) -> int:
    """Number of digits after the decimal point of a number as written (``"1.250"`` -> 3, ``"7"`` -> 0)."""
    i = tok.find(".")
    return 0 if i < 0 else len(tok) - i - 1


class ParsedLine:
    """An interpreted (non pass-through) line: its text and what renumbering it needs.

    Attributes
    ----------
    no : int
        1-based line number in the file.
    text : str
        The line as read, terminator included.
    term : str
        Its terminator (see :func:`split_terminator`).
    code : str
        The code, without line number, checksum and comments.
    comment : str
        The line's comments, joined by spaces (``""`` if none).
    n : int or None
        Its ``N`` line number, None if it has none.
    cs : bool
        The line carries a ``*nn`` checksum.
    """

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


class MoveRecord:
    """A parsed motion line (G0/G1/G2/G3), as :meth:`GcodeState.parse` returns it.

    Attributes
    ----------
    line : int
        1-based line number.
    rapid : bool
        True for G0.
    arc : int
        0 for a straight move, 2 or 3 for G2/G3.
    start, end : list of 3 floats
        Machine coordinates [mm] before and after the move (G92 offsets applied), NaN where unknown.
    given : int
        Bit mask of the axes written on the line (1 X, 2 Y, 4 Z).
    vals : list of 3 floats or None
        X, Y, Z as written [mm]: job coordinates under G90, deltas under G91; None where not given.
    rel : bool
        G91 (relative moves) in force.
    e_tok, f_tok : str or None
        The E and F numbers as written, None where not given.
    e_start, e_end : float
        Extruder position before and after the move [mm of filament].
    e_rel : bool
        E is relative (M83, or G91 without M82).
    extras : str
        Other words of the line (e.g. a laser's ``S255``), repeated on every piece of a split move.
    prefix : str
        G, M and T words that are not the motion (e.g. ``G17``), written before the move.
    feed : float or None
        Modal feedrate in force [mm/min].
    arcp : tuple of 6 floats or None
        Arcs: ``(cx, cy, r0, r1, th0, dth)``, centre [mm] and start and end radii [mm] in machine
        coordinates, start angle and signed sweep [rad]; None for lines or arcs from an unknown start.
    known : bool
        The target (and for an arc its start in x and y) is fully known.
    """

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
            home_position = list(finite_vector(home_position, "home_position", size=3, unit="mm", hint="x, y, z"))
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
        """A :class:`GcodeError` naming this state's source file and ``line`` (1-based)."""
        return GcodeError(self.source, line, message)

    @property
    def e_relative(self) -> bool:
        """E moves are relative: M83, or G91 without a later M82 (Marlin)."""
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
            ``(kind, line, extra)``: kind :data:`KIND_PASS` pass-through (line None or a
            :class:`ParsedLine` if numbered; extra None, or the command such as ``"M3"``
            and its word text), :data:`KIND_MOVE` (extra = :class:`MoveRecord`),
            :data:`KIND_SET_POSITION` (extra = per-axis values [mm] or ``"reset"``),
            :data:`KIND_LOSE_POSITION` (extra = True when offsets are cleared, i.e. homing).
            The line is a :class:`ParsedLine` for every kind but a pass-through without
            line number.
        """
        body, term = split_terminator(text)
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
            return (KIND_PASS, None if n is None else ParsedLine(no, text, term, code, comment, n, cs), None)
        c0 = code[0].upper()
        if c0 == "G":
            pass
        elif c0 == "M":
            m = _TOKEN.match(code)
            try:
                mv = float(m.group(2))
            except (ValueError, TypeError):
                return (KIND_PASS, None if n is None else ParsedLine(no, text, term, code, comment, n, cs), None)
            if mv in _REFUSED_M:
                raise self.error(no, _REFUSED_M[mv])
            if mv == 82.0:
                self.e_mode = "abs"
            elif mv == 83.0:
                self.e_mode = "rel"
            rec = None if n is None else ParsedLine(no, text, term, code, comment, n, cs)
            return (KIND_PASS, rec, (f"M{mv:g}", code[m.end():]))
        elif c0 in "XYZIJRF":
            pass
        else:
            return (KIND_PASS, None if n is None else ParsedLine(no, text, term, code, comment, n, cs), None)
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
            rec = ParsedLine(no, text, term, code, comment, n, cs)
            if lose is not None:
                return self._lose(rec, lose == 28.0)
            return self._setpos(rec, setpos, xyz, e_tok)
        if motion is None:
            return (KIND_PASS, None if n is None else ParsedLine(no, text, term, code, comment, n, cs),
                    (f"G{gcodes[0]:g}" if gcodes else "", code))
        self.motion = motion
        return self._move(no, ParsedLine(no, text, term, code, comment, n, cs), motion, xyz, e_tok, f_tok, arcw,
                          extras, prefix)

    def _lose(self, rec, home):
        if home:
            self.offset = [0.0, 0.0, 0.0]
            self.position = list(self.home_position) if self.home_position else [_NAN, _NAN, _NAN]
        else:
            self.position = [_NAN, _NAN, _NAN]
        return (KIND_LOSE_POSITION, rec, home)

    def _setpos(self, rec, g, xyz, e_tok):
        if g == 92.1:
            self.position = self.machine_position()
            self.offset = [0.0, 0.0, 0.0]
            return (KIND_SET_POSITION, rec, "reset")
        if xyz == [None, None, None] and e_tok is None:
            if self.bare_g92 == "refuse":
                raise self.error(rec.no, "G92 without axes: Marlin 2.x ignores it, other firmwares set every "
                                         "axis to 0; write the axes you mean (e.g. G92 X0 Y0 Z0 E0), or choose "
                                         "bare_g92='zero' or 'ignore' (--bare-g92)")
            if self.bare_g92 == "ignore":
                return (KIND_PASS, rec if rec.n is not None else None, ("G92", ""))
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
        return (KIND_SET_POSITION, rec, xyz)

    def _move(self, no, rec, motion, xyz, e_tok, f_tok, arcw, extras, prefix):
        mv = MoveRecord()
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
        return (KIND_MOVE, rec, mv)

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
# The physical path


def arc_pieces(arcp: np.ndarray, tol: float) -> np.ndarray:
    """Number of equal chords per arc so that each chord's sagitta is within ``tol``, at most 45 degrees each.

    Parameters
    ----------
    arcp : (n, 6) ndarray
        Arcs as :attr:`MoveRecord.arcp` rows: centre x, y [mm], start and end radii [mm], start angle
        and signed sweep [rad].
    tol : float
        Largest distance of a chord from its arc [mm].

    Returns
    -------
    pieces : (n,) ndarray of int64
        At least 1 per arc.
    """
    r = np.maximum(arcp[:, 2], arcp[:, 3])
    step = np.minimum(np.sqrt(8.0 * tol / np.maximum(r, 1e-9)), math.pi / 4)
    return np.maximum(np.ceil(np.abs(arcp[:, 5]) / step), 1).astype(np.int64)


def expand_move(mv: MoveRecord, arc_tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """The physical chord ends of a parsed move: one for a line, several within ``arc_tolerance`` for an arc.

    Parameters
    ----------
    mv : MoveRecord
    arc_tolerance : float
        Largest distance of a chord from the arc [mm] (see :func:`arc_pieces`).

    Returns
    -------
    t : (k,) ndarray
        Path parameters of the chord ends in (0, 1], the last one 1.
    points : (k, 3) ndarray
        The chord ends in machine coordinates [mm]; the last one is ``mv.end`` exactly.
    """
    end = np.asarray(mv.end, dtype=float)
    if not mv.arc or mv.arcp is None:
        return np.array([1.0]), end[None, :]
    cx, cy, r0, r1, th0, dth = mv.arcp
    k = int(arc_pieces(np.array([mv.arcp]), arc_tolerance)[0])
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
        As for :class:`GcodeState`.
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
        if kind != KIND_MOVE:
            continue
        ext = mv.e_end - mv.e_start if mv.e_tok is not None else 0.0
        start = np.asarray(mv.start, dtype=float)
        ts, pts = expand_move(mv, arc_tolerance)
        prev_t = 0.0
        for t, p in zip(ts.tolist(), pts):
            yield Move(no, start, p.copy(), mv.feed, ext * (t - prev_t), mv.rapid)
            start, prev_t = p.copy(), t


def word_value(words: str, letter: str) -> float | None:
    """The number of the first word ``letter`` (upper case) in the word text of a line, or None.

    None also when the word has no number or a malformed one (``"S"``, ``"S1.2.3"``): the caller
    decides what a missing value means (e.g. full power for ``M3`` without ``S``).
    """
    for L, v, _ in _TOKEN.findall(words):
        if L.upper() == letter and v:
            try:
                return float(v)
            except ValueError:
                return None
    return None
