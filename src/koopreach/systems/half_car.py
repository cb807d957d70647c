r"""Nonlinear half-car (pitch-plane) suspension model.

A rigid body (sprung mass :math:`M`, pitch inertia :math:`I` about its centre
of gravity) rides on a front and a rear suspension, at distances :math:`a`
ahead of and :math:`b` behind the centre of gravity; each suspension is a
damper and a spring with a linear and a cubic term, as in the quarter car
(`koopreach.quarter_car`), and carries a wheel (unsprung mass) riding on the
road through a linear tyre spring.  With heave :math:`z` (upward) and pitch
:math:`\theta` (nose up, small angles) the body points above the axles move by

.. math::

    z_{bf} = z + a\theta, \qquad z_{br} = z - b\theta,

and with the suspension deflections :math:`d_f = z_{bf} - z_f`,
:math:`d_r = z_{br} - z_r` the suspension forces (pulling body and wheel
together when the deflection is positive) are

.. math::

    F_f = C_f \dot d_f + K_f d_f + K_{f3} d_f^3, \qquad
    F_r = C_r \dot d_r + K_r d_r + K_{r3} d_r^3.

With actuator forces :math:`u_f, u_r` between body and wheels (upward on the
body) and road heights :math:`r_f, r_r`, Newton–Euler gives

.. math::

    M \ddot z &= -(F_f - u_f) - (F_r - u_r), \\
    I \ddot\theta &= -a (F_f - u_f) + b (F_r - u_r), \\
    m_f \ddot z_f &= F_f - u_f - K_{tf} (z_f - r_f), \\
    m_r \ddot z_r &= F_r - u_r - K_{tr} (z_r - r_r).

States ``x = (z, θ, z_f, z_r, ż, θ̇, ż_f, ż_r)``.  Equations as in the
bicycle-car (half-car) vibration model of R. N. Jazar, *Vehicle Dynamics:
Theory and Application*, 2nd ed., Springer 2014 (chapter "Full Car
Vibrations"), with the cubic spring terms of the quarter car added.  The
default parameters put two corners of the quarter car of Kumar, Umathe &
Kelkar (Machines 2024, Table 2) under one body: sprung mass 2 × 466.5 kg,
each axle's spring, damper, wheel and tyre as that quarter car's; the
geometry is that of a mid-size passenger car (a = 1.2 m, b = 1.4 m) with
pitch inertia 1400 kg·m² (dynamic index ``I/(M a b)`` = 0.89).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import control as ct
import numpy as np

from .parameters import check_params, check_values, check_variant, stack_rows

__all__ = ["DEFAULT_PARAMS", "STATE_NAMES", "half_car"]

#: Defaults: M (kg), I (kg·m²), a, b (m), mf, mr (kg), Kf, Kr (N/m),
#: Kf3, Kr3 (N/m³), Cf, Cr (N·s/m), Ktf, Ktr (N/m).
DEFAULT_PARAMS: Mapping[str, float] = MappingProxyType({
    "M": 933.0, "I": 1400.0, "a": 1.2, "b": 1.4, "mf": 60.0, "mr": 60.0,
    "Kf": 5700.0, "Kr": 5700.0, "Kf3": 100.0, "Kr3": 100.0, "Cf": 290.0, "Cr": 290.0,
    "Ktf": 135000.0, "Ktr": 135000.0})

#: States: heave (m), pitch (rad), front and rear wheel (m), then their rates
#: (m/s, rad/s, m/s, m/s).
STATE_NAMES: tuple[str, ...] = ("heave", "pitch", "front_wheel", "rear_wheel", "heave_vel",
                                "pitch_rate", "front_wheel_vel", "rear_wheel_vel")

#: Parameters that must be strictly positive (masses, inertia, lever arms).
_POSITIVE = {name: "parameter" for name in ("M", "I", "a", "b", "mf", "mr")}


def _updfcn(t: float, x: np.ndarray, u: np.ndarray, params: Mapping[str, float]) -> np.ndarray:
    """Evaluate the half car's right-hand side, for one state or a batch.

    Parameters
    ----------
    t : float
        Time (s); unused, the model is time invariant.
    x : ndarray, shape (8,) or (8, N)
        States (m, rad, m, m, m/s, rad/s, m/s, m/s).
    u : ndarray, shape (m,) or (m, N)
        Road heights ``rf``, ``rr`` (m) and, if present, actuator forces
        ``Ff``, ``Fr`` (N).
    params : dict
        The parameters of `half_car` (units as there).

    Returns
    -------
    ndarray, shape (8,) or (8, N)
        Time derivatives (m/s, rad/s, m/s, m/s, m/s², rad/s², m/s², m/s²).
    """
    # Checked on every call, as the quarter car's: run-time overrides arrive here only.
    p = check_values(params, DEFAULT_PARAMS, _POSITIVE)
    z, th, zf, zr, vz, vth, vf, vr = np.asarray(x, float)
    u = np.asarray(u, float)
    rf, rr = u[0], u[1]
    uf, ur = (u[2], u[3]) if u.shape[0] > 2 else (0.0, 0.0)
    df = z + p["a"] * th - zf
    dr = z - p["b"] * th - zr
    # Net suspension forces pulling body and wheel together (actuator subtracted);
    # cubes as products, as in the quarter car (numpy's power is much slower).
    ff = p["Cf"] * (vz + p["a"] * vth - vf) + p["Kf"] * df + p["Kf3"] * (df * df * df) - uf
    fr = p["Cr"] * (vz - p["b"] * vth - vr) + p["Kr"] * dr + p["Kr3"] * (dr * dr * dr) - ur
    az = -(ff + fr) / p["M"]
    ath = (-p["a"] * ff + p["b"] * fr) / p["I"]
    af = (ff - p["Ktf"] * (zf - rf)) / p["mf"]
    ar = (fr - p["Ktr"] * (zr - rr)) / p["mr"]
    return stack_rows(vz, vth, vf, vr, az, ath, af, ar)


def half_car(params: Mapping[str, float] | None = None, active: bool = False,
             name: str = "half_car") -> ct.NonlinearIOSystem:
    """Nonlinear half-car (heave and pitch) model with front and rear road inputs.

    The update function broadcasts: it accepts states of shape (8,) or (8, N)
    and inputs of shape (m,) or (m, N).

    Parameters
    ----------
    params : dict, optional
        Overrides of the defaults (`DEFAULT_PARAMS`), any of ``M`` sprung
        mass (kg, default 933), ``I`` pitch inertia about the centre of
        gravity (kg·m², 1400), ``a``, ``b`` distances of the front and rear
        axle from the centre of gravity (m, 1.2 and 1.4), ``mf``, ``mr``
        front and rear wheel masses (kg, 60 each), ``Kf``, ``Kr`` linear
        suspension stiffnesses (N/m, 5700 each), ``Kf3``, ``Kr3`` cubic
        suspension stiffnesses (N/m³, 100 each), ``Cf``, ``Cr`` suspension
        damping (N·s/m, 290 each), ``Ktf``, ``Ktr`` tyre stiffnesses (N/m,
        135000 each).
    active : bool, optional
        If True, add the inputs ``Ff``, ``Fr``: actuator forces (N) acting
        upward on the body and downward on the front and rear wheel.
        Default False.
    name : str, optional
        System name.  Default ``"half_car"``.

    Returns
    -------
    control.NonlinearIOSystem
        States and outputs ``heave`` (m), ``pitch`` (rad, nose up),
        ``front_wheel``, ``rear_wheel`` (m), ``heave_vel`` (m/s),
        ``pitch_rate`` (rad/s), ``front_wheel_vel``, ``rear_wheel_vel``
        (m/s); inputs ``rf``, ``rr`` road heights under the front and rear
        tyre (m) and, if `active`, ``Ff``, ``Fr`` (N).

    Raises
    ------
    ValueError
        If a parameter name is unknown, a mass, the inertia or a lever arm is
        not positive, or any value is negative or not finite.
    TypeError
        If `active` is not a bool or `name` not a string (or None).
    """
    merged = check_params(params, DEFAULT_PARAMS, _POSITIVE, "half-car")
    check_variant(active, name)
    inputs = ["rf", "rr", "Ff", "Fr"] if active else ["rf", "rr"]
    return ct.nlsys(_updfcn, None, inputs=inputs, outputs=list(STATE_NAMES),
                    states=list(STATE_NAMES), params=merged, name=name)
