"""nodes/runtime/sched.py in a child process (the test's own priority is left alone)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from nodes.runtime.launch import node_env
from nodes.runtime.sched import realtime

from .rt_helpers import may_realtime

CHILD = """
import json, os, threading
from nodes.runtime.sched import normal, realtime, set_nice


def each_thread(get):
    seen = set()
    for tid in os.listdir("/proc/self/task"):
        try:
            seen.add(get(int(tid)))
        except ProcessLookupError:
            pass  # a thread whose join returned is still listed a moment
    return sorted(seen)


out = {"nice_5": set_nice(5), "nice": os.getpriority(os.PRIO_PROCESS, 0)}
stop = threading.Event()
t = threading.Thread(target=stop.wait, daemon=True)
t.start()  # a thread started before: it is moved too
try:
    realtime(7)
    out["realtime"] = "ok"
except PermissionError:
    out["realtime"] = "refused"
late = threading.Thread(target=lambda: out.update(late=os.sched_getscheduler(0)))
late.start()
late.join()
out["classes"] = each_thread(os.sched_getscheduler)
out["priorities"] = each_thread(lambda tid: os.sched_getparam(tid).sched_priority)
normal()
out["after"] = each_thread(os.sched_getscheduler)
out["nice_after"] = os.getpriority(os.PRIO_PROCESS, 0)
stop.set()
print(json.dumps(out))
"""


def test_nice_realtime_and_back_reach_every_thread_of_the_process():
    p = subprocess.run(
        [sys.executable, "-c", CHILD], env=node_env(), capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["nice_5"] and out["nice"] == 5  # lowering one's priority needs no right
    if may_realtime():
        assert out["realtime"] == "ok"
        assert out["classes"] == [os.SCHED_FIFO] and out["priorities"] == [7]
        assert out["late"] == os.SCHED_FIFO  # a thread started after inherits the class
        assert out["after"] == [os.SCHED_OTHER] and out["nice_after"] == 5  # back, nice kept
    else:
        assert out["realtime"] == "refused" and os.SCHED_FIFO not in out["classes"]


@pytest.mark.parametrize("priority", [0, 100])
def test_a_realtime_priority_outside_1_to_99_is_refused(priority):
    with pytest.raises(ValueError, match="1-99"):
        realtime(priority)
