"""The `inprocess` bench adapter: this process's SimulatedBench (bench/plant.py) and the TCU's CAN node.

Its tick is the til-sim step's bench part (worker/ticks.bench_tick) between the TCU node's receive and send; on
the batch clock the runner does not call it but runs sim.run_ticks in blocks (in_process_plant).
"""

from __future__ import annotations

from rt_worker.bench.interface import Bench
from rt_worker.worker import ticks
from rt_worker.worker.can_bus import CanNode


class InProcessBench(Bench):
    in_process_plant = True
    remote_tcu = False

    def __init__(self, settings=None):
        self.tcu: CanNode | None = None

    def connect(self, s, can) -> None:
        self.bp, self.ps = s.params.bench, s.ps
        self.tcu = CanNode("TCU", can)

    def exchange(self, tick: int, b, row) -> bool:
        self.tcu.receive_into(b.tcu_rx)
        ticks.bench_tick(self.bp, self.ps, b, row)
        self.tcu.send_due(tick, b.tcu_tx)
        return True

    @property
    def tcu_stats(self) -> dict | None:
        return self.tcu.stats if self.tcu is not None else None

    def close(self) -> None:
        if self.tcu is not None:
            self.tcu.close()
