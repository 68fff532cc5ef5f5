"""The scan as a sequence of stations with flow control, separate from the bus.

Every station is visited once and captured once: the beam moves to station i, reports it
halted, and moves on only after the camera reported ``station_captured`` for i. A fault
stops the sequence where it is; a reset resumes it there (the station being moved to is
moved to again; a station already halted at waits for its capture, not a second halt).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ScanSequencer:
    stations: list[float]  # axis x per station, metres
    next_index: int = 0  # the first station not yet captured
    phase: str = "idle"  # idle | moving | halted | done | paused
    halted_sent: set = field(default_factory=set)
    captured: list[int] = field(default_factory=list)

    def __post_init__(self):
        if not self.stations:
            raise ValueError("a scan needs at least one station")
        self.stations = [float(x) for x in self.stations]

    @property
    def n(self) -> int:
        return len(self.stations)

    def start(self) -> tuple[int, float] | None:
        """Begin or resume; returns ``(station, x)`` to move to, or None (waiting, done)."""
        if self.next_index >= self.n:
            self.phase = "done"
            return None
        if self.next_index in self.halted_sent:
            self.phase = "halted"  # its frames are on their way: do not halt twice
            return None
        self.phase = "moving"
        return self.next_index, self.stations[self.next_index]

    def arrived(self) -> int:
        """The beam stands at the current station: returns its index for ``station_halted``."""
        if self.phase != "moving":
            raise RuntimeError(f"arrived while {self.phase}")
        self.phase = "halted"
        self.halted_sent.add(self.next_index)
        return self.next_index

    def on_captured(self, station: int) -> tuple[int, float] | None:
        """The camera has every frame of ``station``; returns the next move (or None)."""
        if station != self.next_index or station not in self.halted_sent:
            return None  # stale or foreign: ignore
        self.captured.append(station)
        self.next_index += 1
        if self.phase == "paused":
            return None
        return self.start()

    def pause(self) -> None:
        """A fault or a stop: nothing moves until ``start()``."""
        if self.phase not in ("done",):
            self.phase = "paused"

    @property
    def done(self) -> bool:
        return self.next_index >= self.n
