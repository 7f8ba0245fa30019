"""geometry.portable inside kernels: the same algorithms, operation by operation, so a kernel's cos, sin,
tan, acos, exp and log give the NumPy functions' bits, on every machine (issue 34).

Taichi's own ``ti.cos`` etc. call the platform libm (glibc picks an FMA or an SSE2 variant by the CPU,
with other last bits) or CUDA's libdevice. Here every intermediate passes through
:func:`~.exact.opaque` with ``z``, a u64 zero the kernel reads at run time, so fast math can neither
fuse a product into an FMA nor reassociate the polynomials; round-to-integer is the 1.5·2^52 trick
behind a fence (``np.rint``'s round-half-even). f64 only, finite arguments: the callers test non-finite
inputs on the bits. The trigonometric reduction is the three-part Cody–Waite one, exact for
|x| < 1.6e6 (:data:`geometry.portable._MEDIUM`); the kernels' angles are wrapped (yaw) or small
(pitch, roll, half-angles), far below, where the NumPy functions take the same path.
"""
import warnings

import taichi as ti
from taichi.lang.expr import Expr
from taichi.lang.impl import expr_init

from geometry import portable as _P

_MAGIC = 6755399441055744.0  # 1.5·2^52: (t + M) − M rounds t to an integer, half to even, for |t| < 2^51

# The straight-line helpers below are plain Python functions that build the expressions when a kernel is
# compiled: Taichi's AST transformer (slow for thousands of nested @ti.func calls) does not walk them.
warnings.filterwarnings("ignore", message=r'.*Calling non-taichi function "(_pt\.\w+|_\w+)"',
                        category=SyntaxWarning)


def _c(v):
    """An f64 constant (a bare Python float in a kernel would be an f32 one)."""
    return Expr(v, dtype=ti.f64)


def _u(v):
    return Expr(v, dtype=ti.u64)


def _v(e):
    """e held in a kernel variable: a Python name bound to an expression would copy the expression's whole tree
    into every use."""
    return expr_init(e)


def _f(x, z):
    """exact.opaque inline: x's bits OR the run-time zero z, in a variable."""
    return _v(ti.bit_cast(ti.bit_cast(x, ti.u64) | z, ti.f64))


def _m(a, b, z):
    return _f(a * b, z)


def _a(a, b, z):
    return _f(a + b, z)


def _s(a, b, z):
    return _f(a - b, z)


def _d(a, b, z):
    return _f(a / b, z)


def _biased_exponent(x):
    return _v(ti.cast((ti.bit_cast(x, ti.u64) >> _u(52)) & _u(0x7FF), ti.i32))


def _hi_word(x):
    return _v(ti.bit_cast(ti.bit_cast(x, ti.u64) & _u(0xFFFFFFFF00000000), ti.f64))


def rint(t, z):
    """np.rint for |t| < 2^51."""
    return _s(_a(t, _c(_MAGIC), z), _c(_MAGIC), z)


def _pow2(k):
    """2^k as a float64, for −1022 ≤ k ≤ 1023."""
    return ti.bit_cast(ti.cast(k + 1023, ti.u64) << _u(52), ti.f64)


def _sel(c, a, b):
    return _v(ti.select(c, a, b))


def _rem_pio2(x, z):
    """(y0, y1, n mod 4) of portable._rem_pio2: every round computed, the used one selected (as np.where)."""
    fn = rint(_m(x, _c(_P._INVPIO2), z), z)
    r = _s(x, _m(fn, _c(_P._PIO2_1), z), z)
    w = _m(fn, _c(_P._PIO2_1T), z)
    y0 = _s(r, w, z)
    ex = _biased_exponent(x)
    second = ex - _biased_exponent(y0) > 16
    t = r
    w2 = _m(fn, _c(_P._PIO2_2), z)
    r2 = _s(t, w2, z)
    w2 = _s(_m(fn, _c(_P._PIO2_2T), z), _s(_s(t, r2, z), w2, z), z)
    r, w = _sel(second, r2, r), _sel(second, w2, w)
    y0 = _s(r, w, z)
    third = second & (ex - _biased_exponent(y0) > 49)
    t = r
    w3 = _m(fn, _c(_P._PIO2_3), z)
    r3 = _s(t, w3, z)
    w3 = _s(_m(fn, _c(_P._PIO2_3T), z), _s(_s(t, r3, z), w3, z), z)
    r, w = _sel(third, r3, r), _sel(third, w3, w)
    y0 = _s(r, w, z)
    y1 = _s(_s(r, y0, z), w, z)
    n = ti.cast(ti.cast(fn, ti.i64) & Expr(3, dtype=ti.i64), ti.i32)
    return y0, y1, n


def _ksin_parts(x, z):
    xx = _m(x, x, z)
    w = _m(xx, xx, z)
    r = _a(_a(_c(_P._S2), _m(xx, _a(_c(_P._S3), _m(xx, _c(_P._S4), z), z), z), z),
           _m(_m(xx, w, z), _a(_c(_P._S5), _m(xx, _c(_P._S6), z), z), z), z)
    return xx, r, _m(xx, x, z)


def _ksin0(x, z):
    """__kernel_sin with y = 0 (|x| ≤ π/4 unreduced)."""
    xx, r, v = _ksin_parts(x, z)
    return _a(x, _m(v, _a(_c(_P._S1), _m(xx, r, z), z), z), z)


def _ksin1(x, y, z):
    """__kernel_sin with a tail y."""
    xx, r, v = _ksin_parts(x, z)
    inner = _s(_m(xx, _s(_m(_c(0.5), y, z), _m(v, r, z), z), z), y, z)
    return _s(x, _s(inner, _m(v, _c(_P._S1), z), z), z)


def _kcos(x, y, z):
    xx = _m(x, x, z)
    w = _m(xx, xx, z)
    r = _a(_m(xx, _a(_c(_P._C1), _m(xx, _a(_c(_P._C2), _m(xx, _c(_P._C3), z), z), z), z), z),
           _m(_m(w, w, z), _a(_c(_P._C4), _m(xx, _a(_c(_P._C5), _m(xx, _c(_P._C6), z), z), z), z), z),
           z)
    hz = _m(_c(0.5), xx, z)
    w1 = _s(_c(1.0), hz, z)
    return _a(w1, _a(_s(_s(_c(1.0), w1, z), hz, z), _s(_m(xx, r, z), _m(x, y, z), z), z), z)


def _reduced(x, z):
    """(y0, y1, n, small) with |x| ≤ π/4 left as it is."""
    small = ti.abs(x) <= _c(_P._PIO4)
    y0, y1, n = _rem_pio2(x, z)
    return _sel(small, x, y0), _sel(small, _c(0.0), y1), _sel(small, 0, n), small


def sincos(x, z):
    """(sin x, cos x) as portable.sincos (finite x, |x| < 1.6e6)."""
    x, z = _v(x), _v(z)
    y0, y1, n, small = _reduced(x, z)
    s = _sel(small, _ksin0(y0, z), _ksin1(y0, y1, z))
    c = _kcos(y0, y1, z)
    sn = _sel(n == 0, s, _sel(n == 1, c, _sel(n == 2, -s, -c)))
    cs = _sel(n == 0, c, _sel(n == 1, -s, _sel(n == 2, -c, s)))
    tiny = ti.abs(x) < _c(7.450580596923828e-09)
    return _sel(tiny, x, sn), _sel(tiny, _c(1.0), cs)


def sin(x, z):
    return sincos(x, z)[0]


def cos(x, z):
    return sincos(x, z)[1]


def tan(x, z):
    """portable.tan (finite x, |x| < 1.6e6)."""
    x, z = _v(x), _v(z)
    y0, y1, n, _ = _reduced(x, z)
    odd = n & 1
    T = _P._T
    big = ti.abs(y0) >= _c(0.6744)
    neg = y0 < _c(0.0)
    xb, yb = _sel(neg, -y0, y0), _sel(neg, -y1, y1)
    xr = _sel(big, _a(_s(_c(_P._PIO4), xb, z), _s(_c(_P._PIO4LO), yb, z), z), y0)
    yr = _sel(big, _c(0.0), y1)
    zz = _m(xr, xr, z)
    w = _m(zz, zz, z)
    r = _a(_c(T[1]), _m(w, _a(_c(T[3]), _m(w, _a(_c(T[5]), _m(w, _a(_c(T[7]), _m(w, _a(
        _c(T[9]), _m(w, _c(T[11]), z), z), z), z), z), z), z), z), z), z)
    v = _m(zz, _a(_c(T[2]), _m(w, _a(_c(T[4]), _m(w, _a(_c(T[6]), _m(w, _a(_c(T[8]), _m(w, _a(
        _c(T[10]), _m(w, _c(T[12]), z), z), z), z), z), z), z), z), z), z), z)
    s = _m(zz, xr, z)
    r = _a(_a(yr, _m(zz, _a(_m(s, _a(r, v, z), z), yr, z), z), z), _m(s, _c(T[0]), z), z)
    w = _a(xr, r, z)
    sgn = _c(1.0) - _c(2.0) * ti.cast(odd, ti.f64)
    vb = _s(sgn, _m(_c(2.0), _a(xr, _s(r, _d(_m(w, w, z), _a(w, sgn, z), z), z), z), z), z)
    vb = _sel(neg, -vb, vb)
    w0 = _hi_word(w)
    v2 = _s(r, _s(w0, xr, z), z)
    a = _d(_c(-1.0), w, z)
    a0 = _hi_word(a)
    inv = _a(a0, _m(a, _a(_a(_c(1.0), _m(a0, w0, z), z), _m(a0, v2, z), z), z), z)
    out = _sel(big, vb, _sel(odd == 1, inv, w))
    return _sel(ti.abs(x) < _c(7.450580596923828e-09), x, out)


def _acos_r(x, z):
    PS = ti.static(_P._PS)
    QS = ti.static(_P._QS)
    p = _m(x, _a(_c(PS[0]), _m(x, _a(_c(PS[1]), _m(x, _a(_c(PS[2]), _m(x, _a(_c(PS[3]), _m(x, _a(
        _c(PS[4]), _m(x, _c(PS[5]), z), z), z), z), z), z), z), z), z), z), z)
    q = _a(_c(1.0), _m(x, _a(_c(QS[0]), _m(x, _a(_c(QS[1]), _m(x, _a(_c(QS[2]), _m(
        x, _c(QS[3]), z), z), z), z), z), z), z), z)
    return _d(p, q, z)


def _acos_mid(x, z):
    out = _s(_c(_P._PIO2_HI), _s(x, _s(_c(_P._PIO2_LO), _m(x, _acos_r(_m(x, x, z), z), z), z), z), z)
    return _sel(ti.abs(x) < _c(6.938893903907228e-18), _a(_c(_P._PIO2_HI), _c(_P._PIO2_LO), z), out)


def _acos_neg(x, z):
    zn = _m(_a(_c(1.0), x, z), _c(0.5), z)
    sn = _f(ti.sqrt(zn), z)
    out = _s(_c(_P._PI), _m(_c(2.0), _a(sn, _s(_m(_acos_r(zn, z), sn, z), _c(_P._PIO2_LO), z), z), z), z)
    return _sel(x == _c(-1.0), _a(_c(_P._PI), _m(_c(2.0), _c(_P._PIO2_LO), z), z), out)


def _acos_pos(x, z):
    zp = _m(_s(_c(1.0), x, z), _c(0.5), z)
    sp = _f(ti.sqrt(zp), z)
    df = _hi_word(sp)
    c = _d(_s(zp, _m(df, df, z), z), _a(sp, df, z), z)
    out = _m(_c(2.0), _a(df, _a(_m(_acos_r(zp, z), sp, z), c, z), z), z)
    return _sel(x == _c(1.0), _c(0.0), out)


@ti.func
def acos(x, z):
    """portable.acos for −1 ≤ x ≤ 1 (the callers clip); one branch evaluated (the footprint calls it per voxel)."""
    x, z = _v(x), _v(z)
    out = _c(0.0)
    if ti.abs(x) < 0.5:
        out = _acos_mid(x, z)
    elif x < 0.0:
        out = _acos_neg(x, z)
    else:
        out = _acos_pos(x, z)
    return out


def _scale(y, k, z):
    """y·2^k with one rounding, as np.ldexp (−1075 ≤ k ≤ 1024)."""
    kb = _sel(k > 1023, 1023, _sel(k < -1021, k + 1000, k))
    ka = _sel(k > 1023, k - 1023, _sel(k < -1021, -1000, 0))
    return _m(_m(y, _pow2(kb), z), _pow2(ka), z)


def exp(x, z):
    """portable.exp for finite x."""
    x, z = _v(x), _v(z)
    xs = ti.min(ti.max(x, _c(-746.0)), _c(710.0))
    k = rint(_m(xs, _c(_P._INVLN2), z), z)
    hi = _s(xs, _m(k, _c(_P._LN2_HI), z), z)
    lo = _m(k, _c(_P._LN2_LO), z)
    r = _s(hi, lo, z)
    t = _m(r, r, z)
    poly = _a(_c(_P._P1), _m(t, _a(_c(_P._P2), _m(t, _a(_c(_P._P3), _m(t, _a(_c(_P._P4), _m(
        t, _c(_P._P5), z), z), z), z), z), z), z), z)
    c = _s(r, _m(t, poly, z), z)
    y = _s(_c(1.0), _s(_s(lo, _d(_m(r, c, z), _s(_c(2.0), c, z), z), z), hi, z), z)
    out = _scale(y, ti.cast(k, ti.i32), z)
    out = _sel(ti.abs(xs) < _c(3.725290298461914e-09), _a(_c(1.0), xs, z), out)
    inf = ti.bit_cast(_u(0x7FF0000000000000), ti.f64)
    return _sel(x > _c(_P._EXP_MAX), inf, _sel(x < _c(_P._EXP_MIN), _c(0.0), out))


def log(x, z):
    """portable.log for finite x > 0."""
    x, z = _v(x), _v(z)
    sub = _biased_exponent(x) == 0  # subnormal: scale by 2^54 first (frexp's exponent)
    xs = _sel(sub, _m(x, _c(18014398509481984.0), z), x)
    bits = ti.bit_cast(xs, ti.u64)
    e = _biased_exponent(xs) - 1022 - _sel(sub, 54, 0)
    m = ti.bit_cast((bits & _u(0x800FFFFFFFFFFFFF)) | _u(0x3FE0000000000000), ti.f64)  # [0.5, 1)
    low = m < _c(_P._SQRT2_2)
    m = _sel(low, _m(_c(2.0), m, z), m)
    k = ti.cast(e - _sel(low, 1, 0), ti.f64)
    f = _s(m, _c(1.0), z)
    s = _d(f, _a(_c(2.0), f, z), z)
    zz = _m(s, s, z)
    w = _m(zz, zz, z)
    LG = _P._LG
    t1 = _m(w, _a(_c(LG[1]), _m(w, _a(_c(LG[3]), _m(w, _c(LG[5]), z), z), z), z), z)
    t2 = _m(zz, _a(_c(LG[0]), _m(w, _a(_c(LG[2]), _m(w, _a(_c(LG[4]), _m(w, _c(LG[6]), z), z),
                                                         z), z), z), z), z)
    R = _a(t2, t1, z)
    khi = _m(k, _c(_P._LN2_HI), z)
    klo = _m(k, _c(_P._LN2_LO), z)
    hfsq = _m(_m(_c(0.5), f, z), f, z)
    with_h = _s(khi, _s(_s(hfsq, _a(_m(s, _a(hfsq, R, z), z), klo, z), z), f, z), z)
    without = _s(khi, _s(_s(_m(s, _s(f, R, z), z), klo, z), f, z), z)
    use_h = (m > _c(1.3803710937)) | (m < _c(0.8759765625))
    return _sel(f == _c(0.0), _a(khi, klo, z), _sel(use_h, with_h, without))


def cube(x, z):
    """portable.cube: (x·x)·x."""
    x, z = _v(x), _v(z)
    return _m(_m(x, x, z), x, z)


def _traced_inline(namespace: dict) -> None:
    """Mark this module's plain helpers as traced inline: Taichi's AST transformer warns (a SyntaxWarning,
    an error under ``-W error`` or a caller's ``warnings.simplefilter("error")``) at every call of a plain
    Python function inside a kernel, except those of a module under ``taichi.``. These helpers are meant to
    be traced that way (straight-line operations on Taichi expressions: fast compiles, deviation 108), so
    they carry such a module name; nothing else reads it."""
    for name, f in list(namespace.items()):
        if callable(f) and getattr(f, "__module__", None) == __name__ and not name.startswith("_traced"):
            f.__module__ = "taichi.inline." + __name__


_traced_inline(globals())
