"""Smoothing kernel: the 2-D normalised cubic spline of Eq. (2) and its radial derivative.

The shell is a 2-D manifold, so the 2-D normalisation 10/(7 pi h^2) is used, with the distance
between particles measured in 3-D in the reference configuration. Support radius: 2h.
"""

import math

import numpy as np
from numba import njit

SUPPORT = 2.0  # kernel support radius in units of h
SIGMA_2D = 10.0 / (7.0 * math.pi)  # normalisation of Eq. (2): sigma = SIGMA_2D / h^2


@njit(cache=True)
def cubic_spline(r, h):
    """W(r, h) of Eq. (2), 2-D normalisation."""
    q = r / h
    sigma = 10.0 / (7.0 * math.pi * h * h)  # Eq. (2): 10 / (7 pi h^2)
    if q < 1.0:
        return sigma * (1.0 - 1.5 * q * q + 0.75 * q * q * q)
    if q < 2.0:
        return sigma * 0.25 * (2.0 - q) ** 3  # Eq. (2): 5/(14 pi h^2) (2-q)^3
    return 0.0


@njit(cache=True)
def cubic_spline_derivative(r, h):
    """dW/dr of Eq. (2) (negative inside the support)."""
    q = r / h
    sigma = 10.0 / (7.0 * math.pi * h * h)
    if q < 1.0:
        return sigma * (-3.0 * q + 2.25 * q * q) / h
    if q < 2.0:
        return -sigma * 0.75 * (2.0 - q) ** 2 / h
    return 0.0


def cubic_spline_array(r: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Vectorised W(r, h) of Eq. (2) for set-up code."""
    r, h = np.broadcast_arrays(np.asarray(r, float), np.asarray(h, float))
    q = r / h
    sigma = 10.0 / (7.0 * np.pi * h * h)
    inner = sigma * (1.0 - 1.5 * q * q + 0.75 * q ** 3)
    outer = sigma * 0.25 * np.clip(2.0 - q, 0.0, None) ** 3
    return np.where(q < 1.0, inner, np.where(q < 2.0, outer, 0.0))


def cubic_spline_derivative_array(r: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Vectorised dW/dr for set-up code."""
    r, h = np.broadcast_arrays(np.asarray(r, float), np.asarray(h, float))
    q = r / h
    sigma = 10.0 / (7.0 * np.pi * h * h)
    inner = sigma * (-3.0 * q + 2.25 * q * q) / h
    outer = -sigma * 0.75 * np.clip(2.0 - q, 0.0, None) ** 2 / h
    return np.where(q < 1.0, inner, np.where(q < 2.0, outer, 0.0))
