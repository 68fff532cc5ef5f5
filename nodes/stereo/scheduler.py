"""The pair scheduler node: frames and poses in, stereo jobs out, passes announced.

Inputs: ``frames`` (``camera/frames``: camera_frame), ``poses`` (``orientation/poses``:
camera_pose, poses_complete), ``depth`` (``stereo/depth``: depth_map answers). Outputs:
``pairs`` (``stereo/pairs``, work topic: stereo_pair), ``passes`` (wire it to
``stereo/depth``: pass_complete {pass_id, n_items, what="depth_map"}). The bookkeeping is
``nodes.stereo.schedule.PairScheduler``. With ``out`` set, a pass is also announced on disk,
before the message, as ``<out>/depth/<pass_id>/pass_complete.json`` with its pair ids
(``nodes.stereo.depth_files``): a fusion node down at the time reads it after respawn.

Launch file wiring (the matcher replicas are ``nodes.stereo``)::

    [topics]
    "stereo/pairs" = "work"
    [[node]]
    name = "stereo_scheduler"
    module = "nodes.stereo.scheduler"
    [node.params]
    calibration = "${out}/setup/calibration.json"
    out = "${out}"
    timeout_s = 60.0
    [node.inputs]
    frames = "camera/frames"
    poses = "orientation/poses"
    depth = "stereo/depth"
    [node.outputs]
    pairs = "stereo/pairs"
    passes = "stereo/depth"
    [[node]]
    name = "stereo"
    module = "nodes.stereo"
    replicas = 2
    respawn = true
    [node.params]
    plan = "${out}/setup/plan.json"
    [node.inputs]
    pairs = "stereo/pairs"
    [node.outputs]
    depth = "stereo/depth"
"""
from __future__ import annotations

import collections
import sys
import time

import numpy as np

PARAMS = {
    "calibration": (str, None),      # setup/calibration.json: each camera's K and dist
    "timeout_s": (float, 60.0),      # a job not answered by then is sent again
    "reach": (int, 2),               # pairs (i, i+1) .. (i, i+reach) per camera
    "out": (str, ""),                # the run's folder: pass_complete.json under <out>/depth
}


def main(argv=None) -> int:
    from nodes.calibration import load_calibration
    from nodes.runtime import Node
    from nodes.stereo.depth_files import write_pass_complete
    from nodes.stereo.schedule import PairScheduler
    node = Node("stereo_scheduler", PARAMS, argv)
    p = node.params
    cams = {c.name: c.half() for c in load_calibration(p["calibration"]).cameras}
    sched = PairScheduler(p["reach"])
    pairs, passes = node.output("pairs"), node.output("passes")
    node.timer("resend", max(0.2, p["timeout_s"] / 4))
    node.timer("pump", 0.05)
    node.ready()
    pending: collections.deque = collections.deque()

    def pump():
        """Send one pending job, only to a replica that is free: a send would otherwise
        block until one is, and meanwhile this node would stop taking frames (stalling the
        camera and with it the beam) and depth maps (which free the replicas)."""
        while pending and pairs.free_replicas():
            job = pending.popleft()
            if sched.is_answered(job):   # answered while it waited for a re-send
                continue
            cam = cams.get(job.camera)
            if cam is None:
                node.log.error("camera %r of pair %s not in the calibration", job.camera, job.pair_id)
                continue
            pairs.send("stereo_pair", fields={
                "pair_id": job.pair_id, "pass_id": job.pass_id, "left_id": job.left_id,
                "right_id": job.right_id, "camera": job.camera, "attempt": job.attempt},
                arrays={**sched.pair_arrays(job), "K": cam.K, "dist": cam.dist})
            job.sent_at = time.monotonic()
            break
        for pass_id, n in sched.completed():
            if p["out"]:
                try:
                    write_pass_complete(p["out"], pass_id, sched.passes[pass_id].jobs)
                except (OSError, ValueError) as e:
                    node.log.error("%s", e)   # the message still announces the pass
            passes.send("pass_complete", fields={"pass_id": pass_id, "n_items": n, "what": "depth_map"})
            node.log.info("pass %s complete: %d depth maps", pass_id, n)

    def queue(jobs, front=False):
        for job in jobs:
            job.sent_at = -1.0           # waiting here is not waiting for an answer
        if front:
            pending.extendleft(reversed(jobs))
        else:
            pending.extend(jobs)
        pump()

    for ev in node.events():
        m = ev.msg
        try:
            if ev.kind == "timer" and ev.port == "pump":
                pump()
            elif ev.kind == "timer":
                late = sched.due(time.monotonic(), p["timeout_s"])
                if late:
                    node.log.warning("re-sending %d unanswered job(s): %s", len(late),
                                     ", ".join(f"{j.pass_id}:{j.pair_id}" for j in late[:5]))
                    queue(late, front=True)
            elif m.type == "camera_frame":
                queue(sched.add_frame(m.fields["frame_id"], m.fields["station"], m.fields["camera"],
                                      np.asarray(m.arrays["gray"]).copy()))
            elif m.type == "camera_pose":
                queue(sched.add_pose(m.fields["frame_id"], m.fields["quality"], m.arrays["R"], m.arrays["C"]))
            elif m.type == "poses_complete":
                queue(sched.close_pass(m.fields["quality"], m.fields["n_frames"]))
            elif m.type == "depth_map":
                sched.answered(m.fields["pass_id"], m.fields["pair_id"])
                pump()                   # a replica has just become free
        except (ValueError, KeyError) as e:
            node.log.error("%s on %s: %s", type(e).__name__, ev.port, e)
    return 0


if __name__ == "__main__":
    sys.exit(main())
