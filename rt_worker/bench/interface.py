"""The Bench interface: the only signals the model side exchanges with a test bed (DESIGN 1).

Setpoints go to the drives over the fiber link at the tick rate; measurements come back from the
encoders and torque meters. CAN to the TCU travels beside it (model/can_link.py). A SimulatedBench
(bench/plant.py) implements this with plant models; a hardware adapter implements the same arrays
against real drives, so model code never knows which it has.
"""

from abc import ABC, abstractmethod

import numpy as np

from rt_worker.model.torque_pulse import N_KC_MAX

# setpoints, model -> bench
SP_IN_TORQUE_MEAN_NM = 0     # input dyno mean torque setpoint
SP_IN_INERTIA_MOD = 1        # inertia-pulse modulation, (J_m/J_e) omega^2 [rad^2/s^2] (side.py: eq. 2 on the pulse)
SP_IN_PULSE_MAP = 2          # 0: normal combustion maps, n: misfire maps of cylinder n
SP_IN_PULSE_ON = 3           # 1: the drive plays the crank-angle maps
SP_OUT_SPEED_L = 4           # left output dyno speed setpoint [rad/s]
SP_OUT_SPEED_R = 5           # right output dyno speed setpoint [rad/s]
SP_SELECTOR = 6              # shift-lever actuator: 0 P, 1 R, 2 N, 3 D
SP_IN_KC = 7                 # first of N_KC_MAX combustion modulation factors k_c,j [N m], one per basis map
N_SETPOINTS = SP_IN_KC + N_KC_MAX

# measurements, bench -> model
M_IN_SPEED = 0               # input dyno encoder speed [rad/s] (mean over the tick)
M_IN_TORQUE = 1              # input shaft torque meter [N m]
M_CRANK_ANGLE = 2            # encoder angle [rad], 0 = cylinder 1 firing TDC, over 0..4 pi
M_OUT_TORQUE_L = 3           # left half-shaft torque meter [N m]
M_OUT_TORQUE_R = 4
M_OUT_SPEED_L = 5            # left output dyno encoder speed [rad/s]
M_OUT_SPEED_R = 6
N_MEASUREMENTS = 7


class Bench(ABC):
    """A test bed as the model side sees it: write setpoints, advance one tick, read measurements."""

    @abstractmethod
    def exchange(self, setpoints: np.ndarray, can_to_tcu: np.ndarray, measurements: np.ndarray,
                 can_from_tcu: np.ndarray) -> None:
        """Send this tick's setpoints and ECU CAN signals; fill in the measurements and TCU signals."""
