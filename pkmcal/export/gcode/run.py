"""Running a G-code program on a machine: :func:`run_gcode`.

The program is read by the interpreter (:mod:`pkmcal.export.gcode.interpreter`) and its
moves, homing, dwells and laser commands are sent to any :class:`pkmcal.drivers.Machine`,
simulated or real, as they are: a compensated file goes to the raw machine, an
uncompensated job to a :class:`~pkmcal.drivers.CompensatedMachine`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from tqdm.auto import tqdm

from pkmcal.export.gcode.interpreter import (KIND_LOSE_POSITION, KIND_MOVE, KIND_PASS, GcodeState, expand_move,
                                             word_value)

__all__ = ["run_gcode"]


def run_gcode(machine, lines: Iterable[str], *, source: str = "<lines>", spindle_max: float = 1000.0,
              arc_tolerance: float = 0.001, progress: bool = False, dialect: str | None = None) -> int:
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
    dialect : {None, "marlin", "grbl"}
        Reading of a line with several commands (see :class:`GcodeState`); by default a line
        that Marlin and grbl read differently is refused.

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
    st = GcodeState(source=source, dialect=dialect)
    st.set_machine_position(machine.position)
    count = 0
    it = lines
    if progress:
        it = tqdm(lines, desc="G-code", unit=" lines")
    for no, text in enumerate(it, start=1):
        kind, _, extra = st.parse(no, text)
        if kind == KIND_PASS:
            if extra is None:
                continue
            code, words = extra
            if code in ("M3", "M4", "M106"):
                full = spindle_max if code != "M106" else 255.0
                s = word_value(words, "S")
                power = 1.0 if s is None else min(max(s / full, 0.0), 1.0)
                machine.wait_until_stopped()
                machine.set_output("laser", power)
            elif code in ("M5", "M107"):
                machine.wait_until_stopped()
                machine.set_output("laser", 0.0)
            elif code == "G4":
                machine.wait_until_stopped()
        elif kind == KIND_LOSE_POSITION:
            if not extra:
                raise st.error(no, "probing/parking commands are not supported by run_gcode: the program does "
                                   "not say where they leave the tool")
            machine.home()
            st.set_machine_position(machine.position)
        elif kind == KIND_MOVE:
            mv = extra
            if mv.given == 0 and not mv.arc:
                continue
            end = np.asarray(mv.end, dtype=float)
            if not np.isfinite(end).all():
                raise st.error(no, "move to a position that is not fully known")
            speed = None if mv.rapid or mv.feed is None else mv.feed / 60.0
            for p in expand_move(mv, arc_tolerance)[1]:
                machine.move_to(p, speed=speed)
                count += 1
    machine.wait_until_stopped()
    return count
