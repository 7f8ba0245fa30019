"""geometry.portable: within 1 ulp of NumPy (and of a high-precision reference) on random inputs over
the ranges the decision path uses and beyond, C99's special values, and the same bits whatever SIMD code
NumPy runs (issue 34)."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from geometry import portable as P

RNG = np.random.default_rng(34)
N = 100_000


def ulps(a, b) -> np.ndarray:
    """Distance in units in the last place between float64 arrays (0 for two NaNs)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ia, ib = a.view(np.int64), b.view(np.int64)
    ia = np.where(ia < 0, np.int64(-2 ** 63) - ia, ia)
    ib = np.where(ib < 0, np.int64(-2 ** 63) - ib, ib)
    return np.where(np.isnan(a) & np.isnan(b), 0, np.abs(ia - ib))


def _signs(n: int) -> np.ndarray:
    return RNG.choice([-1.0, 1.0], n)


CASES = {
    "sin": (P.sin, np.sin, [RNG.uniform(-4, 4, N), RNG.uniform(-100, 100, N), RNG.uniform(-1e6, 1e6, N),
                            np.exp(RNG.uniform(-40, 50, N)) * _signs(N)]),
    "cos": (P.cos, np.cos, [RNG.uniform(-4, 4, N), RNG.uniform(-100, 100, N), RNG.uniform(-1e6, 1e6, N),
                            np.exp(RNG.uniform(-40, 50, N)) * _signs(N)]),
    "tan": (P.tan, np.tan, [RNG.uniform(-1.6, 1.6, N), RNG.uniform(-100, 100, N), RNG.uniform(-1e6, 1e6, N)]),
    "atan": (P.atan, np.arctan, [np.exp(RNG.uniform(-40, 40, N)) * _signs(N), RNG.uniform(-3, 3, N)]),
    "acos": (P.acos, np.arccos, [RNG.uniform(-1, 1, N), 1 - np.exp(RNG.uniform(-40, 0, N)),
                                 np.exp(RNG.uniform(-40, 0, N)) - 1]),
    "exp": (P.exp, np.exp, [RNG.uniform(-745, 709.7, N), RNG.uniform(-2, 2, N), RNG.uniform(-1e-6, 1e-6, N)]),
    "expm1": (P.expm1, np.expm1, [RNG.uniform(-40, 709, N), RNG.uniform(-1, 1, N),
                                  np.exp(RNG.uniform(-60, 0, N)) * _signs(N)]),
    "log": (P.log, np.log, [np.exp(RNG.uniform(-744, 709, N)), RNG.uniform(0.5, 2.0, N),
                            1 + RNG.uniform(-1e-6, 1e-6, N)]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_within_one_ulp_of_numpy(name):
    mine, ref, inputs = CASES[name]
    for x in inputs:
        d = ulps(mine(x), ref(x))
        assert d.max() <= 1, (name, x[np.argmax(d)], d.max())


def test_atan2_and_hypot_within_one_ulp_of_numpy():
    for scale in (1e-3, 1.0, 50.0, 1e200):
        y, x = RNG.normal(0, scale, N), RNG.normal(0, scale, N)
        assert ulps(P.atan2(y, x), np.arctan2(y, x)).max() <= 1
        assert ulps(P.hypot(y, x), np.hypot(y, x)).max() <= 1


def test_cbrt_within_one_ulp_of_long_double():
    """NumPy's (glibc's) float64 cbrt is itself up to 3 ulp off; the reference is the long-double cbrt."""
    x = np.exp(RNG.uniform(-700, 700, N)) * _signs(N)
    if np.finfo(np.longdouble).nmant <= 52:
        pytest.skip("no extended long double here")
    ref = np.cbrt(x.astype(np.longdouble)).astype(np.float64)
    assert ulps(P.cbrt(x), ref).max() <= 1


def test_cube_is_two_products():
    x = RNG.uniform(-10, 10, 1000)
    assert np.array_equal(P.cube(x), (x * x) * x)


def test_spot_checks_against_mpmath():
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.prec = 160
    fns = {"sin": (P.sin, mpmath.sin, RNG.uniform(-10, 10, 300)), "cos": (P.cos, mpmath.cos, RNG.uniform(-10, 10, 300)),
           "tan": (P.tan, mpmath.tan, RNG.uniform(-1.5, 1.5, 300)), "atan": (P.atan, mpmath.atan, RNG.normal(0, 3, 300)),
           "acos": (P.acos, mpmath.acos, RNG.uniform(-1, 1, 300)), "exp": (P.exp, mpmath.exp, RNG.uniform(-700, 700, 300)),
           "expm1": (P.expm1, mpmath.expm1, RNG.uniform(-3, 3, 300)),
           "log": (P.log, mpmath.log, np.exp(RNG.uniform(-700, 700, 300))),
           "cbrt": (P.cbrt, mpmath.cbrt, np.exp(RNG.uniform(-700, 700, 300))),
           "sin_huge": (P.sin, mpmath.sin, np.array([1e22, 2.0 ** 1000, 1.7e308, 6.0e6, -3.3e15]))}
    for name, (mine, exact, xs) in fns.items():
        for v in xs:
            ref = exact(mpmath.mpf(float(v)))
            ulp = mpmath.mpf(2) ** (mpmath.floor(mpmath.log(abs(ref), 2)) - 52)  # not np.spacing: FTZ (below)
            err = abs(mpmath.mpf(float(mine(v))) - ref) / ulp
            assert err < 1.0, (name, v, float(err))


SPECIAL = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, -1.0, 5e-324, 1e-310, -1e-310, 1e300, -1e300,
                    2.0 ** -30, np.pi / 2, np.pi, 710.0, -746.0, 1e22])


def _flushes_subnormals() -> bool:
    """Whether this thread flushes subnormals to zero (FTZ/DAZ): Taichi's start-up sets them on x86-64, so a
    test process that has started Taichi computes 0 for them, NumPy's libm calls as well as the basic operations."""
    tiny = np.array([5e-324])
    return bool((tiny * 1.0)[0] == 0.0 or np.spacing(np.float64(1e-310)) == 0.0)


@pytest.mark.parametrize("name", ["sin", "cos", "tan", "atan", "acos", "exp", "expm1", "log"])
def test_special_values_are_numpys(name):
    mine, ref, _ = CASES[name]
    special = SPECIAL[np.abs(SPECIAL) >= 2.2250738585072014e-308] if _flushes_subnormals() else SPECIAL
    with np.errstate(all="ignore"):
        got, want = mine(special), ref(special)
    assert ulps(got, want).max() <= 1
    same_sign = np.signbit(got) == np.signbit(want)
    assert same_sign[~np.isnan(want)].all()
    assert np.array_equal(np.isnan(got), np.isnan(want))


def test_atan2_special_values_are_numpys():
    s = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, -1.0, 1e-300, 1e300])
    y, x = np.meshgrid(s, s)
    got, want = P.atan2(y, x), np.arctan2(y, x)
    assert ulps(got, want).max() <= 1
    ok = ~np.isnan(want)
    assert (np.signbit(got) == np.signbit(want))[ok].all()


def test_scalars_in_scalars_out():
    assert isinstance(P.exp(1.0), np.float64) and P.sin(np.float64(0.5)).shape == ()
    assert P.atan2(1.0, 2.0).shape == () and P.sin([[0.1, 0.2]]).shape == (1, 2)


FINGERPRINT = """
import hashlib, numpy as np
from geometry import portable as P
rng = np.random.default_rng(7)
x = rng.uniform(-50, 50, 20000)
h = hashlib.sha256()
for a in (P.sin(x), P.cos(x), P.tan(x), P.atan2(x, x[::-1]), P.acos(x / 50), P.exp(x), P.expm1(x / 10),
          P.log(np.abs(x)), P.cbrt(x), P.hypot(x, x[::-1])):
    h.update(np.ascontiguousarray(a).tobytes())
print(h.hexdigest())
"""

#: the bits of FINGERPRINT's outputs: the same on every IEEE-754 machine (recorded on an AMD EPYC, glibc libm)
FINGERPRINT_SHA256 = "1851a639e20c2b4b0ce96c857439e3fd36e44433cccbcc6ebccea27e80a804d2"


def _fingerprint(env_extra: dict) -> str:
    env = {**os.environ, **env_extra}
    out = subprocess.run([sys.executable, "-c", FINGERPRINT], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def disableable_features() -> list[str]:
    """The CPU features NumPy dispatches to on this machine beyond its baseline (what NPY_DISABLE_CPU_FEATURES
    may switch off)."""
    from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f) and f not in __cpu_baseline__]


def test_the_bits_do_not_depend_on_numpys_simd_code():
    feats = disableable_features()
    if not feats:
        pytest.skip("NumPy dispatches to no CPU feature beyond its baseline here")
    plain = _fingerprint({})
    assert _fingerprint({"NPY_DISABLE_CPU_FEATURES": " ".join(feats)}) == plain
    if FINGERPRINT_SHA256 is not None:
        assert plain == FINGERPRINT_SHA256


@pytest.mark.parametrize("name", ["sincos", "tan", "acos", "exp", "expm1", "log", "cbrt", "atan"])
def test_the_scalar_path_gives_the_vector_paths_bits(name):
    """Calls of at most portable._SMALL elements run on Python floats: the same operations, the same bits."""
    f = getattr(P, name)
    xs = {"sincos": np.concatenate([RNG.uniform(-4, 4, 3000), RNG.uniform(-1e6, 1e6, 3000)]),
          "tan": np.concatenate([RNG.uniform(-4, 4, 3000), RNG.uniform(-1e6, 1e6, 3000)]),
          "acos": np.concatenate([RNG.uniform(-1, 1, 3000), [-1.0, 1.0, 0.0, 0.5, -0.5]]),
          "exp": RNG.uniform(-708, 709, 5000), "expm1": np.concatenate([RNG.uniform(-38, 50, 3000),
                                                                        RNG.uniform(-1, 1, 3000)]),
          "log": np.exp(RNG.uniform(-700, 700, 5000)),
          "cbrt": np.exp(RNG.uniform(-700, 700, 5000)) * _signs(5000),
          "atan": np.concatenate([np.exp(RNG.uniform(-60, 60, 3000)) * _signs(3000), RNG.uniform(-3, 3, 3000),
                                  [0.4375, 0.6875, 1.1875, 2.4375, -0.4375, 2.0 ** -28, 2.0 ** 66, 0.0, -0.0]])}[name]
    vec = f.vector(xs)
    one = [f(float(v)) for v in xs[:2000]]
    if name == "sincos":
        assert np.array_equal(np.array([o[0] for o in one]), vec[0][:2000])
        assert np.array_equal(np.array([o[1] for o in one]), vec[1][:2000])
    else:
        assert np.array_equal(np.array(one), vec[:2000])
        assert np.array_equal(f(xs[:P._SMALL]), vec[:P._SMALL])


def test_the_scalar_path_of_atan2_gives_the_vector_paths_bits():
    """Deviation 121: atan2 of at most portable._SMALL finite, non-zero pairs runs on Python floats, with the
    vector path's bits in every quadrant, at the |k| > 60 exponent gaps and for subnormal quotients."""
    m = 6000
    y = np.exp(RNG.uniform(-50, 50, m)) * _signs(m)
    x = np.exp(RNG.uniform(-50, 50, m)) * _signs(m)
    y[:200] = RNG.uniform(-3, 3, 200)
    x[:200] = RNG.uniform(-3, 3, 200)
    y[200:300], x[200:300] = 1e300 * _signs(100), 1e-300 * _signs(100)  # k > 60
    y[300:400], x[300:400] = 1e-300 * _signs(100), 1e300 * _signs(100)  # k < -60, both signs of x
    y[400:410], x[400:410] = 5e-324 * _signs(10), 3.0 * _signs(10)  # a subnormal y
    vec = P.atan2.vector(y, x)
    one = np.array([P.atan2(float(a), float(b)) for a, b in zip(y, x)])
    assert np.array_equal(one, vec)
    for k in range(0, 600, P._SMALL):
        assert np.array_equal(P.atan2(y[k:k + P._SMALL], x[k:k + P._SMALL]), vec[k:k + P._SMALL])
    specials = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, -1.0])
    yy, xx = np.meshgrid(specials, specials)
    assert np.array_equal(P.atan2(yy, xx), P.atan2.vector(yy, xx), equal_nan=True)  # (the vector path's)
