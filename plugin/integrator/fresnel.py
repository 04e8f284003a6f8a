"""Dielectric Fresnel terms for the Whitted integrator.

Both functions take ``cos_theta_i``, the local cosine of the incident direction (positive on
the side the normal points to), and ``eta``, the relative index ``n_inside / n_outside``,
and return ``(F, cos_theta_t, eta_it, eta_ti)`` like ``mi.fresnel``.

:func:`fresnel_schlick` is the paper's choice and replaces the Fresnel term of the smooth
``dielectric`` BSDF when the integrator's ``fresnel`` parameter is ``schlick``;
:func:`fresnel_exact` is Mitsuba's own (what every dielectric BSDF evaluates itself).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

FRESNEL_MODES = ("schlick", "exact")


def fresnel_schlick(cos_theta_i, eta):
    """Schlick's approximation with Mitsuba's conventions (the paper's choice).

    ``F = R0 + (1 - R0)(1 - c)^5`` with ``R0 = ((eta - 1) / (eta + 1))^2`` and ``c`` the
    cosine on the side of the less dense medium, and ``F = 1`` under total internal
    reflection; ``cos_theta_t`` carries the sign opposite to ``cos_theta_i``, as
    ``mi.refract`` expects.
    """
    outside = cos_theta_i >= 0
    eta_it = dr.select(outside, eta, dr.rcp(eta))
    eta_ti = dr.select(outside, dr.rcp(eta), eta)
    cos_i = dr.abs(cos_theta_i)
    cos_t_sqr = 1.0 - eta_ti * eta_ti * (1.0 - cos_i * cos_i)
    tir = cos_t_sqr <= 0
    cos_t = dr.safe_sqrt(cos_t_sqr)
    r0 = dr.square((eta - 1.0) / (eta + 1.0))
    # eta_it > 1: travelling into the denser medium, so the incident side is the less dense.
    c = dr.select(eta_it > 1.0, cos_i, cos_t)
    f = r0 + (1.0 - r0) * dr.power(1.0 - c, 5)
    f = dr.select(tir, 1.0, f)
    cos_theta_t = dr.select(outside, -cos_t, cos_t)
    return f, cos_theta_t, eta_it, eta_ti


def fresnel_exact(cos_theta_i, eta):
    """Mitsuba's unpolarized dielectric Fresnel (what its ``dielectric`` BSDF uses)."""
    return mi.fresnel(cos_theta_i, eta)
