"""How the planner's compiled kernels are built: numba, nopython, cached on disk (a vehicle compiles them
once, not at every start), no GIL, and numpy's error model (a division by zero gives inf, never an
exception: the kernels have no error paths).

`kernel` is for functions that allocate nothing: their callers pass in every array, outputs and
workspace included. They are built without numba's runtime (`_nrt=False`, the option numba uses for its
own hot helpers), so that passing and indexing arrays costs no reference counting: with it, a lookup in
the pyramid cache took 200 ns, nearly all of it in atomic increments and decrements of the arrays it
touched. Arrays whose size only a kernel knows (the near-field grid) get room enough from their caller.
"""

from __future__ import annotations

import numba

_COMMON = {"cache": True, "nogil": True, "error_model": "numpy"}
_BUILT: list = []  # every kernel's dispatcher, for `cache_stats`


def kernel(fn):
    """Compile a non-allocating kernel."""
    return _keep(numba.njit(_nrt=False, **_COMMON)(fn))


def _keep(dispatcher):
    _BUILT.append(dispatcher)
    return dispatcher


def cache_stats() -> tuple[int, int]:
    """(compiled, loaded from the disk cache): the kernel versions built in this process so far."""
    compiled = sum(sum(d.stats.cache_misses.values()) for d in _BUILT)
    loaded = sum(sum(d.stats.cache_hits.values()) for d in _BUILT)
    return compiled, loaded
