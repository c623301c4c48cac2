"""The compiled decimal conversion of the BAL reader against Python's float() (correctly
rounded): random doubles in the formats people write, random significands across the
exponent range, the hard cases (halfway, subnormal, overflow); tokens it declines; and a
real file read bit for bit the same with and without it."""

from __future__ import annotations

import random
import struct
from pathlib import Path

import numpy as np
import pytest

from solver import bal
from solver.backends import compiled

if compiled.aot_manifest() is None:
    pytest.importorskip("numba")

from solver.backends import numba_text  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LADYBUG = ROOT / "tests" / "data" / "ladybug-problem-49-7776-pre.txt.bz2"

HARD = (
    "9007199254740993 9007199254740995 4.9406564584124654e-324 2.4703282292062327e-324 "
    "2.4703282292062328e-324 2.2250738585072011e-308 2.2250738585072014e-308 "
    "1.7976931348623157e308 1.7976931348623158e308 1.7976931348623159e308 1e-400 1e400 "
    "-0 -0.0 .5 5. +1 -.25e+2 0.1 0.3 123456789012345678e-360 0000000000000000000000001 "
    "0.000000000000000000000000001e5 7.2057594037927933e16 123.4560000000000000000000 "
    "1000000000000000000000000000000e-30 1.000000000000000111e0 8.98846567431158e307 "
    "4.35679275e-22 0e999999 1e0000000000000000000000001"
).split()


def _starts(text: bytes) -> np.ndarray:
    word = np.frombuffer(text, dtype=np.uint8) > 32
    return np.flatnonzero(word & ~np.concatenate(([False], word[:-1])))


def _parse(tokens: list[str]) -> np.ndarray | None:
    text = (" \n".join(tokens) + "\n").encode()
    return numba_text.parse_numbers(text, len(text), _starts(text))


def _random_tokens(seed: int, n: int) -> list[str]:
    rng = random.Random(seed)
    tokens = []
    while len(tokens) < n:
        x = struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]
        if np.isfinite(x):
            fixed = "%.3f" if abs(x) < 1e15 else "%.0f" if abs(x) < 1e19 else "%g"
            tokens.append(rng.choice(("%.17g", "%.16e", "%.6e", fixed, "%g")) % x)
        digits = "".join(rng.choice("0123456789") for _ in range(rng.randint(1, 19)))
        cut = rng.randint(0, len(digits))
        tokens.append(f"{digits[:cut]}.{digits[cut:]}E{rng.randint(-360, 330):+d}")
        tokens.append(f"-{digits}e{rng.randint(-360, 330)}")
    return tokens


@pytest.mark.parametrize("tokens", [_random_tokens(1, 60_000), HARD], ids=["random", "hard"])
def test_the_kernel_rounds_as_python_does(tokens: list[str]) -> None:
    values = _parse(tokens)
    assert values is not None
    want = np.array([float(t) for t in tokens])
    wrong = np.flatnonzero(values.view(np.uint64) != want.view(np.uint64))
    assert not len(wrong), [(tokens[i], values[i], want[i]) for i in wrong[:5]]


@pytest.mark.parametrize("token", ["inf", "nan", "12345678901234567890123", "5e", "1.5abc",
                                   "-", ".", "1..2", "e5", "0x10", "1,5", "1e+"])
def test_the_kernel_declines_what_it_does_not_convert(token: str) -> None:
    assert _parse(["1", token, "2"]) is None
    assert _parse(["1", "2"]) is not None


def test_a_file_reads_the_same_with_numpys_conversion(monkeypatch) -> None:
    if compiled.aot_manifest() is None:
        pytest.skip("the reader uses the compiled conversion only with the ahead-of-time build")
    assert bal._compiled_parser() is numba_text.parse_numbers
    fast = bal.read_bal(LADYBUG)
    monkeypatch.setattr(bal, "_compiled_parser", lambda: None)
    reference = bal.read_bal(LADYBUG)
    for name in ("cameras", "points", "observations", "camera_index", "point_index"):
        assert np.array_equal(getattr(fast, name), getattr(reference, name)), name


def test_a_bad_number_is_named_on_its_line_on_the_compiled_path() -> None:
    text = b"1 1 1\n0 0 1.5 2.5\n" + b"0\n" * 9 + b"1\n2\n3e\n"
    with pytest.raises(bal.BALFormatError) as error:
        bal.read_bal(text)
    assert error.value.line == 14 and "not a number" in str(error.value)
