"""Bit-exact float64 helpers for kernels that must give NumPy's numbers under Taichi's fast math.

``ti.init`` keeps fast math on (the footprint kernel's speed depends on it): LLVM may then fuse a
product into an FMA, reorder a sum, or fold ``x != x`` away. The compiled stages that promise their
NumPy reference's bits (the motion stage, the footprint epilogue, the barrier tracker) use these:
tests of NaN, inf and zero on the bits, an opaque identity that no optimisation crosses, and
``kinematics.wrap_angle`` with an exact remainder.
"""
import math

import taichi as ti

_EXP = 0x7FF0000000000000  # a float64's exponent bits: all set means inf or NaN
_ABS = 0x7FFFFFFFFFFFFFFF  # every bit but the sign
TWO_PI = 2.0 * math.pi


@ti.func
def finite(x):
    """1 where x is neither inf nor NaN, else 0 (i32), read from its bits."""
    return ti.i32((ti.bit_cast(x, ti.u64) & ti.u64(_EXP)) != ti.u64(_EXP))


@ti.func
def is_nan(x):
    """x is a NaN, read from its bits."""
    return (ti.bit_cast(x, ti.u64) & ti.u64(_ABS)) > ti.u64(_EXP)


@ti.func
def is_zero(x):
    """x == ±0 (NaN is not), read from its bits."""
    return (ti.bit_cast(x, ti.u64) & ti.u64(_ABS)) == ti.u64(0)


@ti.func
def opaque(x, zero_bits):
    """x, hidden from the optimiser: its bits OR ``zero_bits`` (a u64 zero read at run time), so fast math
    can neither fuse a product into an FMA nor reorder a sum across it: each operation rounds as NumPy's."""
    return ti.bit_cast(ti.bit_cast(x, ti.u64) | zero_bits, ti.f64)


@ti.func
def wrap_angle(a, otherwise):
    """``kinematics.wrap_angle``: π − np.mod(π − a, 2π), np.mod from an exact fmod (binary long division:
    each subtraction of 2π·2^k from r in [2π·2^k, 2π·2^(k+1)) is exact by Sterbenz's lemma) and NumPy's sign
    rule; ``otherwise`` for a non-finite angle (a NaN read at run time: fast math may take a NaN constant
    for poison)."""
    x = ti.f64(math.pi) - a
    two_pi = ti.f64(TWO_PI)
    out = otherwise
    if finite(x):
        r = ti.abs(x)
        if r >= two_pi:
            t = two_pi
            while t <= r * 0.5:
                t *= 2.0
            while t >= two_pi:
                if r >= t:
                    r -= t
                t *= 0.5
        m = r
        if x < 0.0:
            m = -r
        if is_zero(m):
            m = ti.bit_cast(ti.u64(0), ti.f64)  # np.mod: copysign(0, 2π)
        elif m < 0.0:
            m = m + two_pi
        out = ti.f64(math.pi) - m
    return out
