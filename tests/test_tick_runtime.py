"""The tick runs without numba's runtime (sim.NO_NRT): no refcount traffic in the 4 kHz loop, and an
allocation added to the tick fails to compile instead of slowing it (issue 13's speed, the no-allocation rule)."""

import numpy as np
import pytest
from numba import njit
from numba.core.errors import NumbaError

from rt_worker import sim
from rt_worker.worker import bench_serve, paced, ticks, wire

ENTRY_POINTS = [sim.run_ticks, ticks.tick_model, ticks.bench_tick, ticks.tick_finish, bench_serve.serve_ticks,
                paced.run_paced, paced.empty_loop, wire.pack_request, wire.parse_reply, wire.parse_request,
                wire.pack_reply, wire.udp_send, wire.udp_recv, wire.udp_recvfrom, wire.udp_sendto]


@pytest.mark.parametrize("fn", ENTRY_POINTS, ids=lambda f: f.py_func.__name__)
def test_every_tick_entry_point_runs_without_the_numba_runtime(fn):
    assert fn.targetoptions.get("_nrt") is False


def test_an_allocation_in_a_tick_without_the_runtime_does_not_compile():
    @njit(_nrt=False)
    def allocates(n):
        return np.zeros(n).sum()

    with pytest.raises(NumbaError):
        allocates(3)
