"""Latest-topic soak: does the last message of a burst always arrive? (``make soak``; not
part of ``make test``.)

ZeroMQ's CONFLATE queue is a double buffer (libzmq's ``dbuffer_t``): a message written while
the reading thread holds the buffer's lock stays in the back buffer until the next write, so
the last message of a burst can stay there. ``LatestPublisher`` sends its last message again
when the topic is idle (``REPEAT_AFTER_S``). This sends bursts of 2 to 10 messages on one
latest topic while CPU burners load the cores, once without the repeats and once with them,
and prints per run: bursts, bursts whose last message came at once (within ``--prompt-ms``),
came only later, or never (within ``--wait-s``; the next burst then pushes it out).

    python tests/soak/soak_latest.py [--bursts 5000] [--burners 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import random
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from nodes.runtime import Publisher, Subscriber, transport  # noqa: E402
from tests.soak.soak_motion import burn  # noqa: E402


def run(bursts: int, repeats: tuple, prompt_s: float, wait_s: float) -> dict:
    transport.REPEAT_AFTER_S = repeats
    with tempfile.TemporaryDirectory() as tmp:
        pub = Publisher(tmp, "soak", "latest", node="soak")
        sub = Subscriber(tmp, "soak")
        n = 0
        while sub.recv(timeout=0.05) is None:  # until the subscription has reached it
            pub.send("pass_complete", {"pass_id": "probe", "n_items": n, "what": ""})
            n += 1
        prompt = never = 0
        late: list[float] = []
        rng = random.Random(1)
        for _ in range(bursts):
            for _ in range(rng.randint(2, 10)):
                n += 1
                pub.send("pass_complete", {"pass_id": "b", "n_items": n, "what": ""})
            t0 = time.monotonic()
            got = None
            while got != n and time.monotonic() - t0 < wait_s:
                msg = sub.recv(timeout=0.01)
                got = got if msg is None else msg.n_items
            dt = time.monotonic() - t0
            if got != n:
                never += 1
            elif dt <= prompt_s:
                prompt += 1
            else:
                late.append(dt)
        sub.close()
        pub.close()
    return {"bursts": bursts, "prompt": prompt, "late": sorted(late), "never": never}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bursts", type=int, default=5000)
    ap.add_argument("--burners", type=int, default=2)
    ap.add_argument("--prompt-ms", type=float, default=50.0)
    ap.add_argument("--wait-s", type=float, default=2.0)
    a = ap.parse_args()
    burners = [mp.Process(target=burn, daemon=True) for _ in range(a.burners)]
    for b in burners:
        b.start()
    rows = []
    try:
        for label, repeats in (("no repeat", ()), ("REPEAT_AFTER_S", transport.REPEAT_AFTER_S)):
            r = run(a.bursts, repeats, a.prompt_ms / 1000, a.wait_s)
            rows.append((label, repeats, r))
            print(
                f"{label:>15} {str(repeats):>12}  bursts {r['bursts']:>6}  at once "
                f"{r['prompt']:>6}  later {len(r['late']):>4}  never {r['never']:>4}  later "
                f"after (ms) {' '.join(f'{t * 1000:.0f}' for t in r['late'][:12])}",
                flush=True,
            )
    finally:
        for b in burners:
            b.terminate()
    ok = rows[-1][2]["never"] == 0
    print("target: the last message of every burst arrives:", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
