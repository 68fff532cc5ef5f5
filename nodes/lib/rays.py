"""Ray kernels shared by the lander camera's ray caster and the simulation's renderer
(numba, inlined into their callers)."""

from __future__ import annotations

from numba import njit

INF = 1e300


@njit(cache=True, inline="always")
def slab(o, d, lo, hi):
    """The ray parameters (t_in, t_out) between which o + t d lies in [lo, hi] (one axis);
    (-INF, INF) for a ray parallel to the slab inside it, (INF, -INF) outside it.

    Used by the lander camera's ray caster and the testbed's renderer (``sim.render``);
    numba's cache does not follow a change here into its callers in other files: clear
    their caches if it ever changes.
    """
    if d != 0.0:
        a = (lo - o) / d
        b = (hi - o) / d
        return min(a, b), max(a, b)
    if lo <= o <= hi:
        return -INF, INF
    return INF, -INF
