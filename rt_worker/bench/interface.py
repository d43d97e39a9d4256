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
    """A test bed as the worker's tick loop sees it (worker/runner.py). Adapters are chosen by name
    (worker/bench_adapters.py: built-ins `inprocess` and `udp`, others through the `til.benches` entry-point
    group); the loop never asks which one it has. A factory gets the run's BenchSettings and returns one.

    Life of an adapter, once per run:
      connect(s, can)   at load: set the bench up for Simulation s (a remote bench: handshake and init);
                        `can` is the ECU's bus, which a TCU on the bench side must share
      warm_up()         at start, before the first paced tick: a remote bench proves it answers in time
      exchange(...)     every tick, between the model half and the finish half (the tick order of sim.py)
      end()             after the last tick (the closing safe stop included): the bench's own report
      close()           always, also after a failed load

    Class attributes the loop reads:
      in_process_plant  True only for this process's compiled SimulatedBench (s.params.bench, s.ps): the batch
                        clock then runs whole blocks of the til-sim step (the compiled loop) without calling exchange
      remote_tcu        True: the TCU lives with the bench, so the ECU's CAN bus must leave this process
                        (not python-can's `virtual`); False: the adapter runs the TCU's CAN node itself
      compiled_link     True: the adapter speaks docs/bench-protocol.md, so the real-time clock runs the
                        exchange inside the compiled loop (worker/paced.py) from link_arrays(), and hands the
                        counters back through absorb_link(); exchange() then serves the other clocks
    """

    in_process_plant = False
    remote_tcu = True
    compiled_link = False

    @abstractmethod
    def connect(self, s, can) -> None:
        """Set up for the run of Simulation s, whose ECU is on CAN bus `can` (a worker.can_bus.BusConfig)."""

    def warm_up(self) -> None:  # noqa: B027 - optional: a bench in this process needs none
        """Before the first paced tick; raise (a clear message) if the bench cannot keep the tick rate."""

    @abstractmethod
    def exchange(self, tick: int, b, row: np.ndarray) -> bool:
        """One tick: send b.setp (N_SETPOINTS, the model half's setpoints); fill b.meas (N_MEASUREMENTS) and the
        sim.BENCH_CHANNELS of the trace row. An in-process bench also runs the TCU's CAN node and the TCU
        emulation signals b.tcu_rx / b.tcu_tx. False: no answer this tick (b.meas keeps the last one)."""

    def link_arrays(self) -> tuple:
        """compiled_link adapters: run_paced's link arguments (worker/paced.make_link) for the connected link."""
        raise NotImplementedError(f"{type(self).__name__} has no compiled link")

    def absorb_link(self, lk: np.ndarray) -> None:  # noqa: B027 - only compiled_link adapters have one
        """compiled_link adapters: take the compiled loop's link counters (paced.LK_*) back after the loop."""

    @property
    def link_failed(self) -> bool:
        """True once the link is lost for good: the loop stops calling exchange and faults the run."""
        return False

    @property
    def failure(self) -> str | None:
        """Why the link failed (for the run's end state), None while it has not."""
        return None

    @property
    def tcu_stats(self) -> dict | None:
        """The TCU's CAN counters (its node's stats), wherever the TCU runs; None if unknown."""
        return None

    def end(self) -> dict:
        """After the last tick: the bench's own end report (kept as WorkerRun.bench_report)."""
        return {}

    def summary(self) -> dict:
        """Items for the run summary: a bench that holds its own plant gives what the model side cannot know
        (energy_balance_error, energy_j, final_gear; None if unknown) and its link counters ("bench_link")."""
        return {}

    def close(self) -> None:  # noqa: B027 - optional: not every bench holds resources
        """Release sockets and CAN nodes; called once, after end() or after a failed load."""
