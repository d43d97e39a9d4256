"""Engine torque pulse (ETP): crank-angle maps and their run-time playback (DESIGN 3.2, paper section C).

The RT model sends only the mean torque and the modulation factors (omega^2 for inertia, k_c,j for
combustion) over the 4 kHz link; the drive holds the pulse shapes as 720-deg crank-angle maps.
The combustion pulse is a short sum over basis maps, sum_j k_c,j(speed, pedal) g_c,j(theta): one shape
scaled by one factor (the paper's form) cannot follow the burn phasing moving with speed and load; a few
basis maps from the identification's SVD follow it to about 1 % (rt_worker/etp/identify.py).
Angles: crank angle 0 = TDC firing of cylinder 1, one map spans the 4-stroke cycle (0..4*pi rad).
Map sample k sits at theta = k * 4*pi / n_points.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rt_worker.jit import helper

FOUR_PI = 4.0 * math.pi
MAP_FORMAT = "til-etp-maps"
MAP_VERSION = 2
N_KC_MAX = 4  # combustion basis maps the drive holds (fixed setpoint slots on the link)


def cylinder_phase_offsets_rad(n_cyl: int = 4, firing_order: tuple[int, ...] = (1, 3, 4, 2)) -> np.ndarray:
    """Crank angle at which each cylinder (index = cylinder number - 1) reaches its firing TDC.

    Even firing: the k-th cylinder in the firing order fires k * 720/n_cyl deg after cylinder 1.
    """
    if sorted(firing_order) != list(range(1, n_cyl + 1)):
        raise ValueError(f"firing_order {firing_order} is not a permutation of 1..{n_cyl}")
    offsets = np.empty(n_cyl)
    for k, cyl in enumerate(firing_order):
        offsets[cyl - 1] = FOUR_PI * k / n_cyl
    return offsets


def slider_crank(theta_rad, stroke_m: float, conrod_m: float):
    """Piston travel from TDC x, dx/dtheta and d2x/dtheta2 [m, m/rad, m/rad^2]; theta = 0 at TDC."""
    th = np.asarray(theta_rad, dtype=float)
    r = 0.5 * stroke_m
    lam = r / conrod_m
    s, c = np.sin(th), np.cos(th)
    q = 1.0 - lam**2 * s**2
    sq = np.sqrt(q)
    x = r * (1.0 - c) + conrod_m * (1.0 - sq)
    dx = r * s * (1.0 + lam * c / sq)
    d2x = r * (c + lam * (c**2 - s**2) / sq + lam**3 * s**2 * c**2 / q**1.5)
    return x, dx, d2x


def inertia_map(
    bore_m: float,
    stroke_m: float,
    conrod_m: float,
    m_rec_kg: float,
    n_cyl: int = 4,
    firing_order: tuple[int, ...] = (1, 3, 4, 2),
    n_points: int = 720,
) -> np.ndarray:
    """Inertia torque map g_in(theta) [N m s^2/rad^2]: torque of the reciprocating masses = g_in * omega^2.

    Per cylinder T_i = -m_rec omega^2 x'' x' (the crank supplies the power that accelerates the piston),
    evaluated at the cylinder's own angle theta - phase_i.  bore_m does not enter the kinematics; it is
    taken so the signature names the whole geometry.
    """
    if bore_m <= 0 or stroke_m <= 0 or conrod_m <= 0.5 * stroke_m or m_rec_kg < 0:
        raise ValueError("inertia_map: need bore, stroke > 0, conrod > stroke/2, m_rec >= 0")
    theta = np.arange(n_points) * (FOUR_PI / n_points)
    g = np.zeros(n_points)
    for phase in cylinder_phase_offsets_rad(n_cyl, firing_order):
        _, dx, d2x = slider_crank(theta - phase, stroke_m, conrod_m)
        g -= m_rec_kg * d2x * dx
    return g


@helper
def map_index(n, theta_rad):
    """(i, j, frac): theta between samples i and j = i + 1 (mod n) of an n-point map spanning 4*pi;
    theta any real (large, negative)."""
    pos = theta_rad * (n / FOUR_PI)
    pos = pos - n * math.floor(pos / n)
    if pos >= n:  # pos rounds up to n for tiny negative theta
        pos -= n
    i = int(pos)
    j = i + 1
    if j >= n:
        j = 0
    return i, j, pos - i


@helper
def map_value(table, theta_rad):
    """Periodic linear interpolation of a crank-angle map spanning 4*pi."""
    i, j, frac = map_index(table.shape[0], theta_rad)
    return table[i] + frac * (table[j] - table[i])


@helper
def combustion_pulse(theta_rad, k_c, first, g_c):
    """Combustion pulse [N m]: sum_j k_c[first + j] * g_c[j](theta) over the basis maps g_c (n_basis, n),
    which share their angle grid: one index for all."""
    i, k, frac = map_index(g_c.shape[1], theta_rad)
    out = 0.0
    for j in range(g_c.shape[0]):
        out += k_c[first + j] * (g_c[j, i] + frac * (g_c[j, k] - g_c[j, i]))
    return out


@helper
def _bracket(grid, v):
    """Index i and weight w with v = (1-w) grid[i] + w grid[i+1], clamped to the grid ends."""
    n = grid.shape[0]
    if v <= grid[0]:
        return 0, 0.0
    if v >= grid[n - 1]:
        return n - 2, 1.0
    i = np.searchsorted(grid, v) - 1
    return i, (v - grid[i]) / (grid[i + 1] - grid[i])


@helper
def kc_bracket(speed_rpm, pedal, kc_speed_rpm, kc_pedal):
    """Grid cell and weights (i, wi, j, wj) of (speed, pedal): the basis maps share the grid, so one
    search serves them all (kc_value)."""
    i, wi = _bracket(kc_speed_rpm, speed_rpm)
    j, wj = _bracket(kc_pedal, pedal)
    return i, wi, j, wj


@helper
def kc_lookup(speed_rpm, pedal, kc_speed_rpm, kc_pedal, kc_table):
    """Combustion modulation factor k_c [N m]: bilinear in (speed, pedal), clamped outside the grid."""
    i, wi, j, wj = kc_bracket(speed_rpm, pedal, kc_speed_rpm, kc_pedal)
    return kc_value(kc_table, i, wi, j, wj)


@helper
def kc_value(kc_table, i, wi, j, wj):
    """k_c of one basis map in the cell kc_bracket found."""
    a = kc_table[i, j] + wj * (kc_table[i, j + 1] - kc_table[i, j])
    b = kc_table[i + 1, j] + wj * (kc_table[i + 1, j + 1] - kc_table[i + 1, j])
    return a + wi * (b - a)


class EtpMaps(NamedTuple):
    g_c: np.ndarray  # (n_basis, n_points) combustion basis maps, each zero mean, max |g_c,j| = 1
    g_c_misfire: np.ndarray  # (n_cyl, n_basis, n_points) [i]: the basis with cylinder i+1 misfiring
    kc_speed_rpm: np.ndarray  # (n_speed,) strictly increasing
    kc_pedal: np.ndarray  # (n_pedal,) strictly increasing, within 0..1
    kc_table: np.ndarray  # (n_basis, n_speed, n_pedal) k_c,j [N m]; pulse = sum_j k_c,j g_c,j(theta)
    provenance: dict


def _sig6(a: np.ndarray):
    """Nested lists rounded to 6 significant digits (keeps the file small, far below sensor accuracy)."""
    return np.vectorize(lambda v: float(f"{v:.6g}"), otypes=[float])(np.asarray(a, dtype=float)).tolist()


def save_etp_maps(path, maps: EtpMaps, provenance: dict) -> None:
    _validate(
        str(path), {k: np.asarray(v, dtype=float) for k, v in maps._asdict().items() if k != "provenance"}
    )
    doc = {
        "format": MAP_FORMAT,
        "version": MAP_VERSION,
        "n_points": int(maps.g_c.shape[1]),
        "n_basis": int(maps.g_c.shape[0]),
        "angle_convention": "sample k at theta = k*720/n_points deg, 0 = TDC firing of cylinder 1",
        "g_c": _sig6(maps.g_c),
        "g_c_misfire": _sig6(maps.g_c_misfire),
        "kc_speed_rpm": _sig6(maps.kc_speed_rpm),
        "kc_pedal": _sig6(maps.kc_pedal),
        "kc_table": _sig6(maps.kc_table),
        "provenance": provenance,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, separators=(",", ":")) + "\n")


def _validate(where: str, arr: dict) -> None:
    def fail(key, msg):
        raise ValueError(f"{where}: key '{key}': {msg}")

    for key, a in arr.items():
        if not np.all(np.isfinite(a)):
            fail(key, "contains non-finite values")
    g_c = arr["g_c"]
    if g_c.ndim != 2 or not 1 <= g_c.shape[0] <= N_KC_MAX or g_c.shape[1] < 8:
        fail("g_c", f"expected (n_basis <= {N_KC_MAX}, n_points >= 8) basis maps, got shape {g_c.shape}")
    if np.any(np.abs(g_c.mean(axis=1)) > 1e-3 * np.maximum(np.abs(g_c).max(axis=1), 1e-12)):
        fail("g_c", "a basis map's mean is not zero (the mean torque travels separately)")
    mis = arr["g_c_misfire"]
    if mis.ndim != 3 or mis.shape[1:] != g_c.shape or mis.shape[0] < 1:
        fail("g_c_misfire", f"expected (n_cyl, {g_c.shape[0]}, {g_c.shape[1]}), got shape {mis.shape}")
    for key in ("kc_speed_rpm", "kc_pedal"):
        g = arr[key]
        if g.ndim != 1 or g.size < 2 or np.any(np.diff(g) <= 0):
            fail(key, "expected a strictly increasing 1-D grid of >= 2 points")
    if arr["kc_pedal"][0] < 0 or arr["kc_pedal"][-1] > 1:
        fail("kc_pedal", "pedal grid must lie within 0..1")
    shape = (g_c.shape[0], arr["kc_speed_rpm"].size, arr["kc_pedal"].size)
    if arr["kc_table"].shape != shape:
        fail("kc_table", f"expected shape {shape} (basis x speed x pedal), got {arr['kc_table'].shape}")


def load_etp_maps(path) -> EtpMaps:
    """Read and validate an ETP map file; errors name the file and the offending key."""
    where = str(path)
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{where}: cannot read ETP map file: {e}") from e
    if not isinstance(doc, dict) or doc.get("format") != MAP_FORMAT:
        raise ValueError(f"{where}: key 'format': expected '{MAP_FORMAT}'")
    if doc.get("version") != MAP_VERSION:
        raise ValueError(f"{where}: key 'version': expected {MAP_VERSION}, got {doc.get('version')!r}")
    arr = {}
    for key in ("g_c", "g_c_misfire", "kc_speed_rpm", "kc_pedal", "kc_table"):
        if key not in doc:
            raise ValueError(f"{where}: key '{key}': missing")
        try:
            arr[key] = np.asarray(doc[key], dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: key '{key}': not a numeric array ({e})") from e
    shape = arr["g_c"].shape
    if arr["g_c"].ndim != 2 or doc.get("n_points") != shape[1] or doc.get("n_basis") != shape[0]:
        raise ValueError(f"{where}: keys 'n_basis', 'n_points': {doc.get('n_basis')!r} x {doc.get('n_points')!r} "
                         f"do not match g_c's shape {shape}")
    _validate(where, arr)
    prov = doc.get("provenance")
    if not isinstance(prov, dict):
        raise ValueError(f"{where}: key 'provenance': expected an object")
    return EtpMaps(provenance=prov, **{k: np.ascontiguousarray(v) for k, v in arr.items()})
