"""The tick runs without numba's runtime (sim.NO_NRT): no refcount traffic in the 4 kHz loop, and an
allocation added to the tick fails to compile instead of slowing it (issue 13's speed, the no-allocation rule)."""

import re

import numpy as np
import pytest
from numba import njit
from numba.core.errors import NumbaError

from rt_worker import jit
from rt_worker.worker import bench_serve, paced, wire

ENTRY_POINTS = [bench_serve.serve_ticks,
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


def _calls_by_function(llvm: str) -> dict[str, set[str]]:
    """{function defined in the LLVM module: the names it calls}"""
    out, cur = {}, None
    for line in llvm.splitlines():
        m = re.match(r'define [^@]*@"?([\w.$]+)"?\(', line)
        if m:
            cur = m.group(1)
            out[cur] = set()
        elif line.startswith("}"):
            cur = None
        elif cur is not None:
            out[cur].update(re.findall(r'call [^@\n]*@"?([\w.$]+)"?\(', line))
    return out


def _final_llvm(fn) -> list[str]:
    """The entry point's final (optimised, linked) LLVM module per signature: the module numba links into a caller
    and caches beside the object code, so it is there whether this process compiled or loaded the function."""
    return [str(fn.overloads[sig].library._get_module_for_linking()) for sig in fn.signatures]


@pytest.fixture(scope="module")
def compiled_ticks():
    from rt_worker.worker import warm

    for ep in warm.ENTRY_POINTS:   # each entry point the way the product compiles it (the suite's cache is warm)
        ep.run()


@pytest.mark.parametrize("fn", [paced.run_paced, bench_serve.serve_ticks],
                         ids=lambda f: f.py_func.__name__)
def test_the_tick_is_one_function_every_helper_inlined_by_llvm(compiled_ticks, fn):
    """rt_worker/jit.py: the helpers are compiled once each and LLVM inlines them (alwaysinline) into every entry
    point: its machine code calls no other function of the package (a call boundary takes the parameter
    namedtuples flattened: ~1.8x slower tick) and nothing of numba's runtime (no refcounts: every helper reached
    from the tick is `_nrt=False` too)."""
    assert fn.signatures
    for llvm in _final_llvm(fn):
        body = [calls for name, calls in _calls_by_function(llvm).items()
                if name.startswith("_ZN9rt_worker")]   # the entry point itself, not its cpython/cfunc wrappers
        assert len(body) == 1
        package = sorted(c[:80] for c in body[0] if jit.MARK in c)
        runtime = sorted(c for c in body[0] if "NRT" in c)
        assert package == [] and runtime == []


def test_a_helper_called_from_python_runs_its_wrapped_twin():
    """Helpers have no CPython wrapper (rt_worker/jit.py): numba would call a null entry point. Python reaches a twin
    compiled with it (parameter validation calls tire.surface_peak, tests call helpers), same results."""
    from rt_worker.model import tire
    from rt_worker.paramset import load

    assert isinstance(tire.surface_mu, jit.Helper) and tire.surface_mu.targetoptions["no_cpython_wrapper"]
    p = load().model.tire
    for i in range(len(p.burckhardt_c1)):
        for s in (0.0, 0.05, 0.3, 2.0):
            assert tire.surface_mu(p, i, s) == tire.surface_mu.py_func(p, i, s)



def test_a_helper_returning_an_array_does_not_compile():
    """Helpers are compiled with `_nrt=False` and some are called from code with the runtime (the initial states,
    parameter validation's twins): a returned array would come back without its reference and be freed under its
    caller (numba itself refuses a new array without the runtime, not an argument returned). jit.Helper refuses both."""
    @jit.helper
    def same(a):
        return a

    @njit
    def caller(a):
        return same(a).sum()

    with pytest.raises(TypeError, match="numba runtime"):
        caller(np.ones(3))
