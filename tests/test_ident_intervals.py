"""Identification intervals that hold the truth at their stated level.

The full check runs on simulated recordings with a known truth over 20 seeds (benchmarks/bench_coverage.py,
figures in docs/commissioning.md). Here, the two pieces it rests on, each on synthetic data in a second or two:
the cluster-robust covariance's coverage with few, unequal clusters and correlated residuals, and the filtered
derivatives' accuracy in the band that sets the mass.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal as sps

from hild.commission.estimate import t95
from hild.commission.filters import StateVariableFilter, blocks, sandwich


def test_cluster_intervals_cover_with_few_unequal_clusters() -> None:
    """12 clusters of AR(1) residuals, one regressor excited in 4 of them only (as the high band that sets the
    mass is in part of a recording): the 95% t-interval of its coefficient holds the truth in >= 89% of 400
    replicates (the plain CR1 sandwich held it in ~85%: its residuals are shrunk by each cluster's pull)."""
    rng = np.random.default_rng(0)
    clusters, length = 12, 50
    n = clusters * length
    groups = blocks(n, length)
    z = t95(clusters)
    hits = 0
    reps = 400
    for _ in range(reps):
        x1 = sps.lfilter([1.0], [1.0, -0.9], rng.standard_normal(n))
        x2 = np.zeros(n)
        x2[: 4 * length] = 3.0 * rng.standard_normal(4 * length)
        x = np.column_stack([np.ones(n), x1, x2])
        y = x @ np.array([1.0, 2.0, -1.0]) + sps.lfilter([1.0], [1.0, -0.8], rng.standard_normal(n))
        b, *_ = np.linalg.lstsq(x, y, rcond=None)
        sd = math.sqrt(sandwich(x, y - x @ b, groups)[2, 2])
        hits += abs(b[2] + 1.0) <= z * sd
    assert hits / reps >= 0.89, hits / reps


def test_sandwich_is_invariant_to_column_scale() -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal((400, 3))
    r = rng.standard_normal(400)
    s = np.array([1e-6, 1.0, 3e5])
    a = sandwich(x, r, blocks(400, 40))
    b = sandwich(x * s, r, blocks(400, 40))
    np.testing.assert_allclose(b * np.outer(s, s), a, rtol=1e-8)


def test_filtered_derivatives_are_second_order_accurate_at_20_hz() -> None:
    """s F and s^2 F of a 20 Hz sine at 1 kHz against the analytic derivatives through the same filter: the
    bilinear transform alone reads them 0.13% and 0.26% high (a mass 0.1-0.3% low); corrected, < 0.01%."""
    rate, f = 1000.0, 20.0
    filt = StateVariableFilter(60.0, rate)
    t = np.arange(4000) / rate
    w = 2.0 * math.pi * f
    x = np.sin(w * t)
    tail = slice(2000, None)
    base = filt.apply(x)[tail]
    for k in (1, 2):
        # the k-th derivative of F[x] for a sine: w^k times F[x] shifted by k quarter periods
        shifted = filt.apply(np.sin(w * t + k * math.pi / 2))[tail] * w**k
        plain = filt.apply(x, k)[tail]
        fine = filt.derivative(x, k)[tail]
        err_plain = np.std(plain - shifted) / np.std(shifted)
        err_fine = np.std(fine - shifted) / np.std(shifted)
        assert err_plain > 0.001 * k, (k, err_plain)
        assert err_fine < 1e-4, (k, err_fine)
    assert np.std(base) > 0
