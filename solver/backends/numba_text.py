"""Compiled conversion of decimal text to float64 for the BAL reader, correctly rounded; the
numpy reference is `np.fromstring` (which rounds correctly too, at ~300 ns a number: most
of a small problem's reading time).

A token `[+-](digits[.digits] | .digits)[(e|E)[+-]digits]` of at most 19 significant
digits (trailing zeros aside) converts by the Eisel–Lemire algorithm (Lemire, "Number
parsing at a gigabyte per second", 2021, in the form of the fast_float library, for
which Mushtak & Lemire, "Fast number parsing without fallback", 2023, prove that 128
bits of the power of five always suffice): the significand times a truncated 128-bit
power of five, rounded to nearest, ties to even. The kernel declines a token outside
that grammar (inf, nan, more digits, a stray character) by returning its index; the
reader then converts the block with np.fromstring, which also tells what is wrong with
the token.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from .compiled import helper, kernel

SMALLEST_POWER = -342  # 10^q below this times a 19-digit significand rounds to zero
LARGEST_POWER = 308  # above this, infinity
MAX_DIGITS = 19  # significant digits that fit a uint64
_U = np.uint64
_ONE = _U(1)
_M32 = _U(0xFFFFFFFF)
_PRECISION_MASK = _U(0xFFFFFFFFFFFFFFFF >> 55)  # below 52 mantissa bits + 3
_INF_BITS = _U(0x7FF0000000000000)
_SIGN_BIT = _U(1 << 63)
_HIDDEN = _U(1 << 52)


@cache
def powers_of_five() -> np.ndarray:
    """5^q for q in [SMALLEST_POWER, LARGEST_POWER], normalized to 128 bits (truncated;
    reciprocals rounded up for q < 0), as (high, low) uint64 pairs, flat, read-only:
    fast_float's table."""
    words = []
    for q in range(SMALLEST_POWER, LARGEST_POWER + 1):
        power5 = 5 ** abs(q)
        if q < 0:
            z = (power5 - 1).bit_length()  # the least z with 2^z >= 5^-q
            b = z + 127 if q >= -27 else 2 * z + 128
            c = 2**b // power5 + 1
            c >>= max(0, c.bit_length() - 128)
        else:
            shift = power5.bit_length() - 128
            c = power5 >> shift if shift > 0 else power5 << -shift
        words += (c >> 64, c & 0xFFFFFFFFFFFFFFFF)
    table = np.array(words, dtype=np.uint64)
    table.setflags(write=False)
    return table


@helper
def _mul_high_low(a, b):
    """The 128-bit product of two uint64, as (high, low)."""
    a_lo, a_hi = a & _M32, a >> _U(32)
    b_lo, b_hi = b & _M32, b >> _U(32)
    p0, p1, p2, p3 = a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi
    mid = (p0 >> _U(32)) + (p1 & _M32) + (p2 & _M32)
    return p3 + (p1 >> _U(32)) + (p2 >> _U(32)) + (mid >> _U(32)), (p0 & _M32) | (mid << _U(32))


@helper
def _bits(w, q, negative, powers):
    """The float64 bits of (-1)^negative * w * 10^q, w < 2^64, correctly rounded."""
    sign = _SIGN_BIT if negative else _U(0)
    if w == _U(0) or q < SMALLEST_POWER:
        return sign
    if q > LARGEST_POWER:
        return sign | _INF_BITS
    lz = 0  # leading zeros of w, then w normalized
    if w < _U(1 << 32):
        w, lz = w << _U(32), lz + 32
    if w < _U(1 << 48):
        w, lz = w << _U(16), lz + 16
    if w < _U(1 << 56):
        w, lz = w << _U(8), lz + 8
    if w < _U(1 << 60):
        w, lz = w << _U(4), lz + 4
    if w < _U(1 << 62):
        w, lz = w << _U(2), lz + 2
    if w < _U(1 << 63):
        w, lz = w << _ONE, lz + 1
    index = 2 * (q - SMALLEST_POWER)
    high, low = _mul_high_low(w, powers[index])
    if high & _PRECISION_MASK == _PRECISION_MASK:
        second_high, _ = _mul_high_low(w, powers[index + 1])
        low = low + second_high
        if second_high > low:
            high = high + _ONE
    upper = int(high >> _U(63))
    shift = _U(upper + 9)
    mantissa = high >> shift
    power2 = (((152170 + 65536) * q) >> 16) + 63 + upper - lz + 1023
    if power2 <= 0:  # subnormal, or zero
        if 1 - power2 >= 64:
            return sign
        mantissa = mantissa >> _U(1 - power2)
        mantissa = (mantissa + (mantissa & _ONE)) >> _ONE
        return sign | mantissa  # its bit 52, where rounding set it, is the least normal's
    if (low <= _ONE and -4 <= q <= 23 and mantissa & _U(3) == _ONE
            and (mantissa << shift) == high):
        mantissa = mantissa & ~_ONE  # exactly halfway: round to even
    mantissa = (mantissa + (mantissa & _ONE)) >> _ONE
    if mantissa >= _U(2 << 52):
        mantissa = _HIDDEN
        power2 += 1
    if power2 >= 0x7FF:
        return sign | _INF_BITS
    return sign | (_U(power2) << _U(52)) | (mantissa & ~_HIDDEN)


@kernel
def parse_kernel(text, end, starts, powers, bits):
    """bits[t] = the float64 bits of the decimal token at text[starts[t]:] (it ends at a
    byte <= 32 or at `end`), for every t. Returns -1, or the first t whose token is not one
    this kernel converts (the rest are then not written)."""
    for t in range(len(starts)):
        i = starts[t]
        negative = False
        if text[i] == 45 or text[i] == 43:  # - +
            negative = text[i] == 45
            i += 1
        w = _U(0)
        digits = 0
        zeros = 0
        q = 0
        seen = False
        point = False
        while i < end:
            c = text[i]
            if c == 46 and not point:  # .
                point = True
            elif 48 <= c <= 57:
                seen = True
                if c == 48:  # a zero waits for a digit after it: trailing ones are free
                    zeros += 1 if digits else 0  # and leading ones are not significant
                else:
                    if digits + zeros >= MAX_DIGITS:
                        return t
                    for _ in range(zeros):
                        w = w * _U(10)
                    w = w * _U(10) + _U(c - 48)
                    digits += zeros + 1
                    zeros = 0
                if point:
                    q -= 1
            else:
                break
            i += 1
        if not seen:
            return t
        q += zeros
        if i < end and (text[i] == 101 or text[i] == 69):  # e E
            i += 1
            exp_negative = False
            if i < end and (text[i] == 45 or text[i] == 43):
                exp_negative = text[i] == 45
                i += 1
            e = 0
            exp_digits = 0
            while i < end and 48 <= text[i] <= 57:
                if e < 100000:
                    e = e * 10 + (text[i] - 48)
                exp_digits += 1
                i += 1
            if exp_digits == 0:
                return t
            q += -e if exp_negative else e
        if i < end and text[i] > 32:
            return t
        bits[t] = _bits(w, q, negative, powers)
    return -1


def parse_numbers(text: bytes, end: int, starts: np.ndarray) -> np.ndarray | None:
    """The float64 values of the tokens of text[:end] that start at `starts` (each ends at
    whitespace), or None where a token is not one the kernel converts."""
    values = np.empty(len(starts), dtype=np.float64)
    view = np.frombuffer(text, dtype=np.uint8)
    view.setflags(write=False)  # bytearray or bytes: the one signature
    if parse_kernel(view, int(end), starts.astype(np.intp, copy=False), powers_of_five(),
                    values.view(np.uint64)) >= 0:
        return None
    return values


def warm_up() -> None:
    """The kernel once, in the types the reader calls it with."""
    text = b"12 -3.5e-2 .5"
    parse_numbers(text, len(text), np.array([0, 3, 11], dtype=np.intp))
