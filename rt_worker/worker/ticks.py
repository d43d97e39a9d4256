"""The worker's numba entry points: the same tick halves as the batch loop (sim.run_ticks), cut where the
worker does its Python I/O (the CAN bus between the model and the bench, the bench link itself).

Order within a tick, as in sim.run_ticks: model half -> ECU frames to the TCU -> bench -> TCU frames to
the ECU -> the model's trace channels, accumulators and limit check. With the in-process bench and the
in-process TCU on a `virtual` bus that order and the cantools-exact CAN nodes make the worker's trace
bit-identical to `til sim`.
"""

from __future__ import annotations

from numba import njit

from rt_worker import sim
from rt_worker.bench import plant


@njit(**sim.NO_NRT)
def tick_model(mp, ms, prog, sp, st, tick, b):
    sim.model_half(mp, ms, prog, sp, st, tick, b)


@njit(**sim.NO_NRT)
def bench_tick(bp, ps, b, row):
    """The simulated bench's tick: plant step and its trace channels. The in-process bench adapter calls it
    (worker/inprocess_bench.py), the bench server's loop calls it (worker/bench_serve.py; LLVM inlines it there,
    rt_worker/jit.py)."""
    plant.step(bp, ps, b.setp, b.tcu_rx, b.meas, b.tcu_tx, sim.DT)
    sim.record_bench(row, ps)


@njit(**sim.NO_NRT)
def tick_finish(ms, sp, st, b, tick, row, ring, ring_row):
    """The rest of the tick once the bench has answered: b.meas and the BENCH_CHANNELS of row are filled."""
    sim.finish_half(ms, sp, st, b, tick, row)
    for c in range(row.shape[0]):
        ring[ring_row, c] = row[c]
