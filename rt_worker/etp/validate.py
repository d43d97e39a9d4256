"""Validation of identified ETP maps on recordings they were not built from (the paper's Fig. 4).

The reconstruction is what the drive would play at that point: the recorded mean torque (the RT model
commands the mean; the maps are zero-mean) + the inertia pulse g_in * omega^2 + sum_j k_c,j g_c,j with
k_c,j interpolated exactly as the RT model does, seen through the same torque sensor as the recording.
It is compared with the cycle-averaged recording (cycle-to-cycle variation and noise are not part of a
map; their size is reported as the cycle spread).

NRMSE = rms(reconstructed - measured) / rms(measured - its mean): the error relative to the pulse
itself, not to the (much larger) range including the mean. Orders 2, 4 and 6 (per crank revolution)
are compared in amplitude (relative) and phase; an order carrying less than ORDER_SIGNIFICANCE of the
largest of them at that point is reported but not judged (its phase is then meaningless).
"""

from __future__ import annotations

import numpy as np

from rt_worker.analysis.orders import map_orders
from rt_worker.etp.identify import PointPulse, factors_at
from rt_worker.model.torque_pulse import EtpMaps

ORDERS = (2, 4, 6)
ORDER_SIGNIFICANCE = 0.05


def reconstruct(maps: EtpMaps, p: PointPulse) -> dict[str, np.ndarray]:
    """Parts of the reconstruction at p's operating point, each as the sensor sees it [N m]."""
    k = factors_at(maps, p.speed_rpm, p.pedal)
    g = maps.g_c if p.misfire_cylinder == 0 else maps.g_c_misfire[p.misfire_cylinder - 1]
    comb = k @ g

    def seen(x):
        return np.fft.irfft(np.fft.rfft(x) * p.sensor_gain, x.size)

    return {"mean": np.full(comb.size, p.mean_nm), "inertia": seen(p.inertia), "combustion": seen(comb),
            "total": p.mean_nm + seen(p.inertia + comb)}


def point_metrics(maps: EtpMaps, p: PointPulse) -> dict:
    rec = reconstruct(maps, p)["total"]
    meas = p.measured
    nrmse = float(np.sqrt(np.mean((rec - meas) ** 2)) / max(np.std(meas), 1e-9))
    om, orr = map_orders(meas, ORDERS), map_orders(rec, ORDERS)
    biggest = max(om[o][0] for o in ORDERS)
    orders = {}
    for o in ORDERS:
        a_m, ph_m = om[o]
        a_r, ph_r = orr[o]
        orders[o] = {"amp_meas_nm": a_m, "amp_rec_nm": a_r, "amp_err": (a_r - a_m) / max(a_m, 1e-9),
                     "phase_err_deg": float((ph_r - ph_m + 180.0) % 360.0 - 180.0),
                     "significant": bool(a_m >= ORDER_SIGNIFICANCE * biggest)}
    return {"source": p.source, "speed_rpm": p.speed_rpm, "pedal": p.pedal, "misfire_cylinder": p.misfire_cylinder,
            "nrmse": nrmse, "cycle_spread_nm": p.cycle_spread_nm, "orders": orders}


def summarize(metrics: list[dict]) -> dict:
    """The figures `til etp identify --json` reports over a set of points (worst case over significant orders)."""
    if not metrics:
        return {"points": 0}
    nr = np.array([m["nrmse"] for m in metrics])
    out = {"points": len(metrics), "nrmse_max": float(nr.max()), "nrmse_mean": float(nr.mean()),
           "worst_point": metrics[int(nr.argmax())]["source"],
           "order_amplitude_error": {}, "order_phase_error_deg": {}}
    for o in ORDERS:
        sig = [m["orders"][o] for m in metrics if m["orders"][o]["significant"]]
        amp = [abs(s["amp_err"]) for s in sig]
        ph = [abs(s["phase_err_deg"]) for s in sig]
        out["order_amplitude_error"][str(o)] = {"max": max(amp, default=0.0), "mean": float(np.mean(amp or [0.0])),
                                                "points_judged": len(sig)}
        out["order_phase_error_deg"][str(o)] = {"max": max(ph, default=0.0), "mean": float(np.mean(ph or [0.0])),
                                                "points_judged": len(sig)}
    return out
