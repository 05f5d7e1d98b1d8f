"""The unit of a Digimatic reading comes from the reply's unit flag, never from its count of decimals
(issue 12, item 10): every decimal point position in mm and in inch, both signs, malformed frames,
and the converters that print their unit or none."""

import re
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pkmcal.drivers import IndicatorError
from pkmcal.drivers.digimatic import (FRAME_UNITS, INCH, REPLY_FORMATS, DigimaticIndicator, EmulatedDigimatic,
                                      digimatic_frame, parse_digimatic_frame)


class Port:
    """Each request ``1\\r`` gets the next scripted reply."""

    port = "FRAME0"

    def __init__(self, replies):
        self.replies = list(replies)
        self.inbuf = bytearray()

    def reset_input_buffer(self):
        self.inbuf.clear()

    def write(self, data):
        if self.replies:
            self.inbuf += self.replies.pop(0)
        return len(data)

    def read(self, n=1):
        if self.inbuf:
            out = bytes(self.inbuf[:n])
            del self.inbuf[:n]
            return out
        time.sleep(0.001)
        return b""

    def close(self):
        pass


def read(reply, **kw):
    kw.setdefault("timeout", 0.05)
    kw.setdefault("retries", 0)
    return DigimaticIndicator(Port([reply]), **kw).read()


# -- the example ----------------------------------------------------------------------------------

def test_an_inch_frame_with_3_decimals_is_read_in_inch():
    # 0.486 in, decimal point after 3 digits, unit flag 1: 12.3444 mm, not 0.486 mm
    assert read(b"FFFF000048631\r") == pytest.approx(0.486 * 25.4, abs=1e-12)
    assert read(b"FFFF000048631\r", unit="inch") == pytest.approx(0.486 * 25.4, abs=1e-12)   # the flag decides
    assert read(b"FFFF001234530\r", unit="inch") == pytest.approx(12.345, abs=1e-12)


# -- every decimal point position, both units, both signs ----------------------------------------------------

@pytest.mark.parametrize("point", range(6))
@pytest.mark.parametrize("flag, unit", sorted(FRAME_UNITS.items()))
@pytest.mark.parametrize("sign", ["0", "8"])
@pytest.mark.parametrize("setting", ["mm", "inch"])
def test_every_decimal_position_unit_and_sign(point, flag, unit, sign, setting):
    frame = f"FFFF{sign}123456{point}{flag}"
    expected = (-1 if sign == "8" else 1) * 123456 / 10 ** point * (INCH if unit == "inch" else 1.0)
    assert read(frame.encode() + b"\r", unit=setting) == pytest.approx(expected, rel=1e-12)
    assert read(frame.encode() + b"\r\n", sign=-1) == pytest.approx(-expected, rel=1e-12)


@pytest.mark.parametrize("spaced", ["FFFF 0 012345 3 0", "F F F F 0 0 1 2 3 4 5 3 0", "ffff001234530"])
def test_spaces_between_nibbles_and_lower_case(spaced):
    assert read(spaced.encode() + b"\r") == pytest.approx(12.345)


def test_zero_and_negative_zero():
    assert read(b"FFFF000000030\r") == 0.0 and read(b"FFFF800000030\r") == 0.0


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 999_999), st.integers(0, 5), st.sampled_from(["mm", "inch"]), st.booleans())
def test_frames_round_trip(count, decimals, unit, negative):
    value = (-count if negative else count) / 10 ** decimals
    frame = digimatic_frame(value, decimals, unit)
    assert len(frame) == 13 and frame.startswith("FFFF")
    back, got_unit, got_decimals = parse_digimatic_frame(frame)
    assert (back, got_unit, got_decimals) == (pytest.approx(value, abs=0.0), unit, decimals)
    mm = read(frame.encode() + b"\r")
    assert mm == pytest.approx(value * (INCH if unit == "inch" else 1.0), rel=1e-12, abs=1e-15)


# -- malformed frames: a clear error naming the reply ---------------------------------------------------------

MALFORMED = [
    ("FFFF00123453", "13 hexadecimal nibbles.*has 12 characters"),
    ("FFFF00012345300", "has 15 characters"),
    ("FFFF", "has 4 characters"),
    ("FFFE001234530", "d1-d4 of a Digimatic frame are FFFF, got 'FFFE'"),
    ("0FFF001234530", "d1-d4 .* got '0FFF'"),
    ("FFFF101234530", r"d5 \(the sign\) must be 0 \(\+\) or 8 \(-\), got '1'"),
    ("FFFFF01234530", "d5 .* got 'F'"),
    ("FFFF0A1234530", r"d6-d11 \(the digits\) must be 0 to 9, got d6='A'"),
    ("FFFF001234B30", "got d11='B'"),
    ("FFFF0F1F34530", "got d6='F', d8='F'"),
    ("FFFF001234560", r"d12 \(the decimal point position\) must be 0 to 5, got '6'"),
    ("FFFF0012345F0", "d12 .* got 'F'"),
    ("FFFF001234538", r"d13 \(the unit\) must be 0 \(mm\) or 1 \(inch\).*got '8'"),
    ("FFFF00123453F", "d13 .* got 'F'"),
]


@pytest.mark.parametrize("frame, words", MALFORMED)
def test_a_malformed_frame_is_refused_naming_the_reply_and_the_nibble(frame, words):
    reply = frame.encode() + b"\r"
    with pytest.raises(IndicatorError) as info:
        read(reply)
    msg = str(info.value)
    assert "FRAME0" in msg and repr(reply) in msg and "is not a valid Digimatic frame" in msg
    assert re.search(words, msg), msg
    with pytest.raises(ValueError, match=words):
        parse_digimatic_frame(frame)


def test_a_malformed_frame_is_retried_like_line_noise():
    ind = DigimaticIndicator(Port([b"FFFF0A1234530\r", b"FFFF001234530\r"]), timeout=0.05, retries=1)
    assert ind.read() == pytest.approx(12.345)


@pytest.mark.parametrize("value, decimals, unit, words", [
    (1.0, 6, "mm", "decimals"), (1.0, -1, "mm", "decimals"), (1.0, 3, "um", "unit must be"),
    (1000.0, 3, "mm", "does not fit six digits"), (float("nan"), 3, "mm", "does not fit"),
])
def test_frames_that_cannot_be_built(value, decimals, unit, words):
    with pytest.raises(ValueError, match=words):
        digimatic_frame(value, decimals, unit)


# -- Mitutoyo's 01A reply has no unit: the decimals check stays, for every count of decimals -------------------

@pytest.mark.parametrize("decimals", range(7))
@pytest.mark.parametrize("unit, expected", [("mm", 3), ("inch", 5)])
def test_the_01a_reply_is_checked_by_its_decimals(decimals, unit, expected):
    number = f"{12.3456789:.{decimals}f}" if decimals else "12"
    reply = f"01A+{number}\r".encode()
    if decimals == expected:
        assert read(reply, unit=unit) == pytest.approx(float(number) * (INCH if unit == "inch" else 1.0))
    elif decimals == 0:                            # no decimal point: not the 01A form at all
        with pytest.raises(IndicatorError, match=rf"{re.escape(repr(reply))} does not match the reply pattern"):
            read(reply, unit=unit)
    else:
        other = "inch" if unit == "mm" else "mm"
        with pytest.raises(IndicatorError, match=rf"{re.escape(repr(reply))} has {decimals} decimals.*switched to "
                                                 rf"{other}"):
            read(reply, unit=unit)


# -- a converter that prints its unit: the named group 'unit' -------------------------------------------------

PATTERN = r"^(?P<sign>[+-])(?P<value>\d+\.\d+) ?(?P<unit>[a-zA-Z\"]+)?\r?$"


@pytest.mark.parametrize("text, expected", [
    ("+12.345 mm", 12.345), ("-0.486 in", -0.486 * INCH), ("+0.48602 inch", 0.48602 * INCH),
    ("+0.486\"", 0.486 * INCH), ("+12.345M", 12.345), ("+0.486I", 0.486 * INCH),
    ("+12.345", 12.345),                          # no unit printed: the setting, and the decimals check
])
def test_a_unit_group_gives_the_unit(text, expected):
    assert read(text.encode() + b"\r", reply_pattern=PATTERN) == pytest.approx(expected, rel=1e-12)


def test_an_unknown_unit_word_is_refused_naming_the_reply():
    with pytest.raises(IndicatorError, match=r"reply b'\+12\.345 cm\\r': its unit 'cm' is neither mm"):
        read(b"+12.345 cm\r", reply_pattern=PATTERN)


# -- the emulated converter in both formats, over pty and socket ---------------------------------------------------

@pytest.mark.parametrize("how", ["pty", "socket"])
@pytest.mark.parametrize("reply_format", REPLY_FORMATS)
def test_the_emulated_converter_in_both_formats(how, reply_format):
    with EmulatedDigimatic(value=-3.25, reply_format=reply_format, faults={1: "inch"}) as emu:
        url = emu.serve_pty() if how == "pty" else f"socket://127.0.0.1:{emu.serve_socket()}"
        ind = DigimaticIndicator.open(url, timeout=2.0)
        try:
            assert ind.read() == pytest.approx(-3.25)
            if reply_format == "frame":           # the inch flag: read right
                assert ind.read() == pytest.approx(round(-3.25 / INCH, 5) * INCH, abs=1e-12)
            else:                                 # no unit in the reply: 5 decimals give it away
                with pytest.raises(IndicatorError, match="switched to inch"):
                    ind.read()
            assert ind.read() == pytest.approx(-3.25)
        finally:
            ind.close()
    expected = {"01A": b"01A-00003.250\r", "frame": b"FFFF800325030\r"}[reply_format]
    assert emu.sent[0] == expected


def test_the_emulator_refuses_an_unknown_format():
    with pytest.raises(ValueError, match="reply_format must be one of 01A, frame"):
        EmulatedDigimatic(reply_format="bcd")
