"""SYNC producer (CiA 301, COB-ID 0x80): the master's clock for every synchronous PDO.

Ours instead of canopen's ``network.sync.start``: its ``lock`` lets the master put the
set-points of all axes between the same two SYNCs, so that the drives apply them at the same
SYNC however long the master takes between two sends (a beam's axes start together even when
its computer is busy), and it keeps an absolute schedule, counting the SYNCs it sent late.
"""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger("motion.sync")

SYNC_COB_ID = 0x80


class SyncProducer:
    """SYNC every ``period_s`` on an absolute schedule, in its own thread.

    Guarantee: no SYNC leaves while another thread holds ``lock``; two SYNCs are never closer
    than half a period (a late SYNC delays the next rather than bunching with it; slots lost
    to a stall are counted in ``late``), so the answers to one SYNC are told from the next by
    their time alone.
    """

    def __init__(self, network, period_s: float):
        if not period_s > 0:
            raise ValueError(f"SYNC period must be > 0 s, got {period_s}")
        self.network = network
        self.period = float(period_s)
        self.lock = threading.Lock()
        self.sent = self.late = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sync", daemon=True)

    def start(self) -> SyncProducer:
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        k = 1
        last = -1e9
        while not self._stop.is_set():
            delay = t0 + k * self.period - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            gap = 0.5 * self.period - (time.monotonic() - last)
            if gap > 0 and self._stop.wait(gap):
                return
            with self.lock:
                try:
                    self.network.send_message(SYNC_COB_ID, b"")
                    last = time.monotonic()
                    self.sent += 1
                except Exception as e:  # the bus is going away with the node
                    log.debug("SYNC not sent: %s", e)
            now_k = int((time.monotonic() - t0) / self.period)
            if now_k > k:
                self.late += now_k - k
            k = max(k + 1, now_k + 1)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
