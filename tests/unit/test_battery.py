"""§2.2 battery model: discharge curves, CSV traces, packs and the waiting period."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from taichi_cov.protocol.battery import (
    PAPER_LIFESPANS, PAPER_T_STAR, Battery, BatteryPack, DischargeCurve, LipoCurve, TraceCurve, TraceFileError,
    waiting_period,
)


@pytest.mark.parametrize("T", [1.0, 238.0, 563.0, 743.0, 786.0, 1e4])
def test_lipo_curve_starts_at_v0_and_hits_cutoff_exactly_at_the_lifespan(T):
    c = LipoCurve()
    assert c.voltage(0.0, T) == 12.6
    assert c.voltage(T, T) == 10.0
    t = np.linspace(0.0, T, 4001)
    v = c.voltage(t, T)
    assert np.all(np.diff(v) <= 1e-12)
    assert np.all(v > 10.0 - 1e-12) and np.all(v[:-1] > 10.0)


def test_lipo_curve_has_a_drop_a_plateau_and_a_knee():
    c, T = LipoCurve(), 700.0
    r = -c.rate(np.linspace(0.0, T, 701), T)
    mid = r[210:491]  # s in [0.3, 0.7]
    assert r[0] > 3 * mid.mean() and r[-1] > 3 * mid.mean()  # steep at both ends
    assert mid.max() < 1.6 * mid.min()  # gentle in between
    assert r.max() == pytest.approx(c.rate_at_cutoff(T))  # |dV/dt| is largest at the cutoff (Theorem 2)


def test_lipo_shape_is_normalised_by_the_lifespan():
    c = LipoCurve()
    s = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(c.voltage(s * 300.0, 300.0), c.voltage(s * 900.0, 900.0))
    assert c.rate_at_cutoff(300.0) == pytest.approx(3.0 * c.rate_at_cutoff(900.0))


def test_rate_at_cutoff_matches_a_finite_difference():
    c, T, h = LipoCurve(plateau=0.5, knee=0.2), 500.0, 1e-4
    fd = (c.voltage(T - h, T) - c.voltage(T, T)) / h
    assert c.rate_at_cutoff(T) == pytest.approx(fd, rel=1e-4)
    assert -float(c.rate(T, T)) == pytest.approx(c.rate_at_cutoff(T))


def test_voltage_outside_the_lifespan():
    c, T = LipoCurve(), 100.0
    assert c.voltage(-5.0, T) == 12.6
    assert c.voltage(110.0, T) == pytest.approx(10.0 - 10.0 * c.rate_at_cutoff(T))
    assert c.voltage(110.0, T) < 10.0  # flying past t^co shows up as V < V^co


@pytest.mark.parametrize("kw,field", [({"v0": 9.0}, "v0"), ({"v_cutoff": -1.0}, "v_cutoff"),
                                      ({"plateau": 0.7, "knee": 0.5}, "knee"), ({"knee_width": 0.0}, "knee_width"),
                                      ({"plateau": 1.5}, "plateau")])
def test_lipo_curve_validates_its_fields(kw, field):
    with pytest.raises(ValueError, match=rf"LipoCurve\.{field} = "):
        LipoCurve(**kw)


def _write(tmp_path: Path, text: str, name: str = "trace.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_trace_round_trip(tmp_path):
    t = np.linspace(0.0, 300.0, 61)
    v = 12.4 - 2.4 * (t / 300.0) ** 3
    p = _write(tmp_path, "time,volts\n" + "".join(f"{a},{b}\n" for a, b in zip(t, v)))
    c = TraceCurve.from_csv(p, v_cutoff=10.0)
    assert isinstance(c, DischargeCurve)
    assert c.v0 == pytest.approx(12.4) and c.recorded_lifespan == pytest.approx(300.0)
    for T in (238.0, 743.0):
        assert c.voltage(0.0, T) == pytest.approx(12.4)
        assert c.voltage(T, T) == 10.0
        # sample k of the recording lands at tau = T * t_k / 300
        np.testing.assert_allclose(c.voltage(t * T / 300.0, T), v, atol=1e-9)
        tt = np.linspace(0.0, T, 997)
        assert np.all(np.diff(c.voltage(tt, T)) <= 0)
    assert c.rate_at_cutoff(300.0) == pytest.approx((v[-2] - v[-1]) / (t[-1] - t[-2]))


def test_csv_trace_is_cut_where_it_first_reaches_the_cutoff(tmp_path):
    p = _write(tmp_path, "0,12.0\n100,11.0\n200,10.5\n300,9.5\n400,9.0\n")
    c = TraceCurve.from_csv(p, v_cutoff=10.0)
    assert c.recorded_lifespan == pytest.approx(250.0)  # 10.5 -> 9.5 crosses 10 V at 250 s
    assert c.voltage(100.0 / 250.0 * 500.0, 500.0) == pytest.approx(11.0)
    assert c.voltage(500.0, 500.0) == 10.0
    q = _write(tmp_path, "0,12.0\n100,11.0\n200,10.0000001\n300,9.0\n", "b.csv")
    assert TraceCurve.from_csv(q, v_cutoff=10.0, tol=1e-6).recorded_lifespan == pytest.approx(200.0)


def test_csv_trace_rejects_non_monotone_voltage_naming_file_line_and_value(tmp_path):
    p = _write(tmp_path, "time,volts\n0,12.0\n10,11.5\n20,11.6\n30,9.0\n")
    with pytest.raises(TraceFileError, match=r"trace\.csv: line 4: volts 11\.6"):
        TraceCurve.from_csv(p)


def test_csv_trace_tolerates_sub_tolerance_noise(tmp_path):
    p = _write(tmp_path, "0,12.0\n10,11.5\n20,11.5000005\n30,9.0\n")
    c = TraceCurve.from_csv(p, tol=1e-6)
    assert np.all(np.diff(c.volts) <= 0)


def test_csv_trace_rejects_non_increasing_time(tmp_path):
    p = _write(tmp_path, "0,12.0\n10,11.5\n10,11.0\n30,9.0\n")
    with pytest.raises(TraceFileError, match=r"line 3: time 10\.0"):
        TraceCurve.from_csv(p)


def test_csv_trace_rejects_too_short(tmp_path):
    p = _write(tmp_path, "time,volts\n0,9.0\n")
    with pytest.raises(TraceFileError, match=r"trace\.csv: 1 data row"):
        TraceCurve.from_csv(p)


def test_csv_trace_rejects_a_trace_that_never_reaches_the_cutoff(tmp_path):
    p = _write(tmp_path, "0,12.6\n100,11.0\n200,10.2\n")
    with pytest.raises(TraceFileError, match=r"line 3: volts 10\.2 V: the trace never reaches"):
        TraceCurve.from_csv(p, v_cutoff=10.0)


def test_csv_trace_rejects_garbage_and_missing_files(tmp_path):
    with pytest.raises(TraceFileError, match=r"line 3: 'abc'"):
        TraceCurve.from_csv(_write(tmp_path, "time,volts\n0,12\nabc,11\n"))
    with pytest.raises(TraceFileError, match="cannot read"):
        TraceCurve.from_csv(tmp_path / "missing.csv")


def test_waiting_period_is_t_star_minus_lifespan():
    assert waiting_period(743.0, 990.0) == 247.0
    assert [waiting_period(T, PAPER_T_STAR) for T in PAPER_LIFESPANS] == [247.0, 232.0, 231.0, 235.0, 204.0, 427.0]
    assert waiting_period(990.0, 990.0) == 0.0
    with pytest.raises(ValueError, match="T\\* must bound every lifespan"):
        waiting_period(1000.0, 990.0)


def test_battery_pack_cycles_and_validates():
    pack = BatteryPack(PAPER_LIFESPANS)
    assert len(pack) == 6 and pack.max_lifespan == 786.0
    assert pack.lifespan(0) == 743.0 and pack.lifespan(5) == 563.0 and pack.lifespan(6) == 743.0
    with pytest.raises(ValueError, match=r"lifespans\[1\] = -3"):
        BatteryPack((10.0, -3.0))
    with pytest.raises(ValueError, match="lifespans"):
        BatteryPack(())


def test_battery_in_flight_reaches_cutoff_at_deploy_plus_lifespan():
    b = BatteryPack((743.0,)).battery(0, t_deploy=247.0)
    assert isinstance(b, Battery)
    assert b.cutoff_time == 990.0
    assert b.voltage(247.0) == 12.6 and b.voltage(990.0) == 10.0
    assert b.remaining(500.0) == 490.0 and b.remaining(1000.0) == -10.0
    with pytest.raises(ValueError, match="Battery.lifespan"):
        Battery(LipoCurve(), 0.0, 0.0)
    assert math.isclose(float(b.voltage(618.5)), float(LipoCurve().voltage(371.5, 743.0)))


def test_curves_evaluate_many_batteries_at_once_as_one_at_a_time(tmp_path):
    """The supervisor reads every airborne battery in one call: (tau, lifespan) arrays, element-wise."""
    p = tmp_path / "trace.csv"
    p.write_text("t,v\n0,12.6\n50,12.0\n100,11.6\n150,10.9\n200,10.0\n")
    taus = np.array([0.0, 30.0, 120.0, 250.0, 500.0])
    lifespans = np.array([200.0, 180.0, 240.0, 238.0, 300.0])
    for curve in (LipoCurve(), TraceCurve.from_csv(p, v_cutoff=10.0)):
        many = curve.voltage(taus, lifespans)
        one = [float(curve.voltage(t, T)) for t, T in zip(taus, lifespans)]
        np.testing.assert_allclose(many, one, rtol=1e-15)
        with pytest.raises(ValueError, match="lifespan"):
            curve.voltage(taus, np.array([200.0, 0.0, 1.0, 1.0, 1.0]))
