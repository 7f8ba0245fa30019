"""The full pass: sums over every domain voxel of the field at :attr:`now`, block by block.

Mixin of :class:`~.footprint.CoverageField`. With decay E and the covered count change where
nobody senses, so the simulation takes them from this pass at log times; it also gives Σ Q and the
age of information now − tq (mean, maximum and a histogram for the 95th percentile). The loop runs
over the payload of the domain blocks only, never over the bounding box.
"""

import numpy as np
import taichi as ti

#: bins of the age-of-information histogram of a full pass over [0, now]: its 95th percentile is the upper
#: edge of a bin, at most now / AGE_BINS above the exact value
AGE_BINS = 4096


class FullPass:
    """The full pass of a :class:`~.footprint.CoverageField`."""

    def _place_full_pass(self, dense) -> None:
        if self.decay:  # the full pass's age-of-information histogram and maximum
            self.age_hist = dense(ti.i32, AGE_BINS)
            self.age_max = dense(ti.f64, 1)

    @ti.kernel
    def _totals(self, out: ti.types.ndarray(dtype=ti.f64, ndim=1), now: ti.f64):
        if ti.static(self.decay):
            for b in range(AGE_BINS):
                self.age_hist[b] = 0
            self.age_max[0] = 0.0
        e = ti.f64(0.0)
        cov = ti.f64(0.0)
        n = ti.f64(0.0)
        qsum = ti.f64(0.0)
        asum = ti.f64(0.0)
        bin_scale = ti.f64(0.0)  # histogram bins per second of age (all ages are 0 while now = 0)
        if now > 0:
            bin_scale = ti.f64(float(AGE_BINS)) / now
        for p in range(self._payload_words()):
            v = self.q[p]
            if self.is_inside(v):
                qv = ti.cast(self.decayed(-v, p, now), ti.f64)
                w = ti.max(0.0, ti.f64(self.c_star) - qv)
                e += w * w * w
                n += 1.0
                if qv >= ti.f64(self.c_star):
                    cov += 1.0
                qsum += qv
                if ti.static(self.decay):  # age of information: time since the voxel was last sensed
                    age = ti.max(0.0, now - self.tq[p])
                    asum += age
                    ti.atomic_max(self.age_max[0], age)
                    b = ti.max(0, ti.min(AGE_BINS - 1, ti.cast(age * bin_scale, ti.i32)))
                    ti.atomic_add(self.age_hist[b], 1)
        out[0] = e
        out[1] = cov
        out[2] = n
        out[3] = qsum
        out[4] = asum

    def totals(self) -> "tuple[float, int, int]":
        """A full pass at :attr:`now`: (Σ h(C* − Q) over the domain voxels, covered count, domain count)."""
        r = self.full_pass()
        return r["h_sum"], r["covered"], r["n"]

    def full_pass(self) -> dict:
        """One pass over the domain at :attr:`now`: Σ h(C* − Q) (``h_sum``), the ``covered`` and domain (``n``)
        counts, Σ Q (``q_sum``); with decay also the age of information now − tq: ``age_mean``, ``age_max``
        and ``age_p95`` (from a histogram: at most now / AGE_BINS above the exact percentile)."""
        out = np.zeros(5, dtype=np.float64)
        now = self._host.now
        self._totals(out, now)
        n = int(out[2])
        res = {"h_sum": float(out[0]), "covered": int(out[1]), "n": n, "q_sum": float(out[3])}
        if self.decay:
            hist = self.age_hist.to_numpy().astype(np.int64)
            b = int(np.searchsorted(np.cumsum(hist), 0.95 * n - 1e-9))  # the first bin reaching 95 %
            age_max = float(self.age_max.to_numpy()[0])
            res.update(age_mean=float(out[4]) / max(n, 1), age_max=age_max,
                       age_p95=min(age_max, (b + 1) * now / AGE_BINS))
        return res
