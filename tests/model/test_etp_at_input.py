"""The torque pulse reaches the transmission input with its shape (DESIGN 3.2, 4), and the identified
maps round-trip: the bench driven with them reproduces the stand-in engine's crank torque."""

import math

import numpy as np
import pytest

from rt_worker import paramset, scenario, sim
from rt_worker.analysis.orders import map_orders, order_spectrum
from rt_worker.etp import standin_engine
from rt_worker.model.torque_pulse import N_KC_MAX, combustion_pulse, cylinder_phase_offsets_rad, map_value


def steady_run(rpm: float, pedal: float, misfire: int = 0, gear: int = 3, j_motor_eq_je: bool = True):
    """Steady run, outputs held. j_motor_eq_je (default): the rotor has the engine's inertia, so eq. 2 is the
    identity and the air-gap torque is the engine's crank torque, the maps as played; with the reference
    J_motor the drive plays them scaled by J_m/J_e (side.py) and only the shaft's pulse is the engine's."""
    p = paramset.load()
    overrides = {"input_dyno.rotor_inertia_kg_m2": p.model.engine.inertia_kg_m2} if j_motor_eq_je else {}
    gp = p.bench.gearbox
    w_wheel = rpm * np.pi / 30 / (gp.gear_ratios[gear - 1] * gp.final_drive)
    events = [{"t_s": 0, "force_gear": gear}] + ([{"t_s": 0.5, "misfire": misfire}] if misfire else [])
    sc = scenario.parse({
        "name": f"etp-{rpm:.0f}", "overrides": overrides, "profile": {"pedal": [[0, pedal]], "selector": [[0, "D"]]},
        "output_hold": [[0, w_wheel]], "events": events, "duration_s": 3.0,
        "initial": {"speed_kmh": w_wheel * p.model.vehicle.wheel_radius_m * 3.6, "gear": gear},
        "recording": {"rate_hz": 4000}})
    tr = sim.simulate(sc).trace
    return tr[tr["time_s"] > 2.0], p


def _factors(tr):
    return np.stack([tr[f"combustion_mod_{j + 1}_nm"] for j in range(N_KC_MAX)], axis=1)


@pytest.mark.parametrize("rpm", [2000.0, 6000.0])
def test_pulse_orders_at_input_match_maps(rpm):
    tr, p = steady_run(rpm, 0.6)
    theta = np.unwrap(tr["crank_angle_rad"], period=4 * np.pi)
    w = tr["engine_speed_rpm"] * np.pi / 30
    assert abs(np.mean(tr["engine_speed_rpm"]) - rpm) < 0.03 * rpm
    # what the maps say the drive should add to the mean, at the recorded angle, speed and k_c
    bp = p.bench
    expected = np.array([map_value(bp.g_in, th) * wi**2 + combustion_pulse(th, kc, 0, bp.g_c)
                         for th, wi, kc in zip(tr["crank_angle_rad"], w, _factors(tr), strict=True)])
    got = order_spectrum(theta, tr["input_torque_airgap_nm"], orders=(2, 4, 6))
    want = order_spectrum(theta, expected, orders=(2, 4, 6))
    for order in (2, 4, 6):
        assert want[order][0] > 5.0                          # a real pulse to compare
        assert abs(got[order][0] - want[order][0]) / want[order][0] < 0.05, order
        assert abs((got[order][1] - want[order][1] + 180) % 360 - 180) < 5.0, order


# between the identification grid's nodes, low to high speed, light to full load
def _cycle_average(tr, y, n=360):
    """y averaged over the whole 720-deg cycles of the trace, on n crank-angle points from 0 deg: what is
    synchronous with the crank (the pulse), without the bench's slow mean-torque dynamics."""
    theta = np.unwrap(tr["crank_angle_rad"], period=4 * np.pi)
    start = math.ceil(theta[0] / (4 * np.pi)) * 4 * np.pi
    n_cyc = int((theta[-1] - start) // (4 * np.pi))
    grid = start + np.arange(n_cyc * n) * (4 * np.pi / n)
    return np.interp(grid, theta, y).reshape(n_cyc, n).mean(axis=0)


# between the identification grid's nodes, low to high speed, light to full load
@pytest.mark.parametrize("rpm, pedal", [(1250.0, 0.25), (2750.0, 0.9), (4250.0, 0.45), (5750.0, 0.7)])
def test_identified_maps_reproduce_the_standin_engine_at_the_input(rpm, pedal):
    """Round trip: stand-in recordings -> identification -> maps/etp/etp_maps.json -> the RT model and the
    drive playing them -> air-gap torque at the transmission input, against the stand-in's own crank
    torque at the same angles and speed, both sampled and cycle-averaged alike. Means differ by design
    (the RT engine map makes the mean), so the zero-mean parts are compared: NRMSE and orders 2, 4, 6
    within the identification's bounds."""
    tr, _ = steady_run(rpm, pedal)
    speed = float(np.mean(tr["engine_speed_rpm"]))
    bench = _cycle_average(tr, tr["input_torque_airgap_nm"])
    engine = _cycle_average(tr, standin_engine.crank_torque(tr["crank_angle_rad"], speed, pedal))
    bench -= bench.mean()
    engine -= engine.mean()
    nrmse = np.sqrt(np.mean((bench - engine) ** 2)) / np.std(engine)
    assert nrmse < 0.05
    got, want = map_orders(bench, (2, 4, 6)), map_orders(engine, (2, 4, 6))
    biggest = max(a for a, _ in want.values())
    for order in (2, 4, 6):
        a, ph = want[order]
        if a < 0.05 * biggest:  # an order near zero has no meaningful phase (validate.ORDER_SIGNIFICANCE)
            continue
        assert abs(got[order][0] - a) / a < 0.05, order
        assert abs((got[order][1] - ph + 180) % 360 - 180) < 5.0, order


@pytest.mark.parametrize("cyl", [1, 3])
def test_misfire_shows_half_order_and_the_missing_pulse_at_its_cylinder(cyl):
    normal, _ = steady_run(2000.0, 0.6)
    miss, _ = steady_run(2000.0, 0.6, misfire=cyl)

    def half(tr):
        theta = np.unwrap(tr["crank_angle_rad"], period=4 * np.pi)
        spec = order_spectrum(theta, tr["input_torque_airgap_nm"], orders=(0.5, 2))
        return spec[0.5][0], spec[2][0]

    h_norm, o2 = half(normal)
    h_miss, _ = half(miss)
    assert h_norm < 0.02 * o2
    assert h_miss > 10.0 * h_norm and h_miss > 20.0
    # the torque missing over the cycle: in the misfiring cylinder's power stroke (TDC .. +180 deg)
    deficit = (_cycle_average(normal, normal["input_torque_airgap_nm"])
               - _cycle_average(miss, miss["input_torque_airgap_nm"]))
    deficit -= np.median(deficit)  # the lost mean comes off everywhere
    deg = np.arange(deficit.size) * 2.0
    tdc = np.degrees(cylinder_phase_offsets_rad(4, (1, 3, 4, 2)))
    stroke = [deficit[(deg - t) % 720 < 180].sum() for t in tdc]
    assert int(np.argmax(stroke)) == cyl - 1
    assert stroke[cyl - 1] > 3.0 * max(s for i, s in enumerate(stroke) if i != cyl - 1)


@pytest.mark.parametrize("rpm, pedal", [(1250.0, 0.3), (3000.0, 0.6)])
def test_pulse_at_the_input_shaft_is_the_engines_with_a_heavier_rotor(rpm, pedal):
    """With J_motor > J_e the drive plays the pulse scaled by J_m/J_e (eq. 2 on the whole torque), so the
    input shaft sees the pulse it would behind the engine itself (the run with J_motor = J_e); unscaled it
    got (J_e + J_load)/(J_m + J_load) of it, 75 %. Order 2 (firing), within what the ~1.4 ms delay of the
    shaft-torque feedback through eq. 2 leaves (issue 13, observation 1)."""
    orders = {}
    for same in (True, False):
        tr, _ = steady_run(rpm, pedal, j_motor_eq_je=same)
        theta = np.unwrap(tr["crank_angle_rad"], period=4 * np.pi)
        orders[same] = order_spectrum(theta, tr["input_shaft_torque_nm"], orders=(2,))[2]
    (a_eng, ph_eng), (a_bench, ph_bench) = orders[True], orders[False]
    assert a_eng > 10.0                                  # a real pulse to compare
    assert abs(a_bench / a_eng - 1.0) < 0.10, (a_bench, a_eng)
    assert abs((ph_bench - ph_eng + 180) % 360 - 180) < 10.0
