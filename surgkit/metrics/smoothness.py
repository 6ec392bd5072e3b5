"""Smoothness of a tool-tip path, and a success rate's confidence interval: pure functions.

- :func:`lowpass`: zero-phase Butterworth low-pass (``scipy.signal.butter`` + ``filtfilt``), so
  that vibration above the cut-off does not dominate the jerk.
- :func:`mean_squared_jerk`: mean over samples of |d^3x/dt^3|^2 from third finite differences,
  ``(x[k+3] - 3 x[k+2] + 3 x[k+1] - x[k]) / dt^3`` (exact for a cubic), in m^2/s^6 for a path in m.
- :func:`ldlj`: the log dimensionless jerk of the velocity (Balasubramanian, Melendez-Calderon
  and Burdet 2012, "A robust and sensitive metric for quantifying movement smoothness"):
  ``LDLJ = -ln( T^3 / v_peak^2 * integral |d^2v/dt^2|^2 dt )``, T the duration and v_peak the
  peak speed; scale-free, and higher (less negative) is smoother.  A minimum-jerk point-to-point
  movement has ``-ln(720 / 1.875^2) = -5.32``.
- :func:`wilson_ci`: Wilson's score interval of a binomial proportion.
"""
from __future__ import annotations

import math

import numpy as np


def lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float, order: int = 4) -> np.ndarray:
    """Zero-phase Butterworth low-pass of an (N,) or (N, D) signal along axis 0.

    :param rate_hz: sample rate; :param cutoff_hz: -3 dB frequency (of each pass; filtfilt
        applies it forward and backward); :param order: filter order.
    A signal too short for ``filtfilt``'s padding is returned unchanged.
    """
    from scipy.signal import butter, filtfilt

    x = np.asarray(x, float)
    b, a = butter(order, cutoff_hz / (rate_hz / 2.0))
    if len(x) <= 3 * max(len(a), len(b)):
        return x.copy()
    return filtfilt(b, a, x, axis=0)


def _as2d(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, float)
    return x[:, None] if x.ndim == 1 else x


def mean_squared_jerk(x: np.ndarray, dt: float) -> float:
    """Mean of |d^3x/dt^3|^2 over the path (nan for fewer than 4 samples)."""
    x = _as2d(x)
    if len(x) < 4:
        return float("nan")
    j = np.diff(x, n=3, axis=0) / dt ** 3
    return float(np.mean(np.sum(j * j, axis=1)))


def ldlj(x: np.ndarray, dt: float) -> float:
    """Log dimensionless jerk of a sampled path (nan when it is shorter than 4 samples or still).

    Velocity by central differences (``np.gradient``), jerk by third finite differences, the
    integral by the rectangle rule over the jerk samples, T = (N - 1) dt.
    """
    x = _as2d(x)
    if len(x) < 4:
        return float("nan")
    v = np.linalg.norm(np.gradient(x, dt, axis=0), axis=1)
    v_peak = float(v.max())
    if v_peak <= 0.0:
        return float("nan")
    j = np.diff(x, n=3, axis=0) / dt ** 3
    integral = float(np.sum(j * j)) * dt
    T = (len(x) - 1) * dt
    return -math.log(T ** 3 / v_peak ** 2 * integral) if integral > 0 else float("inf")


def wilson_ci(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of k successes in n trials; (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # at k = 0 and k = n the bound is exactly 0 or 1; keep it so rather than off by rounding
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))
