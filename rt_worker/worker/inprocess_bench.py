"""The `inprocess` bench adapter: this process's SimulatedBench (bench/plant.py) and the TCU's CAN node.

Its tick is the til-sim step's bench part (sim.PART_BENCH) between the TCU node's receive and send; on
the batch clock and in the compiled real-time loop the runner does not call it: those run the plant themselves
(in_process_plant).
"""

from __future__ import annotations

from rt_worker import sim
from rt_worker.bench.interface import Bench
from rt_worker.worker.can_bus import CanNode


class InProcessBench(Bench):
    in_process_plant = True
    remote_tcu = False

    def __init__(self, settings=None):
        self.tcu: CanNode | None = None

    def connect(self, s, can) -> None:
        self.s = s
        self.tcu = CanNode("TCU", can)

    def exchange(self, tick: int, b, row) -> bool:
        self.tcu.receive_into(b.tcu_rx)
        self.s.tick_part(sim.PART_BENCH, tick)   # (b, row: the run's s.buf, s.row)
        self.tcu.send_due(tick, b.tcu_tx)
        return True

    @property
    def tcu_stats(self) -> dict | None:
        return self.tcu.stats if self.tcu is not None else None

    def close(self) -> None:
        if self.tcu is not None:
            self.tcu.close()
