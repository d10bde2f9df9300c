"""Metrics on signals whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hild.model.metrics import compute, metric_arrays

T = np.arange(10001) * 1e-3


def test_constant_error() -> None:
    m = compute(T, np.full_like(T, -2e-4), np.zeros_like(T))
    assert m.mu_mm == pytest.approx(0.2)
    assert m.sigma_mm == pytest.approx(0.0, abs=1e-12)
    assert m.E_mm == pytest.approx(0.2)
    assert m.max_mm == pytest.approx(0.2)
    assert m.hf_mm == pytest.approx(0.0, abs=1e-12)


def test_sine_error() -> None:
    e = 1e-3 * np.sin(2 * math.pi * 20 * T)
    m = compute(T, e, np.zeros_like(T))
    assert m.mu_mm == pytest.approx(2 / math.pi, rel=3e-3)  # 50 samples a period
    assert m.sigma_mm == pytest.approx(math.sqrt(0.5 - 4 / math.pi**2), rel=1e-2)
    assert m.hf_mm == pytest.approx(1 / math.sqrt(2), rel=1e-3)  # all of it is above 5 Hz
    slow = compute(T, 1e-3 * np.sin(2 * math.pi * 1 * T), np.zeros_like(T))
    assert slow.hf_mm < 1e-3  # a 1 Hz error has nothing above 5 Hz


def test_time_weighting_favours_late_errors() -> None:
    early = np.where(T < 1.0, 1e-3, 0.0)
    late = np.where(T > 9.0, 1e-3, 0.0)
    assert compute(T, early, np.zeros_like(T)).mu_mm == pytest.approx(
        compute(T, late, np.zeros_like(T)).mu_mm, rel=1e-3
    )
    assert compute(T, late, np.zeros_like(T)).E_mm > 10 * compute(T, early, np.zeros_like(T)).E_mm


def test_max_after_one_second_ignores_the_start() -> None:
    e = np.where(T < 0.1, 5e-3, 1e-4)
    m = compute(T, e, np.zeros_like(T))
    assert m.max_mm == pytest.approx(5.0)
    assert m.max_ss_mm == pytest.approx(0.1)


def test_chatter_of_white_noise_is_its_std() -> None:
    u = np.random.default_rng(1).standard_normal(T.size) * 0.3
    assert compute(T, np.zeros_like(T), u).chatter == pytest.approx(0.3, rel=0.03)
    assert compute(T, np.zeros_like(T), u).u_rms == pytest.approx(0.3, rel=0.03)


def test_saturation_fraction() -> None:
    u = np.where(T < 2.0, 10.0, 1.0)
    assert compute(T, np.zeros_like(T), u, u_max=10.0).saturation == pytest.approx(0.2, abs=1e-3)


def test_batched_metrics_equal_single_ones() -> None:
    rng = np.random.default_rng(2)
    e = rng.standard_normal((3, T.size)) * 1e-4
    u = rng.standard_normal((3, T.size))
    batched = metric_arrays(T, e, u, 10.0)
    for i in range(3):
        single = compute(T, e[i], u[i]).as_dict()
        for k, v in single.items():
            assert batched[k][i] == pytest.approx(v), k
