"""A process's class in the kernel's scheduler (Linux).

``nice`` (the launch files' key) only weighs a process's share against the others of the
normal scheduler: a busy neighbour still takes a slice of its core now and then. A thread of
the real-time class (SCHED_FIFO) runs before every normal one until it blocks, so a node
that answers requests in a control loop keeps its answer time on a loaded machine.
"""

from __future__ import annotations

import os

MAX_PRIORITY = 99  # SCHED_FIFO's range is 1..99 on Linux


def set_nice(nice: int) -> bool:
    """This process's nice (-20 first .. 19 last); False where it may not be raised (below
    the current one needs root or CAP_SYS_NICE): the process keeps the one it has."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, int(nice))
    except OSError:
        return False
    return True


def realtime(priority: int) -> None:
    """Put every thread of this process on SCHED_FIFO at ``priority`` (1-99); threads it
    starts later inherit the class.

    Raises PermissionError without root or CAP_SYS_NICE (or an RLIMIT_RTPRIO that allows the
    priority); ValueError for a priority outside 1-99. A thread of this class that never
    blocks holds its core: where the kernel's real-time throttling is off
    (/proc/sys/kernel/sched_rt_runtime_us equal to the period, or -1), nothing else runs
    there, so only a process that waits for its work between requests should take it.
    """
    if not 1 <= int(priority) <= MAX_PRIORITY:
        raise ValueError(f"a real-time priority is 1-{MAX_PRIORITY}, got {priority}")
    _every_thread(os.SCHED_FIFO, int(priority))


def normal() -> None:
    """Every thread of this process back on the normal scheduler (SCHED_OTHER), each at the
    nice it had."""
    _every_thread(os.SCHED_OTHER, 0)


def _every_thread(policy: int, priority: int) -> None:
    param = os.sched_param(priority)
    for tid in os.listdir("/proc/self/task"):
        try:
            # Linux keeps the class per thread: the pid of sched_setscheduler is a thread id
            os.sched_setscheduler(int(tid), policy, param)
        except ProcessLookupError:
            pass  # a thread that ended meanwhile
