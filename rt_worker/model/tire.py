"""Longitudinal tire: elastic band with relaxation length (DESIGN 3.4), valid at v = 0 and in reverse.

Slip speed v_s = r_e w - v_x; band deflection du/dt = v_s - (max(|v_x|, |r_e w|)/sigma) u; the band's slip
is u/sigma and the force F_x = F_z mu(u/sigma). In steady state u/sigma = v_s / max(|v_x|, |r_e w|): the
slip Burckhardt's curves are defined on, (r w - v)/(r w) under traction and (r w - v)/v under braking
(issue 13, obs. 9: relaxed at |v_x| alone, a wheel spinning at r w = 2 v read slip 1.0 instead of 0.5). At
v_x = r_e w = 0 the band is a pure spring, so slip stays defined and a stopped tire holds a force without
creeping. mu(slip) is Burckhardt's curve; a road's peak mu selects
it by blending the two neighbouring reference surfaces (ice, snow, wet, dry), so a schedule of
mu values gives the right curve shape (ice peaks at tiny slip, dry asphalt near 17 %).
"""

import numpy as np

from rt_worker.jit import helper
from rt_worker.params import Param, ParamError, ParamSpec

SPEC = ParamSpec("tire", [
    Param("relaxation_length_m", "m", 0.01, 2.0, "sigma, relaxation length of the elastic band"),
    Param("slip_max", "-", 0.2, 5.0, "band slip beyond which the tread slides (deflection limit)"),
    Param("damping_s_per_m", "s/m", 0.0, 10.0, "band damping per newton of load: F += F_z d du/dt"),
    Param("burckhardt_c1", "-", 0.0, 2.0, "Burckhardt c1 per surface (ice, snow, wet, dry)", 4),
    Param("burckhardt_c2", "-", 1.0, 1000.0, "Burckhardt c2 per surface", 4),
    Param("burckhardt_c3", "-", 0.0, 2.0, "Burckhardt c3 per surface", 4),
], __name__)


def validate(p, source):
    peaks = np.array([surface_peak(p, i) for i in range(4)])
    if np.any(np.diff(peaks) <= 0):
        raise ParamError(f"{source}: surfaces must be ordered by rising peak mu, got {peaks}")


@helper
def surface_mu(p, i, s):
    """Burckhardt mu of surface i at slip magnitude s (clamped to the sliding limit)."""
    s = min(abs(s), 1.0)
    return p.burckhardt_c1[i] * (1.0 - np.exp(-p.burckhardt_c2[i] * s)) - p.burckhardt_c3[i] * s


@helper
def surface_peak(p, i):
    c1 = p.burckhardt_c1[i]
    c2 = p.burckhardt_c2[i]
    c3 = p.burckhardt_c3[i]
    if c3 <= 0.0 or c1 * c2 <= c3:
        return surface_mu(p, i, 1.0)
    s_peak = min(np.log(c1 * c2 / c3) / c2, 1.0)
    return surface_mu(p, i, s_peak)


def surface_peaks(p) -> np.ndarray:
    """Peak mu of each reference surface; computed once at load (the step only blends)."""
    return np.array([surface_peak(p, i) for i in range(4)])


@helper
def blend(peaks, mu_peak):
    """(surface index lo, weight of lo + 1, scale) that give a curve of peak `mu_peak`."""
    lo = 0
    while lo < 2 and peaks[lo + 1] < mu_peak:
        lo += 1
    pa = peaks[lo]
    pb = peaks[lo + 1]
    if mu_peak <= pa:          # below ice: scale the ice curve
        return lo, 0.0, mu_peak / pa
    if mu_peak >= pb:          # above dry: scale the dry curve
        return lo, 1.0, mu_peak / pb
    return lo, (mu_peak - pa) / (pb - pa), 1.0


@helper
def mu(p, peaks, slip, mu_peak):
    """Signed friction coefficient at band slip `slip` on a road of peak friction `mu_peak`."""
    lo, w, scale = blend(peaks, mu_peak)
    m = scale * ((1.0 - w) * surface_mu(p, lo, slip) + w * surface_mu(p, lo + 1, slip))
    return m if slip >= 0.0 else -m


@helper
def initial_slope(p, peaks, mu_peak):
    """d mu / d slip at zero slip (c1 c2 of the blended curve)."""
    lo, w, scale = blend(peaks, mu_peak)
    c = p.burckhardt_c1
    d = p.burckhardt_c2
    e = p.burckhardt_c3
    return scale * ((1.0 - w) * (c[lo] * d[lo] - e[lo]) + w * (c[lo + 1] * d[lo + 1] - e[lo + 1]))


@helper
def relaxation_rate(p, v_x, slip_speed):
    """max(|v_x|, |r w|) / sigma [1/s], with r w = v_x + slip_speed."""
    return max(abs(v_x), abs(v_x + slip_speed)) / p.relaxation_length_m


@helper
def band_step(p, u, slip_speed, v_x, dt):
    """New band deflection; the relaxation term is implicit so it is stable at any speed."""
    u = (u + dt * slip_speed) / (1.0 + dt * relaxation_rate(p, v_x, slip_speed))
    lim = p.slip_max * p.relaxation_length_m
    return min(max(u, -lim), lim)


@helper
def band_follow(p, peaks, u, force, f_z, mu_peak, slope, dt):
    """New band deflection under a wheel whose inertia is lumped into the body (ROLL): the force F_x is set
    by the wheel's moment balance, and the band takes it as F_z (mu(u/sigma) + d du/dt) = F_x. One backward
    Euler step, the elastic part linearised with the initial stiffness F_z mu'(0)/sigma (`slope` = mu'(0)):
    on the rising branch no slope is steeper, so the step is stable for any d >= 0 and its fixed point is
    the exact inverse of the force law; the lag behind F_x is the tread's d sigma / mu'(0) (about 4 ms)."""
    sigma = p.relaxation_length_m
    fz = max(f_z, 1.0)
    u = u + dt * (force - fz * mu(p, peaks, u / sigma, mu_peak)) / (fz * (p.damping_s_per_m + dt * slope / sigma))
    lim = p.slip_max * sigma
    return min(max(u, -lim), lim)


@helper
def band_force(p, peaks, u, u_rate, f_z, mu_peak):
    """F_x of the band: elastic part F_z mu(u/sigma) plus tread damping. At v = 0 the relaxation term
    vanishes and the wheel-on-band mode (about 40 Hz) would be undamped; the damping keeps the
    launch and the stop free of chatter and, being on du/dt, lets a held tire hold without creep."""
    f = f_z * (mu(p, peaks, u / p.relaxation_length_m, mu_peak) + p.damping_s_per_m * u_rate)
    lim = 1.05 * f_z * mu_peak
    return min(max(f, -lim), lim)
