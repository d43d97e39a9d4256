"""The one signal schema (openpilot's cereal, DESIGN 2): every traced channel is declared here once,
with its unit, topic and description. The trace block dtype, the recorder's column indices and later
the MCAP schemas, rerun entity paths and the API's channel list are all derived from this table.

Topics group channels by what they are and how fast they need recording (the archive keeps a rate per
topic): `input_dyno` holds what the torque pulse is seen in (air-gap and shaft torque, crank angle),
`input_dyno_command` what the model commands the drive (mean setpoint, the k_c factors of the maps).

SI units; where a channel is not SI, the unit is in its name (engine_speed_rpm, vehicle_speed_kmh).

`discrete`: the channel takes values from a set (a gear, a phase, a mode, a flag, a cylinder number), so a
value between two samples is the earlier sample's (sample-and-hold), never an interpolation of the two; every
other channel is continuous (the CSV export interpolates it linearly, backend/services/exports.py).
"""

from collections import namedtuple

import numpy as np

from rt_worker.model.torque_pulse import N_KC_MAX

Signal = namedtuple("Signal", "name unit topic description discrete", defaults=(False,))

SIGNALS = (
    Signal("time_s", "s", "clock", "simulation time"),
    Signal("vehicle_speed_kmh", "km/h", "vehicle", "vehicle speed"),
    Signal("schedule_speed_kmh", "km/h", "vehicle", "drive-cycle target speed (NaN without a cycle)"),
    Signal("distance_m", "m", "vehicle", "distance travelled"),
    Signal("acceleration_mps2", "m/s^2", "vehicle", "vehicle acceleration"),
    Signal("grade_pct", "%", "road", "road grade"),
    Signal("mu_left", "-", "road", "peak friction under the left front wheel"),
    Signal("mu_right", "-", "road", "peak friction under the right front wheel"),
    Signal("pedal", "-", "driver", "accelerator pedal 0..1"),
    Signal("brake", "-", "driver", "brake demand 0..1"),
    Signal("selector", "-", "driver", "selector 0 P, 1 R, 2 N, 3 D", discrete=True),
    Signal("engine_speed_rpm", "rpm", "engine", "engine (input dyno) speed"),
    Signal("engine_torque_mean_nm", "N m", "engine", "mean engine torque after the lag, before the cut"),
    Signal("torque_cut_nm", "N m", "engine", "torque cut applied on the TCU's request"),
    Signal("input_torque_setpoint_nm", "N m", "input_dyno_command", "mean torque setpoint sent to the drive"),
    Signal("input_torque_airgap_nm", "N m", "input_dyno", "air-gap torque incl. the pulse"),
    Signal("input_shaft_torque_nm", "N m", "input_dyno", "input shaft torque meter"),
    Signal("crank_angle_rad", "rad", "input_dyno", "crank angle, 0..4 pi"),
    *[Signal(f"combustion_mod_{j + 1}_nm", "N m", "input_dyno_command",
             f"combustion modulation (J_m/J_e) k_c,{j + 1} sent to the drive")
      for j in range(N_KC_MAX)],
    Signal("turbine_speed_rpm", "rpm", "transmission", "turbine speed"),
    Signal("gear", "-", "transmission", "engaged gear (-1 R, 0 N/P)", discrete=True),
    Signal("gear_request", "-", "transmission", "ECU gear request", discrete=True),
    Signal("shift_phase", "-", "transmission", "0 none, 1 fill, 2 torque, 3 inertia, 4 end", discrete=True),
    Signal("lockup_state", "-", "transmission", "0 open, 1 slipping, 2 locked", discrete=True),
    Signal("torque_reduction_request", "-", "transmission", "TCU asks the ECU for a cut", discrete=True),
    Signal("oncoming_capacity_nm", "N m", "transmission", "sum of shift-clutch capacities"),
    Signal("output_speed_rad_s", "rad/s", "transmission", "differential carrier speed"),
    Signal("halfshaft_torque_left_nm", "N m", "output_dyno", "left half-shaft torque meter"),
    Signal("halfshaft_torque_right_nm", "N m", "output_dyno", "right half-shaft torque meter"),
    Signal("output_dyno_speed_left_rad_s", "rad/s", "output_dyno", "left output dyno speed"),
    Signal("output_dyno_speed_right_rad_s", "rad/s", "output_dyno", "right output dyno speed"),
    Signal("wheel_speed_left_rad_s", "rad/s", "wheels", "left wheel speed (dyno setpoint)"),
    Signal("wheel_speed_right_rad_s", "rad/s", "wheels", "right wheel speed (dyno setpoint)"),
    Signal("wheel_slip_left", "-", "wheels", "left slip ratio (r w - v)/max(|r w|, |v|, 0.5 m/s)"),
    Signal("wheel_slip_right", "-", "wheels", "right slip ratio"),
    Signal("tire_force_left_n", "N", "wheels", "left longitudinal tire force"),
    Signal("tire_force_right_n", "N", "wheels", "right longitudinal tire force"),
    Signal("tire_mode_left", "-", "wheels", "left wheel automaton: 0 ROLL, 1 SLIP", discrete=True),
    Signal("tire_mode_right", "-", "wheels", "right wheel automaton: 0 ROLL, 1 SLIP", discrete=True),
    Signal("brake_torque_left_nm", "N m", "wheels", "left front brake torque"),
    Signal("misfire_cylinder", "-", "engine", "0 none, n: cylinder n misfires", discrete=True),
)

NAMES = tuple(s.name for s in SIGNALS)
if len(set(NAMES)) != len(NAMES):
    raise RuntimeError("duplicate signal name in the schema")

# channel indices as compile-time constants for numba: CH.engine_speed_rpm -> column
CH = namedtuple("Channels", NAMES)(*range(len(NAMES)))
N_CHANNELS = len(NAMES)

# a trace block: one row per sample, every channel float64
TRACE_DTYPE = np.dtype([(n, np.float64) for n in NAMES])


def as_records(block: np.ndarray) -> np.ndarray:
    """View a (rows, N_CHANNELS) float64 block as a structured array with the schema's fields."""
    return np.ascontiguousarray(block).view(TRACE_DTYPE).reshape(-1)


def by_name(name: str) -> Signal:
    for s in SIGNALS:
        if s.name == name:
            return s
    raise KeyError(f"unknown signal '{name}'")
