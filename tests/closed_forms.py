"""Closed-form radiometry the tests compare renders against (checked in test_radiometry.py)."""

from __future__ import annotations

import numpy as np


def corner_irradiance(X: float, Y: float) -> float:
    """E / L at a point h below a corner of a parallel rectangle of sides X·h and Y·h, lit by
    unit radiance L: ∫ cos θ cos θ' / r² dA over the rectangle (π times the form factor)."""
    a, b = np.sqrt(1 + X * X), np.sqrt(1 + Y * Y)
    return 0.5 * (X / a * np.arctan(Y / a) + Y / b * np.arctan(X / b))
