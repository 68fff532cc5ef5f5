"""The drive model as a function of the clock, not of the process's ticks.

A real drive runs its servo loop on its own processor: what it does at time t depends on the
commands it received and when they were on the bus, never on when a host process got the
CPU. ``Timeline`` gives ``DriveModel`` that property: model time advances on a fixed grid of
``step_s`` (the servo cycle) anchored at absolute time, an input takes effect at its bus time
(the frame's timestamp) even when this process handles it late, and a sample is taken at the
instant it describes (a SYNC's time). Late inputs rewind to a snapshot, apply, and replay the
inputs and grid steps after them, so a starved drive process ends in the same state as one
that handled every frame at once.

Times are in seconds on the bus clock (``time.time()``: the hub stamps frames with it).
"""

from __future__ import annotations

import copy
import logging
import math
from collections import deque
from collections.abc import Callable

from sim.drive.model import DriveModel, Params

log = logging.getLogger("sim.drive.clock")


def _copy(m: DriveModel) -> DriveModel:
    c = copy.copy(m)
    c.emcy_log = list(m.emcy_log)
    return c


class Timeline:
    """``DriveModel`` advanced on a fixed time grid with timestamped inputs.

    Guarantee: for the same initial state, inputs (time, function) and parameters, the state
    at a time t is the same whatever the order and moments of ``advance``/``at`` calls and
    however late ``apply`` is called for an input, as long as it is within ``horizon_s`` of
    the newest time reached (older inputs are applied at the oldest snapshot and counted in
    ``late_inputs``).
    """

    def __init__(
        self,
        model: DriveModel,
        params: Callable[[], Params],
        t0: float,
        *,
        step_s: float = 0.001,
        horizon_s: float = 2.0,
        snapshot_every: int = 5,
    ):
        self.model = model
        self.params = params
        self.step_s = float(step_s)
        self.horizon_s = float(horizon_s)
        self.snapshot_every = int(snapshot_every)
        self.t = self._grid_floor(t0)
        self._snaps: deque[tuple[float, DriveModel]] = deque([(self.t, _copy(model))])
        self._inputs: list[tuple[float, int, Callable[[DriveModel], None]]] = []
        self._seq = 0
        self.late_inputs = 0  # inputs older than the horizon (the process was starved)
        self.max_input_lag_s = 0.0  # how far behind the newest time an input was applied

    # --- the grid ------------------------------------------------------------------------
    def _grid_floor(self, t: float) -> float:
        return math.floor(t / self.step_s) * self.step_s

    def _step_to(self, m: DriveModel, t_from: float, t_to: float, snaps: bool) -> float:
        """Advance ``m`` from ``t_from`` to ``t_to``: whole grid steps, then a partial one."""
        p = self.params()
        k = math.floor(t_from / self.step_s + 1e-9) + 1
        t = t_from
        while k * self.step_s <= t_to + 1e-12:
            g = k * self.step_s
            if g > t:
                m.tick(g - t, p)
                t = g
                if snaps and k % self.snapshot_every == 0:
                    self._snaps.append((t, _copy(m)))
            k += 1
        if t_to > t:
            m.tick(t_to - t, p)
            t = t_to
        return t

    def _replay(self, t_until: float) -> tuple[DriveModel, float]:
        """A copy of the model at ``t_until`` rebuilt from the last snapshot at or before it,
        with the logged inputs after the snapshot applied at their times (a snapshot holds
        the inputs at or before its time)."""
        base_t, base = self._snaps[0]
        for st, sm in reversed(self._snaps):
            if st <= t_until:
                base_t, base = st, sm
                break
        m, t = _copy(base), base_t
        for ti, _, fn in sorted(i for i in self._inputs if base_t < i[0] <= t_until):
            t = self._step_to(m, t, ti, snaps=False)
            fn(m)
        self._step_to(m, t, t_until, snaps=False)
        return m, t_until

    def _trim(self) -> None:
        oldest = self.t - self.horizon_s
        while len(self._snaps) > 1 and self._snaps[1][0] <= oldest:
            self._snaps.popleft()
        first = self._snaps[0][0]
        self._inputs = [i for i in self._inputs if i[0] > first]

    # --- the interface -------------------------------------------------------------------
    def advance(self, t: float) -> None:
        """Run the model up to the grid point at or before ``t`` (never backwards)."""
        g = self._grid_floor(t)
        if g > self.t:
            self.t = self._step_to(self.model, self.t, g, snaps=True)
            self._trim()

    def apply(self, t: float, fn: Callable[[DriveModel], None]) -> None:
        """Apply the input ``fn(model)`` at bus time ``t`` (possibly in the past)."""
        oldest = self._snaps[0][0]
        if t <= oldest:
            if t < oldest:
                self.late_inputs += 1
                log.warning(
                    "input %.3f s behind the drive's clock, beyond its %.1f s horizon: "
                    "applied %.3f s late",
                    self.t - t,
                    self.horizon_s,
                    oldest - t,
                )
            t = oldest + 1e-6
        self._seq += 1
        entry = (t, self._seq, fn)
        self._inputs.append(entry)
        if t >= self.t:
            self.t = self._step_to(self.model, self.t, t, snaps=True)
            fn(self.model)
            if self._snaps[-1][0] == t:  # taken on the way, before the input
                self._snaps[-1] = (t, _copy(self.model))
            return
        self.max_input_lag_s = max(self.max_input_lag_s, self.t - t)
        t_end = self.t
        # the snapshots from t on describe a past without this input: rebuild them
        while len(self._snaps) > 1 and self._snaps[-1][0] >= t:
            self._snaps.pop()
        every = self.snapshot_every * self.step_s
        k = math.floor(self._snaps[-1][0] / every + 1e-9) + 1
        while k * every < t_end - 1e-12:
            ts = k * every
            self._snaps.append((ts, self._replay(ts)[0]))
            k += 1
        self.model, self.t = self._replay(t_end)

    def at(self, t: float) -> DriveModel:
        """The model's state at ``t`` (a copy; the timeline is not changed)."""
        if t >= self.t:
            m = _copy(self.model)
            self._step_to(m, self.t, t, snaps=False)
            return m
        return self._replay(t)[0]
