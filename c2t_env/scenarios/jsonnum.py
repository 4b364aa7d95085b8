"""JSON numbers read as CityFlow reads them.

CityFlow parses its files with rapidjson's default flags, whose number parser is not correctly
rounded: it accumulates the decimal digits in a 64-bit integer while that stays below 2^53, then
in a double (``d * 10 + digit``), keeps at most 17 significant digits, and divides or multiplies
by a tabulated power of ten once (``internal::StrtodNormalPrecision``). A number with more than
about 15 significant digits can come out one unit in the last place away from the correctly
rounded value that Python's :func:`float` gives. Road and lane-link coordinates in the real
datasets are written with 17 digits (``-3.7199999999999998``), and one ulp in a lane length is
enough to make a vehicle stop at 1e-14 m/s in one simulator and at -1e-14 m/s in the other.

:func:`rapidjson_float` is rapidjson's algorithm (reader.h ``ParseNumber``, 64-bit build) for the
``parse_float`` hook of :func:`json.loads`, so that C2T reads the same doubles as CityFlow.
"""

from __future__ import annotations

import json
from typing import Any

_POW10 = tuple(float(f"1e{k}") for k in range(309))  # rapidjson's table of correctly rounded 1eK
_FAST_DIGITS = 15  # up to this many digits, with |exponent| <= 22, rapidjson rounds correctly
_U53 = (1 << 53) - 1


def _fast_path(significand: float, exp: int) -> float:
    if exp < -308:
        return 0.0
    if exp >= 0:
        return significand * _POW10[exp]
    return significand / _POW10[-exp]


def rapidjson_float(text: str) -> float:
    """The double rapidjson's default parser makes of the JSON number ``text``.

    ``text`` is a number with a fraction or an exponent, as :func:`json.loads` hands it to
    ``parse_float``. Short numbers (at most 15 digits, exponent within 22) take Python's correctly
    rounded :func:`float`, which is then exactly rapidjson's result too.
    """
    n_digits = sum(c.isdigit() for c in text.partition("e")[0].partition("E")[0])
    if n_digits <= _FAST_DIGITS and "e" not in text and "E" not in text:
        return float(text)
    return _rapidjson_float(text)


def _rapidjson_float(s: str) -> float:
    pos = 0
    n = len(s)

    def peek_digit() -> int:
        return ord(s[pos]) - 48 if pos < n and "0" <= s[pos] <= "9" else -1

    minus = s.startswith("-")
    if minus:
        pos = 1
    i = 0
    i64 = 0
    use64 = False
    significant = 0
    if peek_digit() == 0:
        pos += 1
    else:
        i = peek_digit()
        pos += 1
        limit, last = (214748364, 8) if minus else (429496729, 5)
        while (dg := peek_digit()) >= 0:
            if i >= limit and (i != limit or dg > last):
                i64 = i
                use64 = True
                break
            i = i * 10 + dg
            pos += 1
            significant += 1
    use_double = False
    d = 0.0
    if use64:
        limit, last = (0x0CCCCCCCCCCCCCCC, 8) if minus else (0x1999999999999999, 5)
        while (dg := peek_digit()) >= 0:
            if i64 >= limit and (i64 != limit or dg > last):
                d = float(i64)
                use_double = True
                break
            i64 = i64 * 10 + dg
            pos += 1
            significant += 1
    if use_double:
        while (dg := peek_digit()) >= 0:
            d = d * 10 + dg
            pos += 1
    exp_frac = 0
    if pos < n and s[pos] == ".":
        pos += 1
        if not use_double:
            if not use64:
                i64 = i
            while (dg := peek_digit()) >= 0:
                if i64 > _U53:
                    break
                i64 = i64 * 10 + dg
                pos += 1
                exp_frac -= 1
                if i64 != 0:
                    significant += 1
            d = float(i64)
            use_double = True
        while (dg := peek_digit()) >= 0:
            pos += 1
            if significant < 17:
                d = d * 10.0 + dg
                exp_frac -= 1
                if d > 0.0:
                    significant += 1
    exp = 0
    if pos < n and s[pos] in "eE":
        pos += 1
        if not use_double:
            d = float(i64 if use64 else i)
            use_double = True
        exp_minus = False
        if pos < n and s[pos] in "+-":
            exp_minus = s[pos] == "-"
            pos += 1
        exp = int(s[pos:])
        if exp_minus:
            exp = -exp
    p = exp + exp_frac
    if p < -308:
        d = _fast_path(_fast_path(d, -308), p + 308)
    else:
        d = _fast_path(d, p) if p <= 308 else float("inf")
    return -d if minus else d


def as_cityflow_reads(obj: Any) -> Any:
    """``obj`` (a roadnet dict or flow list) as CityFlow reads it back once written as JSON.

    Python writes each float with the shortest digits that read back exactly under correct
    rounding; rapidjson may read such a number one ulp away. Built-in scenarios pass their
    generated dicts through this, so that a built-in in memory, its written files read by C2T and
    the same files read by CityFlow all hold the same doubles: the result is a fixed point,
    whose numbers Python writes with digits that rapidjson reads back unchanged.
    """
    text = json.dumps(obj, allow_nan=False)
    for _ in range(4):  # one pass reaches numbers that write and read back unchanged, in practice
        seen = json.loads(text, parse_float=rapidjson_float)
        again = json.dumps(seen, allow_nan=False)
        if again == text:
            break
        text = again
    return seen
