"""Wheel-rail contact constants: Hertz ellipse and Kalker's linear creep coefficients.

Hertz (Hamrock & Brewe 1983 approximations) for a wheel of rolling radius r0 with a conical
tread (transverse radius infinite) on a rail head of crown radius R_rail:

    Rx = r0 (rolling direction), Ry = R_rail, R = 1/(1/Rx + 1/Ry), E' = E/(1 - nu^2)
    k = a/b = 1.0339 (Rx/Ry)^0.636   (a along the rolling direction, as Rx > Ry)
    eps = 1.0003 + 0.5968 Ry/Rx
    a = (6 k^2 eps N R / (pi E'))^(1/3),  b = a / k

Kalker (1967, nu = 0.25, a/b = 1): C11 = 4.12, C22 = 3.67 (the simulated ellipse has a/b ~ 1.5; the
table changes by under 10 % between a/b = 1 and 1.5, within the spread of real contact conditions).

    f11 = G a b C11,  f22 = G a b C22,  G = E / (2 (1 + nu)), both scaled by kalker_factor

With the axle load, f ~ (ab) ~ N^(2/3); the kernel scales f11, f22 by (N/N0)^(2/3) wheel by wheel.
Saturation (Johnson & Vermeulen 1964): with u = |F_linear| / (mu N),
F = mu N (u - u^2/3 + u^3/27) for u < 3, else mu N; direction of the linear force kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

E_STEEL = 2.1e11  # Pa
NU_STEEL = 0.3  # Hertz; the Kalker table used is for nu = 0.25
G_STEEL = E_STEEL / (2 * (1 + NU_STEEL))
KALKER_C11 = 4.12
KALKER_C22 = 3.67


@dataclass(frozen=True)
class ContactConstants:
    normal_load_n: float
    a_m: float
    b_m: float
    f11_n: float
    f22_n: float


def hertz_ellipse(normal_load_n: float, wheel_radius_m: float, rail_crown_radius_m: float) -> tuple[float, float]:
    rx, ry = wheel_radius_m, rail_crown_radius_m
    if rx < ry:  # keep the formula's orientation: major axis along the larger radius
        rx, ry = ry, rx
    r = 1.0 / (1.0 / rx + 1.0 / ry)
    e_prime = E_STEEL / (1.0 - NU_STEEL**2)
    k = 1.0339 * (rx / ry) ** 0.636
    eps = 1.0003 + 0.5968 * ry / rx
    a = (6.0 * k * k * eps * normal_load_n * r / (math.pi * e_prime)) ** (1.0 / 3.0)
    return a, a / k


def contact_constants(normal_load_n: float, wheel_radius_m: float, rail_crown_radius_m: float, factor: float = 1.0):
    a, b = hertz_ellipse(normal_load_n, wheel_radius_m, rail_crown_radius_m)
    gab = G_STEEL * a * b
    return ContactConstants(normal_load_n, a, b, factor * gab * KALKER_C11, factor * gab * KALKER_C22)
