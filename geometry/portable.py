"""Elementary functions that give the same bits on every IEEE-754 machine (issue 34, README deviation 83).

NumPy's float64 ``sin``, ``cos``, ``exp``, ``log``, ``arctan2``, ``arccos``, ``cbrt``, ``expm1``, ``tan``
and ``power`` run SIMD code (SVML, its own AVX-512F loops) on some processors and the platform libm on
others, and the two differ in the last bit; Python's ``math`` module uses the platform libm, which is
not the same on every system either. The closed loop turns a last-bit difference into other plans
within minutes. The functions here use only the operations IEEE 754 rounds exactly (``+ - * /``,
``sqrt``, ``rint``, ``ldexp``/``frexp``, comparisons and bit operations), each applied elementwise in a
fixed order: NumPy never contracts ``a * b + c`` into an FMA, so the bits are those of any machine.

The algorithms are the classic ones of Sun's fdlibm (as in musl): Cody–Waite argument reduction with a
three-part π/2 (an exact big-integer reduction beyond 2^20·π/2), a ln 2 split in two, and the same
minimax coefficients; each is within 1 ulp of the correctly rounded result (the tests compare with
NumPy on random inputs and with ``mpmath``). Inputs are array-likes (float64); a 0-d input gives a
NumPy float64 scalar, like a ufunc.
"""
from __future__ import annotations

import math as _math
import struct as _struct
from fractions import Fraction

import numpy as np

__all__ = ["sin", "cos", "tan", "sincos", "atan", "atan2", "acos", "exp", "expm1", "log", "cbrt", "cube",
           "hypot"]

_F = np.float64
_U = np.uint64

# π/2 in three 33-bit parts and their tails (fdlibm's __rem_pio2)
_INVPIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_1T = 6.07710050650619224932e-11
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_2T = 2.02226624879595063154e-21
_PIO2_3 = 2.02226624871116645580e-21
_PIO2_3T = 8.47842766036889956997e-32
_MEDIUM = 1.6e6  # below 2^20·π/2 (≈ 1.647e6) the three-part reduction is exact to ≥ 118 bits

_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_T = (3.33333333333334091986e-01, 1.33333333333201242699e-01, 5.39682539762260521377e-02,
      2.18694882948595424599e-02, 8.86323982359930005737e-03, 3.59207910759131235356e-03,
      1.45620945432529025516e-03, 5.88041240820264096874e-04, 2.46463134818469906812e-04,
      7.81794442939557092300e-05, 7.14072491382608190305e-05, -1.85586374855275456654e-05,
      2.59073051863633712884e-05)
_PIO4, _PIO4LO = 7.85398163397448278999e-01, 3.06161699786838301793e-17


def _arr(x) -> tuple[np.ndarray, bool]:
    a = np.asarray(x, dtype=np.float64)
    return a, a.ndim == 0


def _out(a: np.ndarray, scalar: bool):
    return a[()] if scalar else a


def _hi_word_cleared(x: np.ndarray) -> np.ndarray:
    """x with the low 32 bits of its significand cleared (exact)."""
    return (np.ascontiguousarray(x).view(_U) & _U(0xFFFFFFFF00000000)).view(_F)


def _biased_exponent(x: np.ndarray) -> np.ndarray:
    """The 11 exponent bits of each float64 (as fdlibm reads them), int64."""
    return ((np.ascontiguousarray(x).view(_U) >> _U(52)) & _U(0x7FF)).astype(np.int64)


def _pi_bits(bits: int) -> int:
    """floor(π · 2^bits), by Machin's formula in integers (for the exact reduction of huge arguments)."""
    one = 1 << (bits + 20)

    def arctan_inv(n: int) -> int:
        total, term, k, n2 = 0, one // n, 1, n * n
        while term:
            total += term // k if (k // 2) % 2 == 0 else -(term // k)
            term //= n2
            k += 2
        return total

    return (16 * arctan_inv(5) - 4 * arctan_inv(239)) >> 20


_PI_FRAC = None  # Fraction of π to 1200 bits, built on first use


def _reduce_huge(v: float) -> tuple[float, float, int]:
    """(y0, y1, n) with v − n·π/2 = y0 + y1, |y0 + y1| ≤ π/4, exactly rounded from rational arithmetic."""
    global _PI_FRAC
    if _PI_FRAC is None:
        _PI_FRAC = Fraction(_pi_bits(1200), 1 << 1200)
    q = Fraction(v) / (_PI_FRAC / 2)
    n = round(q)
    r = (q - n) * (_PI_FRAC / 2)
    y0 = float(r)
    y1 = float(r - Fraction(y0))
    return y0, y1, n


def _rem_pio2(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x = n·π/2 + (y0 + y1) with |y0 + y1| ≲ π/4 (finite x); n as int64."""
    fn = np.rint(x * _INVPIO2)
    r = x - fn * _PIO2_1  # exact: |fn| < 2^20 and _PIO2_1 has 33 bits
    w = fn * _PIO2_1T  # first round, good to 85 bits
    y0 = r - w
    ex = _biased_exponent(x)
    second = ex - _biased_exponent(y0) > 16  # cancellation: a second round (118 bits)
    t = r
    w2 = fn * _PIO2_2
    r2 = t - w2
    w2 = fn * _PIO2_2T - ((t - r2) - w2)
    r, w = np.where(second, r2, r), np.where(second, w2, w)
    y0 = r - w
    third = second & (ex - _biased_exponent(y0) > 49)  # and a third (151 bits, covers all cases)
    t = r
    w3 = fn * _PIO2_3
    r3 = t - w3
    w3 = fn * _PIO2_3T - ((t - r3) - w3)
    r, w = np.where(third, r3, r), np.where(third, w3, w)
    y0 = r - w
    y1 = (r - y0) - w
    n = fn.astype(np.int64)
    big = np.abs(x) >= _MEDIUM
    if big.any():
        for k in np.flatnonzero(big):
            y0[k], y1[k], nk = _reduce_huge(float(x[k]))
            n[k] = nk % 4
    return y0, y1, n


def _ksin(x, y, iy0):
    z = x * x
    w = z * z
    r = _S2 + z * (_S3 + z * _S4) + z * w * (_S5 + z * _S6)
    v = z * x
    return np.where(iy0, x + v * (_S1 + z * r), x - ((z * (0.5 * y - v * r) - y) - v * _S1))


def _kcos(x, y):
    z = x * x
    w = z * z
    r = z * (_C1 + z * (_C2 + z * _C3)) + w * w * (_C4 + z * (_C5 + z * _C6))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + (z * r - x * y))


def _sincos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fin = np.isfinite(x)
    xs = np.where(fin, x, 0.0)
    small = np.abs(xs) <= _PIO4
    y0, y1, n = _rem_pio2(xs)
    y0 = np.where(small, xs, y0)
    y1 = np.where(small, 0.0, y1)
    n = np.where(small, 0, n) & 3
    tiny = np.abs(xs) < 7.450580596923828e-09  # 2^-27: sin x = x, cos x = 1 (fdlibm's shortcut)
    s = _ksin(y0, y1, small)
    c = _kcos(y0, y1)
    sn = np.where(n == 0, s, np.where(n == 1, c, np.where(n == 2, -s, -c)))
    cs = np.where(n == 0, c, np.where(n == 1, -s, np.where(n == 2, -c, s)))
    sn = np.where(tiny, xs, sn)
    cs = np.where(tiny, 1.0, cs)
    nan = x - x  # NaN for inf and NaN, 0 elsewhere
    return np.where(fin, sn, nan), np.where(fin, cs, nan)


def sincos(x):
    """(sin x, cos x) of one argument reduction."""
    a, sc = _arr(x)
    with np.errstate(all="ignore"):
        s, c = _sincos(a.reshape(-1))
    return _out(s.reshape(a.shape), sc), _out(c.reshape(a.shape), sc)


def sin(x):
    """sin x, within 1 ulp, the same bits everywhere."""
    return sincos(x)[0]


def cos(x):
    """cos x, within 1 ulp, the same bits everywhere."""
    return sincos(x)[1]


def _ktan(x, y, odd):
    big = np.abs(x) >= 0.6744  # fdlibm: |x| ≥ 0x3FE59428
    neg = x < 0
    xb = np.where(neg, -x, x)
    yb = np.where(neg, -y, y)
    x = np.where(big, (_PIO4 - xb) + (_PIO4LO - yb), x)
    y = np.where(big, 0.0, y)
    z = x * x
    w = z * z
    T = _T
    r = T[1] + w * (T[3] + w * (T[5] + w * (T[7] + w * (T[9] + w * T[11]))))
    v = z * (T[2] + w * (T[4] + w * (T[6] + w * (T[8] + w * (T[10] + w * T[12])))))
    s = z * x
    r = y + z * (s * (r + v) + y) + s * T[0]
    w = x + r
    sgn = 1.0 - 2.0 * odd
    vb = sgn - 2.0 * (x + (r - w * w / (w + sgn)))
    vb = np.where(neg, -vb, vb)
    w0 = _hi_word_cleared(w)
    v = r - (w0 - x)
    a = -1.0 / w
    a0 = _hi_word_cleared(a)
    inv = a0 + a * (1.0 + a0 * w0 + a0 * v)
    return np.where(big, vb, np.where(odd == 1, inv, w))


def tan(x):
    """tan x, within 1 ulp, the same bits everywhere."""
    a, sc = _arr(x)
    x = a.reshape(-1)
    with np.errstate(all="ignore"):
        fin = np.isfinite(x)
        xs = np.where(fin, x, 0.0)
        small = np.abs(xs) <= _PIO4
        y0, y1, n = _rem_pio2(xs)
        y0 = np.where(small, xs, y0)
        y1 = np.where(small, 0.0, y1)
        odd = (np.where(small, 0, n) & 1).astype(np.float64)
        t = _ktan(y0, y1, odd)
        t = np.where(np.abs(xs) < 7.450580596923828e-09, xs, t)
        out = np.where(fin, t, x - x)
    return _out(out.reshape(a.shape), sc)


_ATANHI = (4.63647609000806093515e-01, 7.85398163397448278999e-01, 9.82793723247329054082e-01,
           1.57079632679489655800e+00)
_ATANLO = (2.26987774529616870924e-17, 3.06161699786838301793e-17, 1.39033110312309984516e-17,
           6.12323399573676603587e-17)
_AT = (3.33333333333329318027e-01, -1.99999999998764832476e-01, 1.42857142725034663711e-01,
       -1.11111104054623557880e-01, 9.09088713343650656196e-02, -7.69187620504482999495e-02,
       6.66107313738753120669e-02, -5.83357013379057348645e-02, 4.97687799461593236017e-02,
       -3.65315727442169155270e-02, 1.62858201153657823623e-02)


def _atan(x: np.ndarray) -> np.ndarray:
    ax = np.abs(x)
    ident = ax < 0.4375
    id_ = np.where(ax < 0.6875, 0, np.where(ax < 1.1875, 1, np.where(ax < 2.4375, 2, 3)))
    xr = np.where(id_ == 0, (2.0 * ax - 1.0) / (2.0 + ax),
                  np.where(id_ == 1, (ax - 1.0) / (ax + 1.0),
                           np.where(id_ == 2, (ax - 1.5) / (1.0 + 1.5 * ax), -1.0 / ax)))
    xr = np.where(ident, x, xr)
    z = xr * xr
    w = z * z
    A = _AT
    s1 = z * (A[0] + w * (A[2] + w * (A[4] + w * (A[6] + w * (A[8] + w * A[10])))))
    s2 = w * (A[1] + w * (A[3] + w * (A[5] + w * (A[7] + w * A[9]))))
    hi = np.choose(id_, _ATANHI)
    lo = np.choose(id_, _ATANLO)
    zz = hi - (xr * (s1 + s2) - lo - xr)
    zz = np.where(x < 0, -zz, zz)
    out = np.where(ident, xr - xr * (s1 + s2), zz)
    out = np.where(ax < 3.725290298461914e-09, x, out)  # |x| < 2^-28: atan x = x
    out = np.where(ax >= 7.378697629483821e19, np.where(x < 0, -_ATANHI[3], _ATANHI[3]), out)  # ≥ 2^66
    return np.where(np.isnan(x), x, out)


def atan(x):
    """arctan x, within 1 ulp, the same bits everywhere."""
    a, sc = _arr(x)
    with np.errstate(all="ignore"):
        out = _atan(a.reshape(-1))
    return _out(out.reshape(a.shape), sc)


_PI = 3.1415926535897931160e+00
_PI_LO = 1.2246467991473531772e-16
_PI_O_2 = 1.5707963267948965580e+00
_PI_O_4 = 7.8539816339744827900e-01


def atan2(y, x):
    """arctan2(y, x) with fdlibm's (and C99's) special values, within 1 ulp, the same bits everywhere."""
    y, x = np.broadcast_arrays(np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64))
    shape, scalar = y.shape, y.ndim == 0
    y, x = y.reshape(-1), x.reshape(-1)
    with np.errstate(all="ignore"):
        ysign = np.signbit(y)
        xneg = np.signbit(x)
        m = 2 * xneg.astype(np.int64) + ysign.astype(np.int64)
        _, ey = np.frexp(y)
        _, ex = np.frexp(x)
        k = ey - ex
        q = np.abs(y / x)
        z = np.where(k > 60, _PI_O_2 + 0.5 * _PI_LO, np.where(xneg & (k < -60), 0.0, _atan(q)))
        out = np.where(m == 0, z, np.where(m == 1, -z, np.where(m == 2, _PI - (z - _PI_LO), (z - _PI_LO) - _PI)))
        # y = ±0: ±0 (x ≥ +0) or ±π (x ≤ −0); x = ±0 (y ≠ 0): ±π/2
        yz = y == 0
        out = np.where(yz, np.where(xneg, np.where(ysign, -_PI, _PI), y), out)
        out = np.where((x == 0) & ~yz, np.where(ysign, -_PI_O_2, _PI_O_2), out)
        xi, yi = np.isinf(x), np.isinf(y)
        both = np.where(xneg, 3.0 * _PI_O_4, _PI_O_4)
        out = np.where(xi & yi, np.where(ysign, -both, both), out)
        xinf_only = np.where(xneg, np.where(ysign, -_PI, _PI), np.where(ysign, -0.0, 0.0))
        out = np.where(xi & ~yi, xinf_only, out)
        out = np.where(yi & ~xi, np.where(ysign, -_PI_O_2, _PI_O_2), out)
        out = np.where(np.isnan(x) | np.isnan(y), x + y, out)
    return _out(out.reshape(shape), scalar)


_PIO2_HI, _PIO2_LO = 1.57079632679489655800e+00, 6.12323399573676603587e-17
_PS = (1.66666666666666657415e-01, -3.25565818622400915405e-01, 2.01212532134862925881e-01,
       -4.00555345006794114027e-02, 7.91534994289814532176e-04, 3.47933107596021167570e-05)
_QS = (-2.40339491173441421878e+00, 2.02094576023350569471e+00, -6.88283971605453293030e-01,
       7.70381505559019352791e-02)


def _acos_r(z):
    p = z * (_PS[0] + z * (_PS[1] + z * (_PS[2] + z * (_PS[3] + z * (_PS[4] + z * _PS[5])))))
    q = 1.0 + z * (_QS[0] + z * (_QS[1] + z * (_QS[2] + z * _QS[3])))
    return p / q


def acos(x):
    """arccos x (NaN outside [−1, 1]), within 1 ulp, the same bits everywhere."""
    a, sc = _arr(x)
    x = a.reshape(-1)
    with np.errstate(all="ignore"):
        ax = np.abs(x)
        mid = _PIO2_HI - (x - (_PIO2_LO - x * _acos_r(x * x)))
        mid = np.where(ax < 6.938893903907228e-18, _PIO2_HI + _PIO2_LO, mid)  # |x| < 2^-57
        zn = (1.0 + x) * 0.5
        sn = np.sqrt(zn)
        neg = _PI - 2.0 * (sn + (_acos_r(zn) * sn - _PIO2_LO))
        zp = (1.0 - x) * 0.5
        sp = np.sqrt(zp)
        df = _hi_word_cleared(sp)
        c = (zp - df * df) / (sp + df)
        pos = 2.0 * (df + (_acos_r(zp) * sp + c))
        out = np.where(ax < 0.5, mid, np.where(x < 0, neg, pos))
        out = np.where(x == 1.0, 0.0, np.where(x == -1.0, _PI + 2.0 * _PIO2_LO, out))
        out = np.where((ax > 1.0) | np.isnan(x), np.nan, out)
    return _out(out.reshape(a.shape), sc)


_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10
_INVLN2 = 1.44269504088896338700e+00
_P1, _P2, _P3 = 1.66666666666666019037e-01, -2.77777777770155933842e-03, 6.61375632143793436117e-05
_P4, _P5 = -1.65339022054652515390e-06, 4.13813679705723846039e-08
_EXP_MAX, _EXP_MIN = 7.09782712893383973096e+02, -7.45133219101941108420e+02


def _scale(y: np.ndarray, k: np.ndarray) -> np.ndarray:
    """y · 2^k, exactly rounded (ldexp is an exact IEEE operation, k in int range)."""
    return np.ldexp(y, k.astype(np.int32))


def exp(x):
    """e^x, within 1 ulp, the same bits everywhere."""
    a, sc = _arr(x)
    x = a.reshape(-1)
    with np.errstate(all="ignore"):
        xs = np.where(np.isfinite(x), np.clip(x, -746.0, 710.0), 0.0)
        k = np.rint(xs * _INVLN2)
        hi = xs - k * _LN2_HI  # exact: |k| < 2^11, _LN2_HI has 32 bits
        lo = k * _LN2_LO
        r = hi - lo
        t = r * r
        c = r - t * (_P1 + t * (_P2 + t * (_P3 + t * (_P4 + t * _P5))))
        y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
        out = _scale(y, k)
        out = np.where(np.abs(xs) < 3.725290298461914e-09, 1.0 + xs, out)  # |x| < 2^-28
        out = np.where(x > _EXP_MAX, np.inf, np.where(x < _EXP_MIN, 0.0, out))
        out = np.where(np.isnan(x), x, np.where(x == -np.inf, 0.0, out))
    return _out(out.reshape(a.shape), sc)


_Q1, _Q2, _Q3 = -3.33333333333331316428e-02, 1.58730158725481460165e-03, -7.93650757867487942473e-05
_Q4, _Q5 = 4.00821782732936239552e-06, -2.01099218183624371326e-07


def expm1(x):
    """e^x − 1 (accurate near 0), within 1 ulp, the same bits everywhere."""
    a, sc = _arr(x)
    x0 = a.reshape(-1)
    with np.errstate(all="ignore"):
        xs = np.where(np.isfinite(x0), np.clip(x0, -60.0, 710.0), 0.0)
        ax = np.abs(xs)
        reduce = ax > 0.5 * 0.6931471805599453
        k1 = np.where(xs > 0, 1.0, -1.0)
        kn = np.rint(xs * _INVLN2)
        k = np.where(ax < 1.5 * 0.6931471805599453, k1, kn)
        k = np.where(reduce, k, 0.0)
        hi = xs - k * _LN2_HI
        lo = k * _LN2_LO
        xr = np.where(reduce, hi - lo, xs)
        c = np.where(reduce, (hi - xr) - lo, 0.0)
        hfx = 0.5 * xr
        hxs = xr * hfx
        r1 = 1.0 + hxs * (_Q1 + hxs * (_Q2 + hxs * (_Q3 + hxs * (_Q4 + hxs * _Q5))))
        t = 3.0 - r1 * hfx
        e = hxs * ((r1 - t) / (6.0 - xr * t))
        out0 = xr - (xr * e - hxs)  # k == 0
        e = xr * (e - c) - c
        e = e - hxs
        outm1 = 0.5 * (xr - e) - 0.5
        out1 = np.where(xr < -0.25, -2.0 * (e - (xr + 0.5)), 1.0 + 2.0 * (xr - e))
        ki = k.astype(np.int64)
        y_far = _scale(1.0 - (e - xr), ki) - 1.0  # k ≤ −2 or k > 56
        two_mk = _scale(np.ones_like(xr), -ki)
        y_lt20 = _scale((1.0 - two_mk) - (e - xr), ki)
        y_ge20 = _scale((xr - (e + two_mk)) + 1.0, ki)
        out = np.where((ki <= -2) | (ki > 56), y_far, np.where(ki < 20, y_lt20, y_ge20))
        out = np.where(ki == 1, out1, np.where(ki == -1, outm1, np.where(ki == 0, out0, out)))
        out = np.where(ax < 5.551115123125783e-17, xs, out)  # |x| < 2^-54
        out = np.where(x0 > _EXP_MAX, np.inf, np.where(x0 < -38.816242111356935, -1.0, out))  # < −56 ln 2
        out = np.where(np.isnan(x0), x0, np.where(x0 == -np.inf, -1.0, out))
    return _out(out.reshape(a.shape), sc)


_LG = (6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01, 2.222219843214978396e-01,
       1.818357216161805012e-01, 1.531383769920937332e-01, 1.479819860511658591e-01)
_SQRT2_2 = 0.7071067811865476


def log(x):
    """ln x (−inf at 0, NaN below), within 1 ulp, the same bits everywhere."""
    a, sc = _arr(x)
    x = a.reshape(-1)
    with np.errstate(all="ignore"):
        ok = np.isfinite(x) & (x > 0)
        m, e = np.frexp(np.where(ok, x, 1.0))  # exact: x = m·2^e, m in [0.5, 1)
        low = m < _SQRT2_2
        m = np.where(low, 2.0 * m, m)
        k = (e - low).astype(np.float64)
        f = m - 1.0  # exact (Sterbenz)
        s = f / (2.0 + f)
        z = s * s
        w = z * z
        t1 = w * (_LG[1] + w * (_LG[3] + w * _LG[5]))
        t2 = z * (_LG[0] + w * (_LG[2] + w * (_LG[4] + w * _LG[6])))
        R = t2 + t1
        hfsq = 0.5 * f * f
        with_h = k * _LN2_HI - ((hfsq - (s * (hfsq + R) + k * _LN2_LO)) - f)
        without = k * _LN2_HI - ((s * (f - R) - k * _LN2_LO) - f)
        use_h = (m > 1.3803710937) | (m < 0.8759765625)  # fdlibm's split of the mantissa range
        out = np.where(use_h, with_h, without)
        out = np.where(f == 0.0, k * _LN2_HI + k * _LN2_LO, out)
        out = np.where(x == 0, -np.inf, np.where(x < 0, np.nan, out))
        out = np.where(x == np.inf, np.inf, np.where(np.isnan(x), x, out))
    return _out(out.reshape(a.shape), sc)


_B1, _B2 = 715094163, 696219795
_CP = (1.87595182427177009643, -1.88497979543377169875, 1.621429720105354466140, -0.758397934778766047437,
       0.145996192886612446982)


def cbrt(x):
    """Real cube root, within 1 ulp, the same bits everywhere."""
    a, sc = _arr(x)
    x = np.ascontiguousarray(a.reshape(-1))
    with np.errstate(all="ignore"):
        sub = (np.abs(x) < 2.2250738585072014e-308) & (x != 0)
        xn = np.where(sub, x * 18014398509481984.0, x)  # 2^54
        hx = (xn.view(_U) >> _U(32)) & _U(0x7FFFFFFF)
        hx = np.where(sub, hx // _U(3) + _U(_B2), hx // _U(3) + _U(_B1))
        t = ((x.view(_U) & _U(1 << 63)) | (hx << _U(32))).view(_F)
        r = (t * t) * (t / x)
        t = t * ((_CP[0] + r * (_CP[1] + r * _CP[2])) + ((r * r) * r) * (_CP[3] + r * _CP[4]))
        t = ((np.ascontiguousarray(t).view(_U) + _U(0x80000000)) & _U(0xFFFFFFFFC0000000)).view(_F)
        s = t * t
        r = x / s
        w = t + t
        r = (r - t) / (w + r)
        t = t + t * r
        out = np.where((x == 0) | ~np.isfinite(x), x + x, t)
    return _out(out.reshape(a.shape), sc)


def cube(x):
    """x·x·x, two roundings in that order (instead of ``x ** 3``, which is ``pow``: SIMD or libm)."""
    x = np.asarray(x, dtype=np.float64)
    out = x * x * x
    return out


def hypot(x, y):
    """√(x² + y²) with one scaling by a power of two against overflow and underflow; within 1 ulp."""
    x, y = np.broadcast_arrays(np.abs(np.asarray(x, dtype=np.float64)), np.abs(np.asarray(y, dtype=np.float64)))
    scalar = x.ndim == 0
    with np.errstate(all="ignore"):
        big = np.maximum(x, y)
        _, e = np.frexp(np.where(np.isfinite(big) & (big > 0), big, 1.0))
        xs, ys = np.ldexp(x, -e), np.ldexp(y, -e)
        out = np.ldexp(np.sqrt(xs * xs + ys * ys), e)
        out = np.where(np.isinf(x) | np.isinf(y), np.inf, np.where(np.isnan(x) | np.isnan(y), np.nan, out))
    return _out(out, scalar)


# ---------------------------------------------------------------------------------------------
# Scalar paths: the same operations on Python floats (IEEE doubles, each operation rounded once), for the
# one-to-few-element calls of the step (a vectorised call costs ~100 NumPy calls). The tests check that
# both paths give the same bits.

_SMALL = 32  # arrays of at most this many elements go through the scalar path


def _bits(x: float) -> int:
    return _struct.unpack("<Q", _struct.pack("<d", x))[0]


def _float(b: int) -> float:
    return _struct.unpack("<d", _struct.pack("<Q", b))[0]


def _s_hi(x: float) -> float:
    return _float(_bits(x) & 0xFFFFFFFF00000000)


def _s_bexp(x: float) -> int:
    """The 11 exponent bits of a finite float (fdlibm's reading; 0 for zero and subnormals): frexp's exponent
    + 1022 for a normal number, without packing the bits (deviation 121)."""
    if -2.2250738585072014e-308 < x < 2.2250738585072014e-308:
        return 0
    return _math.frexp(x)[1] + 1022


def _s_rem_pio2(x: float) -> tuple[float, float, int]:
    fn = float(round(x * _INVPIO2))
    r = x - fn * _PIO2_1
    w = fn * _PIO2_1T
    y0 = r - w
    ex = _s_bexp(x)
    if ex - _s_bexp(y0) > 16:
        t = r
        w = fn * _PIO2_2
        r = t - w
        w = fn * _PIO2_2T - ((t - r) - w)
        y0 = r - w
        if ex - _s_bexp(y0) > 49:
            t = r
            w = fn * _PIO2_3
            r = t - w
            w = fn * _PIO2_3T - ((t - r) - w)
            y0 = r - w
    y1 = (r - y0) - w
    return y0, y1, int(fn) & 3


def _s_sincos(x: float) -> tuple[float, float]:
    if abs(x) < 7.450580596923828e-09:
        return x, 1.0
    small = abs(x) <= _PIO4
    if small:
        y0, y1, n = x, 0.0, 0
    else:
        y0, y1, n = _s_rem_pio2(x)
    z = y0 * y0
    w = z * z
    r = _S2 + z * (_S3 + z * _S4) + z * w * (_S5 + z * _S6)
    v = z * y0
    if small:
        s = y0 + v * (_S1 + z * r)
    else:
        s = y0 - ((z * (0.5 * y1 - v * r) - y1) - v * _S1)
    rc = z * (_C1 + z * (_C2 + z * _C3)) + w * w * (_C4 + z * (_C5 + z * _C6))
    hz = 0.5 * z
    w1 = 1.0 - hz
    c = w1 + (((1.0 - w1) - hz) + (z * rc - y0 * y1))
    if n == 0:
        return s, c
    if n == 1:
        return c, -s
    if n == 2:
        return -s, -c
    return -c, s


def _s_tan(x: float) -> float:
    if abs(x) < 7.450580596923828e-09:
        return x
    if abs(x) <= _PIO4:
        y0, y1, odd = x, 0.0, 0
    else:
        y0, y1, n = _s_rem_pio2(x)
        odd = n & 1
    big = abs(y0) >= 0.6744
    neg = y0 < 0
    xr, yr = y0, y1
    if big:
        xb, yb = (-y0, -y1) if neg else (y0, y1)
        xr = (_PIO4 - xb) + (_PIO4LO - yb)
        yr = 0.0
    T = _T
    z = xr * xr
    w = z * z
    r = T[1] + w * (T[3] + w * (T[5] + w * (T[7] + w * (T[9] + w * T[11]))))
    v = z * (T[2] + w * (T[4] + w * (T[6] + w * (T[8] + w * (T[10] + w * T[12])))))
    s = z * xr
    r = yr + z * (s * (r + v) + yr) + s * T[0]
    w = xr + r
    if big:
        sgn = 1.0 - 2.0 * odd
        vb = sgn - 2.0 * (xr + (r - w * w / (w + sgn)))
        return -vb if neg else vb
    if odd:
        w0 = _s_hi(w)
        v = r - (w0 - xr)
        a = -1.0 / w
        a0 = _s_hi(a)
        return a0 + a * (1.0 + a0 * w0 + a0 * v)
    return w


def _s_acos_r(z: float) -> float:
    p = z * (_PS[0] + z * (_PS[1] + z * (_PS[2] + z * (_PS[3] + z * (_PS[4] + z * _PS[5])))))
    q = 1.0 + z * (_QS[0] + z * (_QS[1] + z * (_QS[2] + z * _QS[3])))
    return p / q


def _s_acos(x: float) -> float:
    ax = abs(x)
    if ax < 0.5:
        if ax < 6.938893903907228e-18:
            return _PIO2_HI + _PIO2_LO
        return _PIO2_HI - (x - (_PIO2_LO - x * _s_acos_r(x * x)))
    if x == 1.0:
        return 0.0
    if x == -1.0:
        return _PI + 2.0 * _PIO2_LO
    if x < 0:
        zn = (1.0 + x) * 0.5
        sn = _math.sqrt(zn)
        return _PI - 2.0 * (sn + (_s_acos_r(zn) * sn - _PIO2_LO))
    zp = (1.0 - x) * 0.5
    sp = _math.sqrt(zp)
    df = _s_hi(sp)
    c = (zp - df * df) / (sp + df)
    return 2.0 * (df + (_s_acos_r(zp) * sp + c))


def _s_exp(x: float) -> float:
    if abs(x) < 3.725290298461914e-09:
        return 1.0 + x
    k = float(round(x * _INVLN2))
    hi = x - k * _LN2_HI
    lo = k * _LN2_LO
    r = hi - lo
    t = r * r
    c = r - t * (_P1 + t * (_P2 + t * (_P3 + t * (_P4 + t * _P5))))
    y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
    return _math.ldexp(y, int(k))


def _s_expm1(x: float) -> float:
    ax = abs(x)
    if ax < 5.551115123125783e-17:
        return x
    k = 0.0
    c = 0.0
    xr = x
    if ax > 0.5 * 0.6931471805599453:
        k = (1.0 if x > 0 else -1.0) if ax < 1.5 * 0.6931471805599453 else float(round(x * _INVLN2))
        hi = x - k * _LN2_HI
        lo = k * _LN2_LO
        xr = hi - lo
        c = (hi - xr) - lo
    hfx = 0.5 * xr
    hxs = xr * hfx
    r1 = 1.0 + hxs * (_Q1 + hxs * (_Q2 + hxs * (_Q3 + hxs * (_Q4 + hxs * _Q5))))
    t = 3.0 - r1 * hfx
    e = hxs * ((r1 - t) / (6.0 - xr * t))
    ki = int(k)
    if ki == 0:
        return xr - (xr * e - hxs)
    e = xr * (e - c) - c
    e = e - hxs
    if ki == -1:
        return 0.5 * (xr - e) - 0.5
    if ki == 1:
        return -2.0 * (e - (xr + 0.5)) if xr < -0.25 else 1.0 + 2.0 * (xr - e)
    if ki <= -2 or ki > 56:
        return _math.ldexp(1.0 - (e - xr), ki) - 1.0
    two_mk = _math.ldexp(1.0, -ki)
    if ki < 20:
        return _math.ldexp((1.0 - two_mk) - (e - xr), ki)
    return _math.ldexp((xr - (e + two_mk)) + 1.0, ki)


def _s_log(x: float) -> float:
    m, e = _math.frexp(x)
    if m < _SQRT2_2:
        m = 2.0 * m
        e -= 1
    k = float(e)
    f = m - 1.0
    if f == 0.0:
        return k * _LN2_HI + k * _LN2_LO
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    R = z * (_LG[0] + w * (_LG[2] + w * (_LG[4] + w * _LG[6]))) + w * (_LG[1] + w * (_LG[3] + w * _LG[5]))
    if m > 1.3803710937 or m < 0.8759765625:
        hfsq = 0.5 * f * f
        return k * _LN2_HI - ((hfsq - (s * (hfsq + R) + k * _LN2_LO)) - f)
    return k * _LN2_HI - ((s * (f - R) - k * _LN2_LO) - f)


def _scalar_values(a: np.ndarray, lo: float, hi: float) -> "list[float] | None":
    """The elements of ``a`` as Python floats when the scalar path takes it (few elements, all in [lo, hi]; NaN
    fails), else None. ``tolist`` and ``min``/``max`` of a list: a few µs for a few elements (deviation 121)."""
    if a.size > _SMALL or a.size == 0:
        return None
    vals = a.ravel().tolist()
    if lo <= min(vals) and max(vals) <= hi:
        total = sum(vals)  # a NaN makes min and max arbitrary, and the sum NaN
        if total == total:
            return vals
    return None


def _scalar_ok(a: np.ndarray, lo: float, hi: float) -> bool:
    """Whether the scalar path takes ``a``: few elements, all in [lo, hi] (NaN fails)."""
    return _scalar_values(a, lo, hi) is not None


def _scalarised(vector, scalar, lo: float, hi: float):
    def f(x):
        a = np.asarray(x, dtype=np.float64)
        vals = _scalar_values(a, lo, hi)
        if vals is not None:
            if a.ndim == 0:
                return np.float64(scalar(vals[0]))
            return np.array([scalar(v) for v in vals], dtype=np.float64).reshape(a.shape)
        return vector(a)
    f.__name__, f.__doc__ = vector.__name__, vector.__doc__
    f.vector = vector
    return f


_sincos_vector = sincos


def sincos(x):  # noqa: F811 - the scalar path in front of the vector one
    """(sin x, cos x) of one argument reduction."""
    a = np.asarray(x, dtype=np.float64)
    vals = _scalar_values(a, -_MEDIUM, _MEDIUM)
    if vals is not None:
        if a.ndim == 0:
            s, c = _s_sincos(vals[0])
            return np.float64(s), np.float64(c)
        sc = np.array([_s_sincos(v) for v in vals], dtype=np.float64).T.copy()  # (2, M): two contiguous rows
        return sc[0].reshape(a.shape), sc[1].reshape(a.shape)
    return _sincos_vector(a)


sincos.vector = _sincos_vector
tan = _scalarised(tan, _s_tan, -_MEDIUM, _MEDIUM)
acos = _scalarised(acos, _s_acos, -1.0, 1.0)
exp = _scalarised(exp, _s_exp, -708.0, 709.0)  # normal results: ldexp needs no rounding there
expm1 = _scalarised(expm1, _s_expm1, -38.0, 709.0)
log = _scalarised(log, _s_log, 2.2250738585072014e-308, 1.7976931348623157e308)


def _s_cbrt(x: float) -> float:
    b = _bits(x)
    hx = ((b >> 32) & 0x7FFFFFFF) // 3 + _B1
    t = _float((b & (1 << 63)) | (hx << 32))
    r = (t * t) * (t / x)
    t = t * ((_CP[0] + r * (_CP[1] + r * _CP[2])) + ((r * r) * r) * (_CP[3] + r * _CP[4]))
    t = _float((_bits(t) + 0x80000000) & 0xFFFFFFFFC0000000)
    s = t * t
    r = x / s
    w = t + t
    r = (r - t) / (w + r)
    return t + t * r


_cbrt_vector = cbrt


def cbrt(x):  # noqa: F811 - the scalar path in front of the vector one
    """Real cube root, within 1 ulp, the same bits everywhere."""
    a = np.asarray(x, dtype=np.float64)
    if 0 < a.size <= _SMALL:
        vals = a.ravel().tolist()
        if all(2.2250738585072014e-308 <= abs(v) <= 1.7976931348623157e308 for v in vals):
            if a.ndim == 0:
                return np.float64(_s_cbrt(vals[0]))
            return np.array([_s_cbrt(v) for v in vals], dtype=np.float64).reshape(a.shape)
    return _cbrt_vector(a)


cbrt.vector = _cbrt_vector


def _s_atan(x: float) -> float:
    """:func:`_atan` of one finite float: the same operations in the same order."""
    ax = abs(x)
    if ax >= 7.378697629483821e19:  # ≥ 2^66
        return -_ATANHI[3] if x < 0 else _ATANHI[3]
    if ax < 3.725290298461914e-09:  # < 2^-28
        return x
    ident = ax < 0.4375
    if ident:
        xr, i = x, 0
    elif ax < 0.6875:
        xr, i = (2.0 * ax - 1.0) / (2.0 + ax), 0
    elif ax < 1.1875:
        xr, i = (ax - 1.0) / (ax + 1.0), 1
    elif ax < 2.4375:
        xr, i = (ax - 1.5) / (1.0 + 1.5 * ax), 2
    else:
        xr, i = -1.0 / ax, 3
    z = xr * xr
    w = z * z
    A = _AT
    s1 = z * (A[0] + w * (A[2] + w * (A[4] + w * (A[6] + w * (A[8] + w * A[10])))))
    s2 = w * (A[1] + w * (A[3] + w * (A[5] + w * (A[7] + w * A[9]))))
    if ident:
        return xr - xr * (s1 + s2)
    zz = _ATANHI[i] - (xr * (s1 + s2) - _ATANLO[i] - xr)
    return -zz if x < 0 else zz


def _s_atan2(y: float, x: float) -> float:
    """:func:`atan2` of two finite, non-zero floats: the vector path's operations for them, in its order."""
    xneg = x < 0
    k = _math.frexp(y)[1] - _math.frexp(x)[1]
    if k > 60:
        z = _PI_O_2 + 0.5 * _PI_LO
    elif xneg and k < -60:
        z = 0.0
    else:
        z = _s_atan(abs(y / x))
    if y < 0:
        return (z - _PI_LO) - _PI if xneg else -z
    return _PI - (z - _PI_LO) if xneg else z


_atan_vector = atan
atan = _scalarised(atan, _s_atan, -1.7976931348623157e308, 1.7976931348623157e308)
_atan2_vector = atan2


def atan2(y, x):  # noqa: F811 - the scalar path in front of the vector one
    """arctan2(y, x) with fdlibm's (and C99's) special values, within 1 ulp, the same bits everywhere."""
    yb, xb = np.broadcast_arrays(np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64))
    if 0 < yb.size <= _SMALL:
        ys, xs = yb.ravel().tolist(), xb.ravel().tolist()
        # finite and non-zero (the special values stay the vector path's): 0 < |v| < inf, NaN fails
        if all(0.0 < abs(v) < _math.inf for v in ys) and all(0.0 < abs(v) < _math.inf for v in xs):
            if yb.ndim == 0:
                return np.float64(_s_atan2(ys[0], xs[0]))
            return np.array([_s_atan2(a, b) for a, b in zip(ys, xs)], dtype=np.float64).reshape(yb.shape)
    return _atan2_vector(yb, xb)


atan2.vector = _atan2_vector


def dot3(a, b) -> float:
    """a · b of two 3-vectors as (a0 b0 + a1 b1) + a2 b2: ``a @ b`` and ``np.linalg.norm`` of one vector are the
    BLAS's ddot, whose order (and FMAs) depend on the CPU kernel OpenBLAS picks."""
    a0, a1, a2 = (float(v) for v in a)
    b0, b1, b2 = (float(v) for v in b)
    return (a0 * b0 + a1 * b1) + a2 * b2


def norm3(v) -> float:
    """‖v‖ of a 3-vector, √((v0² + v1²) + v2²): the order of ``np.linalg.norm(rows, axis=1)``, no BLAS."""
    return _math.sqrt(dot3(v, v))
