"""LLVM-level inlining of the package's numba helpers (issue 14, compile time).

The tick's ~100 helpers used to be `@njit(inline="always")`: numba inlined their IR into every entry point, so
each entry point (the batch loop, worker/paced.py run_paced, the tick halves, bench_serve) re-typed and re-lowered
the whole model as one giant function: 92 % of a 338 s cold compile was numba's front end. Called instead
(no `inline`), each helper is typed and lowered once, but LLVM's cost model leaves the big callees as calls that
take the parameter namedtuples flattened, and the tick ran ~1.8x slower.

So the helpers are `@helper` functions (below: `njit(cache=True, _nrt=False)`, no wrappers) and this module makes
LLVM inline them: numba
links a callee's library into its caller's final module through `CPUCodeLibrary._get_module_for_linking` (a
clone of the callee's final module whose exported functions are made `linkonce_odr`), and the caller's module
then runs LLVM's module passes, inliner included. The wrapper below gives every function of that linking module
that is defined there, `linkonce_odr`, and one of this package's (its mangled name contains `rt_worker`) the
`alwaysinline` attribute, so the inliner inlines it whatever its size: the entry point's machine code is the
same straight-line tick as with numba-level inlining, and the status-code checks of numba's calling
convention around each call fold away where the callee cannot raise.

Relies on numba internals (checked against numba 0.68.1 / llvmlite 0.50.0):
- `numba.core.codegen.CPUCodeLibrary._get_module_for_linking` exists, returns the module that `finalize` links
  into the caller, and caches it in `_shared_module` (so the attribute is set once per library);
- that shared module is what the on-disk cache serialises beside the object code (`serialize_using_object_code`)
  and what a library loaded from the cache links from, so a cached helper keeps its attribute;
- numba's mangled names contain the module path (`_ZN9rt_worker...`);
- `Helper`: a CPUDispatcher subclass (its instances' class is swapped after `njit`) whose Python-level `__call__`
  takes over from the C dispatcher's, and `no_cpython_wrapper` / `no_cfunc_wrapper` flags (as numba's own
  `@overload` uses): such an overload's entry point is null, a call from Python would crash, hence the twin.
tests/test_tick_runtime.py checks the result: the entry points' final LLVM calls no other rt_worker function and
no NRT function.

Installed when this module is imported: every module with a helper imports `helper` from here, so before any of
the package's numba code compiles (and not by `import rt_worker`: the contract module stays numba-free).
"""

from __future__ import annotations

import types

import llvmlite.binding as ll
from numba import njit
from numba.core import codegen
from numba.core.registry import CPUDispatcher

MARK = "rt_worker"   # in numba's mangled name of every function compiled from this package
_ATTR = "alwaysinline"


def _mark_inline(mod) -> None:
    for fn in mod.functions:
        if fn.is_declaration or fn.linkage != ll.Linkage.linkonce_odr or MARK not in fn.name:
            continue
        if _ATTR not in " ".join(str(a) for a in fn.attributes):
            fn.add_function_attribute(_ATTR)


def install() -> None:
    lib = codegen.CPUCodeLibrary
    orig = lib._get_module_for_linking
    if getattr(orig, "_til_inline", False):
        return

    def _get_module_for_linking(self):
        mod = orig(self)
        _mark_inline(mod)
        return mod

    orig_optimize = lib._optimize_final_module

    def _optimize_final_module(self):
        if not any(MARK in fn.name for fn in self._final_module.functions if not fn.is_declaration):
            return orig_optimize(self)
        # numba runs a cheap module pipeline first to bring refcount operations together for its refcount
        # pruning, then the full one; the package's code runs without the runtime (_nrt=False: no refcounts), so
        # the full pipeline alone gives the same code, at about half the optimisation time
        mpm, pb = self._codegen._module_pass_manager()
        with self._recorded_timings.record("Module passes (full optimization)", pb):
            mpm.run(self._final_module, pb)

    _get_module_for_linking._til_inline = True
    lib._get_module_for_linking = _get_module_for_linking
    lib._optimize_final_module = _optimize_final_module


# A helper is only ever called from compiled code, so it needs neither of numba's wrappers: the CPython wrapper (it
# unboxes every namedtuple parameter, ~8 s of a cold compile over the ~100 helpers, its LLVM as much again) nor
# the cfunc one. _nrt=False as the tick (sim.NO_NRT). nogil only concerns the CPython wrapper (a twin's).
HELPER = {"cache": True, "_nrt": False, "no_cfunc_wrapper": True, "no_cpython_wrapper": True}


class Helper(CPUDispatcher):
    """A dispatcher compiled without the CPython wrapper (numba would call a null entry point from Python: a
    segfault). A call from Python goes to a twin instead: the same function under another name (qualname + `.py`,
    so its own cache files and symbols), compiled with the wrapper the first time Python calls it (parameter
    validation, tests). Compiled code calls the helper itself."""

    def add_overload(self, cres):
        # _nrt=False: a returned array (any value with a meminfo) would reach a caller with the runtime without its
        # reference, and be freed under it
        from numba.core.registry import cpu_target

        if cpu_target.target_context.data_model_manager[cres.signature.return_type].contains_nrt_meminfo():
            raise TypeError(f"helper {self.py_func.__qualname__} returns {cres.signature.return_type}: a helper has "
                            "no numba runtime (_nrt=False); return scalars or tuples of scalars")
        super().add_overload(cres)

    def __call__(self, *args, **kwargs):
        twin = self.__dict__.get("_til_twin")
        if twin is None:
            twin = self._til_twin = _python_twin(self)
        return twin(*args, **kwargs)


def _python_twin(d):
    f = d.py_func
    g = types.FunctionType(f.__code__, f.__globals__, f.__name__, f.__defaults__, f.__closure__)
    g.__qualname__ = f.__qualname__ + ".py"
    g.__module__, g.__doc__, g.__kwdefaults__ = f.__module__, f.__doc__, f.__kwdefaults__
    opts = {k: v for k, v in d.targetoptions.items() if k not in ("nopython", "no_cpython_wrapper", "no_cfunc_wrapper")}
    return njit(cache=True, **opts)(g)


def helper(fn=None, **options):
    """`@helper` / `@helper(nogil=True)`: a function the tick calls (typed once, inlined by LLVM: module doc)."""
    def deco(f):
        d = njit(**{**HELPER, **options})(f)
        d.__class__ = Helper
        return d
    return deco(fn) if fn is not None else deco


install()
