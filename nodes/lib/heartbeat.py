"""NMT heartbeat producer (CiA 301, COB-ID 0x700 + node id), for the master and the
simulated drives alike.

canopen's producer is a python-can periodic task: no schedule of its own, a burst of frames
after a stall, and its lateness unseen. This one keeps an absolute schedule and counts and
logs every heartbeat it sends late, so that a loaded machine shows who was late.
"""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger("motion.heartbeat")


class HeartbeatProducer:
    """CiA 301 heartbeat on an absolute schedule (``t0 + k * period``), in its own thread.

    A heartbeat sent more than half a period after its slot is counted and logged as late;
    slots missed entirely are skipped, not sent in a burst (a drive never sends two at once).
    """

    def __init__(self, send, state, period_ms: int, node_id: int):
        self._send, self._state, self.node_id = send, state, node_id
        self.period = 0.0
        self.sent = self.late = 0
        self.max_late_s = 0.0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.set_period(period_ms)

    def set_period(self, period_ms: int) -> None:
        self.period = max(0, int(period_ms)) / 1000.0
        self._wake.set()
        if self.period > 0 and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.period <= 0:
                self._wake.wait(0.5)
                self._wake.clear()
                continue
            period = self.period
            t0 = time.monotonic()
            k = 0
            self._wake.clear()
            while not self._stop.is_set() and self.period == period and not self._wake.is_set():
                due = t0 + k * period
                delay = due - time.monotonic()
                if delay > 0 and self._wake.wait(delay):
                    break
                try:
                    self._send(0x700 + self.node_id, [self._state()])
                except Exception as e:  # the hub went away: the process ends soon
                    log.debug("node %d: heartbeat not sent: %s", self.node_id, e)
                # after the send: a send held up by the bus connection counts as late too
                late = time.monotonic() - due
                self.sent += 1
                if late > 0.5 * period:
                    self.late += 1
                    self.max_late_s = max(self.max_late_s, late)
                    log.warning(
                        "node %d: heartbeat %.0f ms late (this process did not get the "
                        "CPU in time)",
                        self.node_id,
                        late * 1000,
                    )
                k = max(k + 1, int((time.monotonic() - t0) / period) + 1)

    def stop(self) -> None:
        self.period = 0.0
        self._wake.set()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
