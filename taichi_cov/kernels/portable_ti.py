"""taichi_cov.portable inside kernels: the same algorithms, operation by operation, so a kernel's cos, sin,
tan, acos, exp and log give the NumPy functions' bits, on every machine (issue 34).

Taichi's own ``ti.cos`` etc. call the platform libm (glibc picks an FMA or an SSE2 variant by the CPU,
with other last bits) or CUDA's libdevice. Here every intermediate passes through
:func:`~.exact.opaque` with ``z``, a u64 zero the kernel reads at run time, so fast math can neither
fuse a product into an FMA nor reassociate the polynomials; round-to-integer is the 1.5·2^52 trick
behind a fence (``np.rint``'s round-half-even). f64 only, finite arguments: the callers test non-finite
inputs on the bits. The trigonometric reduction is the three-part Cody–Waite one, exact for
|x| < 1.6e6 (:data:`taichi_cov.portable._MEDIUM`); the kernels' angles are wrapped (yaw) or small
(pitch, roll, half-angles), far below, where the NumPy functions take the same path.
"""
import taichi as ti

from taichi_cov import portable as _P

from .exact import opaque as _o

_MAGIC = 6755399441055744.0  # 1.5·2^52: (t + M) − M rounds t to an integer, half to even, for |t| < 2^51


@ti.func
def _m(a, b, z):
    return _o(a * b, z)


@ti.func
def _a(a, b, z):
    return _o(a + b, z)


@ti.func
def _s(a, b, z):
    return _o(a - b, z)


@ti.func
def _d(a, b, z):
    return _o(a / b, z)


@ti.func
def _biased_exponent(x):
    return ti.cast((ti.bit_cast(x, ti.u64) >> ti.u64(52)) & ti.u64(0x7FF), ti.i32)


@ti.func
def _hi_word(x):
    return ti.bit_cast(ti.bit_cast(x, ti.u64) & ti.u64(0xFFFFFFFF00000000), ti.f64)


@ti.func
def rint(t, z):
    """np.rint for |t| < 2^51."""
    return _s(_a(t, ti.f64(_MAGIC), z), ti.f64(_MAGIC), z)


@ti.func
def _pow2(k):
    """2^k as a float64, for −1022 ≤ k ≤ 1023."""
    return ti.bit_cast(ti.cast(k + 1023, ti.u64) << ti.u64(52), ti.f64)


@ti.func
def _rem_pio2(x, z):
    """(y0, y1, n mod 4) of portable._rem_pio2."""
    fn = rint(_m(x, ti.f64(_P._INVPIO2), z), z)
    r = _s(x, _m(fn, ti.f64(_P._PIO2_1), z), z)
    w = _m(fn, ti.f64(_P._PIO2_1T), z)
    y0 = _s(r, w, z)
    ex = _biased_exponent(x)
    if ex - _biased_exponent(y0) > 16:
        t = r
        w2 = _m(fn, ti.f64(_P._PIO2_2), z)
        r = _s(t, w2, z)
        w = _s(_m(fn, ti.f64(_P._PIO2_2T), z), _s(_s(t, r, z), w2, z), z)
        y0 = _s(r, w, z)
        if ex - _biased_exponent(y0) > 49:
            t = r
            w3 = _m(fn, ti.f64(_P._PIO2_3), z)
            r = _s(t, w3, z)
            w = _s(_m(fn, ti.f64(_P._PIO2_3T), z), _s(_s(t, r, z), w3, z), z)
            y0 = _s(r, w, z)
    y1 = _s(_s(r, y0, z), w, z)
    n = ti.cast(fn, ti.i64) & ti.i64(3)
    return y0, y1, ti.cast(n, ti.i32)


@ti.func
def _ksin(x, y, iy0, z):
    xx = _m(x, x, z)
    w = _m(xx, xx, z)
    r = _a(_a(ti.f64(_P._S2), _m(xx, _a(ti.f64(_P._S3), _m(xx, ti.f64(_P._S4), z), z), z), z),
           _m(_m(xx, w, z), _a(ti.f64(_P._S5), _m(xx, ti.f64(_P._S6), z), z), z), z)
    v = _m(xx, x, z)
    out = ti.f64(0.0)
    if iy0:
        out = _a(x, _m(v, _a(ti.f64(_P._S1), _m(xx, r, z), z), z), z)
    else:
        inner = _s(_m(xx, _s(_m(ti.f64(0.5), y, z), _m(v, r, z), z), z), y, z)
        out = _s(x, _s(inner, _m(v, ti.f64(_P._S1), z), z), z)
    return out


@ti.func
def _kcos(x, y, z):
    xx = _m(x, x, z)
    w = _m(xx, xx, z)
    r = _a(_m(xx, _a(ti.f64(_P._C1), _m(xx, _a(ti.f64(_P._C2), _m(xx, ti.f64(_P._C3), z), z), z), z), z),
           _m(_m(w, w, z), _a(ti.f64(_P._C4), _m(xx, _a(ti.f64(_P._C5), _m(xx, ti.f64(_P._C6), z), z), z), z), z),
           z)
    hz = _m(ti.f64(0.5), xx, z)
    w1 = _s(ti.f64(1.0), hz, z)
    return _a(w1, _a(_s(_s(ti.f64(1.0), w1, z), hz, z), _s(_m(xx, r, z), _m(x, y, z), z), z), z)


@ti.func
def sincos(x, z):
    """(sin x, cos x) as portable.sincos (finite x, |x| < 1.6e6)."""
    ax = ti.abs(x)
    y0, y1, n = x, ti.f64(0.0), 0
    small = ax <= ti.f64(_P._PIO4)
    if not small:
        y0, y1, n = _rem_pio2(x, z)
    s = _ksin(y0, y1, small, z)
    c = _kcos(y0, y1, z)
    sn, cs = s, c
    if n == 1:
        sn, cs = c, -s
    elif n == 2:
        sn, cs = -s, -c
    elif n == 3:
        sn, cs = -c, s
    if ax < ti.f64(7.450580596923828e-09):
        sn, cs = x, ti.f64(1.0)
    return sn, cs


@ti.func
def sin(x, z):
    s, _ = sincos(x, z)
    return s


@ti.func
def cos(x, z):
    _, c = sincos(x, z)
    return c


@ti.func
def tan(x, z):
    """portable.tan (finite x, |x| < 1.6e6)."""
    ax = ti.abs(x)
    y0, y1, n = x, ti.f64(0.0), 0
    if ax > ti.f64(_P._PIO4):
        y0, y1, n = _rem_pio2(x, z)
    odd = n & 1
    T = ti.static(_P._T)
    xr, yr = y0, y1
    big = ti.abs(y0) >= ti.f64(0.6744)
    neg = y0 < 0.0
    if big:
        xb, yb = y0, y1
        if neg:
            xb, yb = -y0, -y1
        xr = _a(_s(ti.f64(_P._PIO4), xb, z), _s(ti.f64(_P._PIO4LO), yb, z), z)
        yr = ti.f64(0.0)
    zz = _m(xr, xr, z)
    w = _m(zz, zz, z)
    r = _a(ti.f64(T[1]), _m(w, _a(ti.f64(T[3]), _m(w, _a(ti.f64(T[5]), _m(w, _a(ti.f64(T[7]), _m(w, _a(
        ti.f64(T[9]), _m(w, ti.f64(T[11]), z), z), z), z), z), z), z), z), z), z)
    v = _m(zz, _a(ti.f64(T[2]), _m(w, _a(ti.f64(T[4]), _m(w, _a(ti.f64(T[6]), _m(w, _a(ti.f64(T[8]), _m(w, _a(
        ti.f64(T[10]), _m(w, ti.f64(T[12]), z), z), z), z), z), z), z), z), z), z), z)
    s = _m(zz, xr, z)
    r = _a(_a(yr, _m(zz, _a(_m(s, _a(r, v, z), z), yr, z), z), z), _m(s, ti.f64(T[0]), z), z)
    w = _a(xr, r, z)
    out = w
    if big:
        sgn = ti.f64(1.0) - ti.f64(2.0) * ti.cast(odd, ti.f64)
        vb = _s(sgn, _m(ti.f64(2.0), _a(xr, _s(r, _d(_m(w, w, z), _a(w, sgn, z), z), z), z), z), z)
        out = -vb if neg else vb
    elif odd == 1:
        w0 = _hi_word(w)
        v2 = _s(r, _s(w0, xr, z), z)
        a = _d(ti.f64(-1.0), w, z)
        a0 = _hi_word(a)
        out = _a(a0, _m(a, _a(_a(ti.f64(1.0), _m(a0, w0, z), z), _m(a0, v2, z), z), z), z)
    if ax < ti.f64(7.450580596923828e-09):
        out = x
    return out


@ti.func
def _acos_r(x, z):
    PS = ti.static(_P._PS)
    QS = ti.static(_P._QS)
    p = _m(x, _a(ti.f64(PS[0]), _m(x, _a(ti.f64(PS[1]), _m(x, _a(ti.f64(PS[2]), _m(x, _a(ti.f64(PS[3]), _m(x, _a(
        ti.f64(PS[4]), _m(x, ti.f64(PS[5]), z), z), z), z), z), z), z), z), z), z), z)
    q = _a(ti.f64(1.0), _m(x, _a(ti.f64(QS[0]), _m(x, _a(ti.f64(QS[1]), _m(x, _a(ti.f64(QS[2]), _m(
        x, ti.f64(QS[3]), z), z), z), z), z), z), z), z)
    return _d(p, q, z)


@ti.func
def acos(x, z):
    """portable.acos for −1 ≤ x ≤ 1 (the callers clip)."""
    ax = ti.abs(x)
    out = ti.f64(0.0)
    if ax < 0.5:
        if ax < ti.f64(6.938893903907228e-18):
            out = _a(ti.f64(_P._PIO2_HI), ti.f64(_P._PIO2_LO), z)
        else:
            out = _s(ti.f64(_P._PIO2_HI), _s(x, _s(ti.f64(_P._PIO2_LO), _m(x, _acos_r(_m(x, x, z), z), z), z), z), z)
    elif x < 0.0:
        zn = _m(_a(ti.f64(1.0), x, z), ti.f64(0.5), z)
        sn = _o(ti.sqrt(zn), z)
        out = _s(ti.f64(_P._PI), _m(ti.f64(2.0), _a(sn, _s(_m(_acos_r(zn, z), sn, z), ti.f64(_P._PIO2_LO), z), z),
                                    z), z)
    else:
        zp = _m(_s(ti.f64(1.0), x, z), ti.f64(0.5), z)
        sp = _o(ti.sqrt(zp), z)
        df = _hi_word(sp)
        c = _d(_s(zp, _m(df, df, z), z), _a(sp, df, z), z)
        out = _m(ti.f64(2.0), _a(df, _a(_m(_acos_r(zp, z), sp, z), c, z), z), z)
    if x == 1.0:
        out = ti.f64(0.0)
    elif x == -1.0:
        out = _a(ti.f64(_P._PI), _m(ti.f64(2.0), ti.f64(_P._PIO2_LO), z), z)
    return out


@ti.func
def _scale(y, k, z):
    """y·2^k with one rounding, as np.ldexp (k ≥ −1075)."""
    out = y
    if k > 1023:
        out = _m(_m(y, _pow2(1023), z), _pow2(k - 1023), z)
    elif k < -1021:
        out = _m(_m(y, _pow2(k + 1000), z), _pow2(-1000), z)
    else:
        out = _m(y, _pow2(k), z)
    return out


@ti.func
def exp(x, z):
    """portable.exp for finite x (−inf gives 0 through the clip)."""
    xs = ti.min(ti.max(x, ti.f64(-746.0)), ti.f64(710.0))
    k = rint(_m(xs, ti.f64(_P._INVLN2), z), z)
    hi = _s(xs, _m(k, ti.f64(_P._LN2_HI), z), z)
    lo = _m(k, ti.f64(_P._LN2_LO), z)
    r = _s(hi, lo, z)
    t = _m(r, r, z)
    poly = _a(ti.f64(_P._P1), _m(t, _a(ti.f64(_P._P2), _m(t, _a(ti.f64(_P._P3), _m(t, _a(ti.f64(_P._P4), _m(
        t, ti.f64(_P._P5), z), z), z), z), z), z), z), z)
    c = _s(r, _m(t, poly, z), z)
    y = _s(ti.f64(1.0), _s(_s(lo, _d(_m(r, c, z), _s(ti.f64(2.0), c, z), z), z), hi, z), z)
    out = _scale(y, ti.cast(k, ti.i32), z)
    if ti.abs(xs) < ti.f64(3.725290298461914e-09):
        out = _a(ti.f64(1.0), xs, z)
    if x > ti.f64(_P._EXP_MAX):
        out = ti.bit_cast(ti.u64(0x7FF0000000000000), ti.f64)
    elif x < ti.f64(_P._EXP_MIN):
        out = ti.f64(0.0)
    return out


@ti.func
def log(x, z):
    """portable.log for finite x > 0."""
    xs = x
    e0 = 0
    if _biased_exponent(x) == 0:  # subnormal: scale by 2^54 first (frexp's exponent)
        xs = _m(x, ti.f64(18014398509481984.0), z)
        e0 = -54
    bits = ti.bit_cast(xs, ti.u64)
    e = _biased_exponent(xs) - 1022 + e0
    m = ti.bit_cast((bits & ti.u64(0x800FFFFFFFFFFFFF)) | ti.u64(0x3FE0000000000000), ti.f64)  # [0.5, 1)
    if m < ti.f64(_P._SQRT2_2):
        m = _m(ti.f64(2.0), m, z)
        e -= 1
    k = ti.cast(e, ti.f64)
    f = _s(m, ti.f64(1.0), z)
    s = _d(f, _a(ti.f64(2.0), f, z), z)
    zz = _m(s, s, z)
    w = _m(zz, zz, z)
    LG = ti.static(_P._LG)
    t1 = _m(w, _a(ti.f64(LG[1]), _m(w, _a(ti.f64(LG[3]), _m(w, ti.f64(LG[5]), z), z), z), z), z)
    t2 = _m(zz, _a(ti.f64(LG[0]), _m(w, _a(ti.f64(LG[2]), _m(w, _a(ti.f64(LG[4]), _m(w, ti.f64(LG[6]), z), z),
                                                               z), z), z), z), z)
    R = _a(t2, t1, z)
    out = ti.f64(0.0)
    khi = _m(k, ti.f64(_P._LN2_HI), z)
    klo = _m(k, ti.f64(_P._LN2_LO), z)
    if f == 0.0:
        out = _a(khi, klo, z)
    elif m > ti.f64(1.3803710937) or m < ti.f64(0.8759765625):
        hfsq = _m(_m(ti.f64(0.5), f, z), f, z)
        out = _s(khi, _s(_s(hfsq, _a(_m(s, _a(hfsq, R, z), z), klo, z), z), f, z), z)
    else:
        out = _s(khi, _s(_s(_m(s, _s(f, R, z), z), klo, z), f, z), z)
    return out


@ti.func
def cube(x, z):
    """portable.cube: (x·x)·x."""
    return _m(_m(x, x, z), x, z)
