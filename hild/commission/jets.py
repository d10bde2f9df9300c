"""Truncated Taylor jets: a value and its first three time derivatives, with exact product and chain rules.

Every reference of hild must give ``(y, y', y'', y''')`` exactly (backstepping uses ``y'''``). Excitation
profiles are products of an envelope, an amplitude law and sines of a phase; composing them as jets keeps all
three derivatives exact without writing each product out by hand.
"""

from __future__ import annotations

import math

Jet = tuple[float, float, float, float]

ZERO: Jet = (0.0, 0.0, 0.0, 0.0)
ONE: Jet = (1.0, 0.0, 0.0, 0.0)


def mul(a: Jet, b: Jet) -> Jet:
    """Leibniz rule up to the third derivative: the jet of ``a(t) b(t)``."""
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return (
        a0 * b0,
        a1 * b0 + a0 * b1,
        a2 * b0 + 2.0 * a1 * b1 + a0 * b2,
        a3 * b0 + 3.0 * (a2 * b1 + a1 * b2) + a0 * b3,
    )


def scale(a: Jet, k: float) -> Jet:
    return (k * a[0], k * a[1], k * a[2], k * a[3])


def add(a: Jet, b: Jet) -> Jet:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3])


def sin_of(phi: Jet) -> Jet:
    """The jet of ``sin(phi(t))`` (Faa di Bruno to third order)."""
    p0, p1, p2, p3 = phi
    s, c = math.sin(p0), math.cos(p0)
    return (
        s,
        c * p1,
        c * p2 - s * p1 * p1,
        c * p3 - 3.0 * s * p1 * p2 - c * p1 * p1 * p1,
    )


def exp_of(phi: Jet) -> Jet:
    """The jet of ``exp(phi(t))``."""
    p0, p1, p2, p3 = phi
    e = math.exp(p0)
    return (e, e * p1, e * (p2 + p1 * p1), e * (p3 + 3.0 * p1 * p2 + p1 * p1 * p1))


def raised_cosine(t: float, duration: float, ramp: float) -> Jet:
    """Envelope 0 -> 1 over ``ramp`` s as ``(1 - cos)/2``, 1 in the middle, 1 -> 0 over the last ``ramp`` s.

    Zero, with zero derivatives, outside ``[0, duration]``. Value and slope are continuous everywhere; the
    second derivative jumps by ``(pi/ramp)^2 / 2`` at the ramp ends (multiplied by a bounded signal, a jolt of
    a few mm/s^2 for ramps of a second, far below what any excitation itself asks).
    """
    if t <= 0.0 or t >= duration:
        return ZERO
    if ramp <= 0.0:
        return ONE
    if t < ramp:
        x, sign = t, 1.0
    elif t > duration - ramp:
        x, sign = duration - t, -1.0
    else:
        return ONE
    w = math.pi / ramp
    s, c = math.sin(w * x), math.cos(w * x)
    # d/dt of x is `sign`; odd derivatives flip with it.
    return (0.5 * (1.0 - c), sign * 0.5 * w * s, 0.5 * w * w * c, -sign * 0.5 * w * w * w * s)
