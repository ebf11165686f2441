"""The prologue kernel's quotient and rounding arithmetic (kernels/src/prologue.cu), in exact
rational arithmetic: `div_by_row_delta` (one correctly rounded reciprocal per row, two residual
corrections) must give the correctly rounded quotient RN(v / d), and `code_byte_bits` (clamp, then
add 1.5 * 2^23) the code clamp(rint(v / d), -q, q) with ties to even, on the kernel's fast range
2^-90 <= d <= 2^90 -- most draws within an ulp of a tie. Each float32 operation is modelled as the
exact result rounded once (round to nearest even), which is what the intrinsics compute; the GPU
tests then compare the kernel's codes with fq.quant.site_prologue bit for bit."""
from __future__ import annotations

import math
import os
import random
from fractions import Fraction

import numpy as np


def rn32(x: Fraction) -> float:
    """x rounded once to float32, to nearest, ties to even (normal range; subnormal spacing below)."""
    if x == 0:
        return 0.0
    a = abs(x)
    e = math.floor(math.log2(a.numerator) - math.log2(a.denominator))
    while Fraction(2) ** e > a:
        e -= 1
    while Fraction(2) ** (e + 1) <= a:
        e += 1
    e = max(e, -126)
    m = a * Fraction(2) ** (23 - e)
    n, r = divmod(m.numerator, m.denominator)
    if 2 * r > m.denominator or (2 * r == m.denominator and n % 2):
        n += 1
    return math.copysign(float(np.float32(n * 2.0 ** (e - 23))), x)


def fma(a: float, b: float, c: float) -> float:
    return rn32(Fraction(a) * Fraction(b) + Fraction(c))


def div_by_row_delta(v: float, d: float, y: float) -> float:
    q0 = rn32(Fraction(v) * Fraction(y))
    q1 = fma(fma(-d, q0, v), y, q0)
    return fma(fma(-d, q1, v), y, q1)


def code_from_bits(x: float, q: int) -> int:
    t = np.float32(min(max(x, -q), q)) + np.float32(12582912.0)
    b = int(np.float32(t).view(np.uint32)) & 0xFF
    return b - 256 if b >= 128 else b


def test_one_reciprocal_per_row_gives_the_correctly_rounded_quotient_and_code():
    seed = int.from_bytes(os.urandom(4), "little")
    print(f"seed={seed}")
    rng = random.Random(seed)
    ties = 0
    for _ in range(2500):
        d = float(np.float32(2.0 ** rng.uniform(-90, 89.9) * rng.uniform(1, 2)))
        q = rng.choice([7, 127])
        u = rng.random()
        if u < 0.6:  # on or one ulp beside a half-integer multiple of d: the hard cases
            v = np.float32((rng.randint(-q - 2, q + 1) + 0.5) * d)
            if rng.random() < 0.5:
                v = np.nextafter(v, np.float32(rng.choice([-np.inf, np.inf])))
            v = float(v)
        elif u < 0.9:
            v = float(np.float32(rng.uniform(-q, q) * d))
        else:  # tiny elements beside the row's amax
            v = float(np.float32(d * 2.0 ** rng.uniform(-60, -5) * rng.choice([-1, 1])))
        y = rn32(1 / Fraction(d))
        x = div_by_row_delta(v, d, y)
        exact = rn32(Fraction(v) / Fraction(d))
        if abs(exact) >= 2.0 ** -10:
            assert x == exact, (v, d, x, exact)
        ties += exact % 1 == 0.5
        assert code_from_bits(x, q) == max(-q, min(q, int(np.rint(np.float32(exact))))), (v, d, x, exact)
    assert ties > 500  # the draw did exercise the ties


def test_a_single_product_is_not_enough():
    """The check can fail: RN(v * y) alone misses the correctly rounded quotient near ties."""
    rng = random.Random(7)
    misses = 0
    for _ in range(300):
        d = float(np.float32(2.0 ** rng.uniform(-20, 20) * rng.uniform(1, 2)))
        v = float(np.nextafter(np.float32((rng.randint(-7, 6) + 0.5) * d), np.float32(np.inf)))
        misses += rn32(Fraction(v) * Fraction(rn32(1 / Fraction(d)))) != rn32(Fraction(v) / Fraction(d))
    assert misses > 10
