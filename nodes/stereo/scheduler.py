"""The pair scheduler node: frames and poses in, stereo jobs out, passes announced.

Inputs: ``frames`` (``camera/frames``: camera_frame), ``poses`` (``orientation/poses``:
camera_pose, poses_complete), ``depth`` (``stereo/depth``: depth_map and work_failed
answers). Outputs: ``pairs`` (``stereo/pairs``, work topic: stereo_pair), ``passes`` (wire it
to ``stereo/depth``: pass_complete {pass_id, n_items, what="depth_map"}, and work_failed with
``final`` True for each pair given up). The bookkeeping is
``nodes.stereo.schedule.PairScheduler``. With ``out`` set, a pass is also announced on disk,
before the message, as ``<out>/depth/<pass_id>/pass_complete.json`` with its pair ids
(``nodes.lib.depth_files``): a fusion node down at the time reads it after respawn.

Failed pairs: a replica's failure with ``retry`` False (bad input) is not sent again; one
with ``retry`` True and a job not answered within ``timeout_s`` are sent again until the
job has had ``max_attempts`` attempts. A pair given up is recorded in
``<out>/failures/stereo.json`` (``nodes.lib.failures``) and the pass completes without it. When
a pass completes with more than ``max_failed_fraction`` of its pairs failed, the node ends
the run (exit 1, ``nodes.runtime.watchdog.end_run``) naming the stage and the failures.

Each pair goes with the camera model of its frames' size (full or half resolution,
``CameraModel.for_image``); with ``preview_half`` the preview pass, there to watch the scan,
matches full-resolution frames binned to half (a quarter of the pixels, half the disparities:
it keeps up with the beam), the refined pass the frames as they came.

Wired in launch/pel_scan.toml: the ``stereo_scheduler`` block, and ``stereo`` for the matcher
replicas (``nodes.stereo``) that take its pairs.
"""

from __future__ import annotations

import collections
import sys
import time

import numpy as np

from nodes.runtime.params import Param

PARAMS = {
    "calibration": Param(str, None, "setup/calibration.json: each camera's K and dist"),
    "timeout_s": Param(float, 60.0, "a job not answered by then is sent again", unit="s"),
    "max_attempts": Param(int, 3, "sends of one job, at most (timeouts, retryable failures)"),
    "max_failed_fraction": Param(float, 0.25, "of a pass's pairs; more failed ends the run"),
    "reach": Param(int, 2, "pairs (i, i+1) .. (i, i+reach) per camera"),
    "out": Param(str, "", "the run's folder: pass_complete.json under <out>/depth"),
    "preview_half": Param(bool, True, "the preview pass matches full-resolution frames at half"),
}


def pair_camera(cams: dict, job, arrays: dict, calibration: str):
    """The camera model of a pair's frames (full or half resolution, by their size);
    ``ValueError`` naming the frame for a camera not calibrated, a frame of neither size, or
    two frames of different sizes."""
    cam = cams.get(job.camera)
    if cam is None:
        raise ValueError(f"camera {job.camera!r} is not in the calibration {calibration}")
    left, right = arrays["left"].shape, arrays["right"].shape
    for fid, shape in ((job.left_id, left), (job.right_id, right)):
        try:
            model = cam.for_image(shape)
        except ValueError as e:
            raise ValueError(f"frame {fid}: {e}") from None
    if left != right:
        raise ValueError(f"frames {job.left_id} {left} and {job.right_id} {right}: not one size")
    return model


def binned_to_half(arrays: dict) -> dict:
    """A pair's arrays with its frames binned 2 x 2."""
    from nodes.lib.debayer import bayer_to_gray_half

    return {
        **arrays,
        "left": bayer_to_gray_half(arrays["left"]),
        "right": bayer_to_gray_half(arrays["right"]),
    }


def main(argv=None) -> int:
    from messages import Message
    from nodes.lib.calibration import load_calibration
    from nodes.lib.depth_files import write_pass_complete
    from nodes.lib.failures import FailureLog, summary, too_many
    from nodes.runtime import Node
    from nodes.runtime.watchdog import Progress, end_run
    from nodes.stereo.schedule import REFINED, Job, PairScheduler

    node = Node("stereo_scheduler", PARAMS, argv)
    p = node.params
    if not 0.0 <= p["max_failed_fraction"] <= 1.0:
        node.log.error(
            "param max_failed_fraction=%g: must be from 0 to 1", p["max_failed_fraction"]
        )
        return 2
    cams = {c.name: c for c in load_calibration(p["calibration"]).cameras}
    try:
        sched = PairScheduler(p["reach"], p["max_attempts"])
    except ValueError as e:
        node.log.error("param %s", e)
        return 2
    failures = FailureLog(p["out"], "stereo")
    progress = Progress(node.run_dir, node.name)
    ended: list[str] = []
    pairs, passes = node.output("pairs"), node.output("passes")
    node.timer("resend", max(0.2, p["timeout_s"] / 4))
    node.timer("pump", 0.05)
    node.ready()
    pending: collections.deque = collections.deque()

    def give_up(job, rec: dict) -> None:
        """Record a pair given up and tell the chain (the report lists it)."""
        try:
            failures.add(job.pass_id, job.pair_id, rec["reason"], rec["attempts"])
        except OSError as e:
            node.log.error("%s", e)
        node.log.error(
            "pair %s (%s) %s: %s",
            job.pair_id,
            job.pass_id,
            f"given up after {rec['attempts']} attempt(s)" if rec["attempts"] else "refused",
            rec["reason"],
        )
        passes.send(
            "work_failed",
            fields={
                "stage": "stereo",
                "pass_id": job.pass_id,
                "item": job.pair_id,
                "reason": rec["reason"],
                "retry": False,
                "attempts": rec["attempts"],
                "final": True,
            },
        )

    def report_progress(advanced: bool) -> None:
        waiting = sched.waiting_for()
        text = ""
        if waiting:
            by_pass = collections.Counter(j.pass_id for j in waiting)
            text = (
                ", ".join(f"{n} depth map(s) of pass {k}" for k, n in by_pass.items())
                + f" ({', '.join(j.pair_id for j in waiting[:3])}"
                + (", ..." if len(waiting) > 3 else "")
                + f"; {len(pending)} not sent yet, "
                f"{pairs.free_replicas()} replica(s) free)"
            )
        if advanced or not progress.waiting_for:
            progress.update(text)
        else:
            progress.waiting(text)

    def pump():
        """Send one pending job, only to a replica that is free: a send would otherwise
        block until one is, and meanwhile this node would stop taking frames (stalling the
        camera and with it the beam) and depth maps (which free the replicas)."""
        while pending and pairs.free_replicas():
            job = pending.popleft()
            if sched.is_answered(job):  # answered while it waited for a re-send
                continue
            arrays = sched.pair_arrays(job)
            try:
                cam = pair_camera(cams, job, arrays, p["calibration"])
            except ValueError as e:  # bad input: refused here, never sent
                st = sched.passes[job.pass_id]
                rec = st.failed[job.pair_id] = {"reason": str(e), "attempts": job.attempt}
                give_up(job, rec)
                continue
            if p["preview_half"] and job.pass_id != REFINED and cam is cams[job.camera]:
                arrays = binned_to_half(arrays)
                cam = cam.half()
            pairs.send(
                "stereo_pair",
                fields={
                    "pair_id": job.pair_id,
                    "pass_id": job.pass_id,
                    "left_id": job.left_id,
                    "right_id": job.right_id,
                    "camera": job.camera,
                    "attempt": job.attempt,
                },
                arrays={**arrays, "K": cam.K, "dist": cam.dist},
            )
            job.sent_at = time.monotonic()
            break
        for pass_id, n in sched.completed():
            st = sched.passes[pass_id]
            failed = failures.of_pass(pass_id)
            if too_many(len(st.failed), len(st.jobs), p["max_failed_fraction"]):
                why = summary("stereo", pass_id, failed, len(st.jobs), p["max_failed_fraction"])
                node.log.error("ending the run: %s", why)
                end_run(node.run_dir, node.name, why)
                ended.append(why)
                # a short flush: this node's own input is a subscriber of ``passes`` and no
                # longer reads (the failures are in the files the report reads anyway)
                for out in (passes, pairs):
                    out.close(2000)
                node.stop()
                return
            if failed:
                node.log.warning(
                    "pass %s completes without %d failed pair(s) of %d",
                    pass_id,
                    len(failed),
                    len(st.jobs),
                )
            if p["out"]:
                try:
                    write_pass_complete(p["out"], pass_id, st.answered)
                except (OSError, ValueError) as e:
                    node.log.error("%s", e)  # the message still announces the pass
            passes.send(
                "pass_complete", fields={"pass_id": pass_id, "n_items": n, "what": "depth_map"}
            )
            node.log.info("pass %s complete: %d depth maps", pass_id, n)

    def queue(jobs, front=False):
        for job in jobs:
            job.sent_at = -1.0  # waiting here is not waiting for an answer
        if front:
            pending.extendleft(reversed(jobs))
        else:
            pending.extend(jobs)
        pump()
        if jobs:
            report_progress(False)  # from idle, the watchdog's clock starts now

    def on_message(m: Message) -> None:
        if m.type == "camera_frame":
            queue(
                sched.add_frame(
                    m.fields["frame_id"],
                    m.fields["station"],
                    m.fields["camera"],
                    np.asarray(m.arrays["gray"]).copy(),
                )
            )
        elif m.type == "camera_pose":
            queue(
                sched.add_pose(
                    m.fields["frame_id"], m.fields["quality"], m.arrays["R"], m.arrays["C"]
                )
            )
        elif m.type == "poses_complete":
            queue(sched.close_pass(m.fields["quality"], m.fields["n_frames"]))
        elif m.type == "depth_map":
            if sched.answered(m.fields["pass_id"], m.fields["pair_id"]):
                failures.remove(m.fields["pass_id"], m.fields["pair_id"])
                report_progress(True)
            pump()  # a replica has just become free
        elif m.type == "work_failed" and not m.fields["final"]:
            verdict, what = sched.failed(
                m.fields["pass_id"],
                m.fields["item"],
                m.fields["reason"],
                m.fields["retry"],
                m.fields["attempts"],
            )
            if isinstance(what, Job):  # "resend"
                node.log.warning(
                    "re-sending %s (%s), attempt %d of %d: %s",
                    what.pair_id,
                    what.pass_id,
                    what.attempt + 1,
                    p["max_attempts"],
                    m.fields["reason"],
                )
                queue([what], front=True)
            elif what is not None:  # "failed": the record
                give_up(sched.passes[m.fields["pass_id"]].jobs[m.fields["item"]], what)
                pump()
            report_progress(verdict != "ignored")

    for ev in node.events():
        try:
            if ev.kind == "timer" and ev.port == "pump":
                pump()
            elif ev.kind == "timer":
                late, given_up = sched.due(time.monotonic(), p["timeout_s"])
                for job in given_up:
                    give_up(job, sched.passes[job.pass_id].failed[job.pair_id])
                if late:
                    node.log.warning(
                        "re-sending %d unanswered job(s): %s",
                        len(late),
                        ", ".join(f"{j.pass_id}:{j.pair_id}" for j in late[:5]),
                    )
                    queue(late, front=True)
                elif given_up:
                    pump()  # the pass may be complete now
                report_progress(bool(given_up))
            elif ev.kind == "input":
                on_message(ev.msg)
        except (ValueError, KeyError, OSError) as e:
            node.log.error("%s on %s: %s", type(e).__name__, ev.port, e)
    return 1 if ended else 0


if __name__ == "__main__":
    sys.exit(main())
