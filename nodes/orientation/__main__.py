"""The orientation node: preview poses at once, refined poses when the scan is done.

Inputs: ``frames`` (camera_frame), ``events`` (scan_event; ``done`` starts the final
adjustment once all ``n_stations`` x cameras frames are in, ``started`` begins a new scan).
Output: ``poses`` (camera_pose, poses_complete).
Writes ``${out}/poses/preview.json`` (after every frame) and ``${out}/poses/refined.json``.
A frame it drops (a bad message) or cannot orient in the final adjustment (it keeps its
nominal pose) is recorded in ``${out}/failures/orientation.json``; when more than
``max_failed_fraction`` of the scan's frames failed, the node ends the run (exit 1) naming
them. For the watchdog it waits for the frames of a started scan, then for its adjustment.
Wired in launch/pel_scan.toml (the ``orientation`` block).
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING

import numpy as np

from nodes.lib.calibration import load_calibration
from nodes.lib.debayer import bayer_to_gray_half
from nodes.lib.run_folder import RunFolder
from nodes.orientation.poses_file import write_poses
from nodes.orientation.settings import OrientParams
from nodes.runtime import Node, Param
from nodes.runtime.params import dataclass_params, make_settings

if TYPE_CHECKING:
    from nodes.orientation.pipeline import Frame

PARAMS = {
    "calibration": Param(str, None, "the rig's calibration.json"),
    "out": Param(str, None, "the run's folder: poses/ and failures/ go there"),
    "plan": Param(str, "", "plan.json: nominal terrain height and relief for the search"),
    **dataclass_params(OrientParams, only=("max_points", "sigma_t", "sigma_r_deg", "threads")),
    "wait_s": Param(
        float, 10.0, 'after "done", how long to wait for frames still on their way', unit="s"
    ),
    "max_failed_fraction": Param(
        float, 0.25, "of the scan's frames; more dropped or not oriented ends the run"
    ),
}


def main(argv=None) -> int:
    from nodes.lib.failures import FailureLog
    from nodes.orientation.pipeline import prepare_frame, preview_covariance
    from nodes.runtime.watchdog import Progress

    node = Node("orientation", PARAMS, argv)
    p = node.params
    failures = FailureLog(p["out"], "orientation")
    progress = Progress(node.run_dir, node.name)
    expected = 0  # frames of the scan under way (its n_stations x cameras)
    rig = load_calibration(p["calibration"])
    cams = {c.name: c.half() for c in rig.cameras}
    pivot_yz = np.mean([c.C_beam for c in rig.cameras], axis=0)[1:]
    op = make_settings(OrientParams, p)
    if p["plan"]:
        from nodes.lib.scan_plan import load_plan

        plan = load_plan(p["plan"])
        op.z_ref, op.relief = plan.nominal_height, plan.relief
    out = RunFolder(p["out"])
    poses = node.output("poses")
    frames: dict[str, Frame] = {}
    preview: dict[str, dict] = {}
    # "done" and the last frames travel on different topics, so "done" may overtake them:
    # the final adjustment waits until every station's frames are in (or ``wait_s`` passed)
    done = None  # (expected frame count, time of "done")
    node.timer("finish", 0.5)
    node.ready()
    for ev in node.events():
        if ev.kind == "timer" and done is not None:
            if time.monotonic() - done[1] > p["wait_s"]:
                node.log.warning(
                    "scan done: %d of %d frames after %.0f s; adjusting what came",
                    len(frames),
                    done[0],
                    p["wait_s"],
                )
                for key in sorted(set(done[2]) - set(frames)):
                    failures.add(
                        "scan",
                        key,
                        f"never arrived (waited {p['wait_s']:g} s after the scan's end)",
                    )
                if not _finish(node, poses, frames, preview, cams, op, out, failures, progress):
                    return 1
                done = None
                expected = 0
            continue
        if ev.kind != "input":
            continue
        m = ev.msg
        if m.type == "camera_frame":
            try:
                f = _frame(m, cams)
            except ValueError as e:
                node.log.error("dropped frame %s: %s", m.fields.get("frame_id"), e)
                failures.add("scan", m.fields.get("frame_id", "?"), f"dropped: {e}")
                continue
            frames[f.key] = f
            if expected:
                progress.update(
                    f"the frames of the scan ({len(frames)} of {expected} in)"
                    if len(frames) < expected
                    else ""
                )
            cov = preview_covariance(
                f.R, f.C, np.r_[m.x_axis, pivot_yz], p["sigma_t"], p["sigma_r_deg"]
            )
            # the file first: whoever gets the message finds the pose in it
            preview[f.key] = {"R": f.R, "C": f.C, "oriented": False}
            write_poses(out.poses("preview"), preview)
            _send(poses, f, f.R, f.C, cov, "preview", float("nan"), 0, False)
            prepare_frame(f, op)  # points now, while the beam moves on
        elif m.type == "scan_event" and m.event == "started":
            frames.clear()
            preview.clear()
            done = None
            expected = int(m.n_stations) * len(cams)
            progress.update(f"the frames of the scan (0 of {expected} in)")
        elif m.type == "scan_event" and m.event == "done":
            keys = [f"{s}/{c}" for s in range(int(m.n_stations)) for c in cams]
            done = (len(keys), time.monotonic(), keys)
        if done is not None and len(frames) >= done[0]:
            if not _finish(node, poses, frames, preview, cams, op, out, failures, progress):
                return 1
            done = None
            expected = 0
    return 0


def _finish(node, poses, frames, preview, cams, op, out: RunFolder, failures, progress) -> bool:
    """The final adjustment; False when too many frames failed (the run is ended)."""
    from nodes.lib.failures import summary, too_many
    from nodes.orientation.pipeline import orient_frames
    from nodes.runtime.watchdog import end_run

    progress.update(f"the final adjustment of {len(frames)} frames")
    poses.send(
        "poses_complete",
        fields={"quality": "preview", "n_frames": len(preview), "path": str(out.poses("preview"))},
    )
    if not frames:
        node.log.warning("scan done without frames: nothing to refine")
        progress.update("")
        return True
    fl = sorted(frames.values(), key=lambda f: (f.station, f.camera))
    node.log.info("final adjustment of %d frames", len(fl))
    res = orient_frames(fl, cams, op)
    node.log.info(
        "refined: %d of %d frames oriented, reprojection rms %.3f px, %.1f s",
        int(res.oriented.sum()),
        len(fl),
        res.total_rms_px,
        res.stats.get("total_s", 0),
    )
    refined = {}
    for i, f in enumerate(fl):
        _send(
            poses,
            f,
            res.R[i],
            res.C[i],
            res.covariance[i],
            "refined",
            float(res.rms_px[i]),
            int(res.n_points[i]),
            bool(res.oriented[i]),
        )
        refined[f.key] = {
            "R": res.R[i],
            "C": res.C[i],
            "oriented": bool(res.oriented[i]),
            "reprojection_rms_px": float(res.rms_px[i]),
            "n_points": int(res.n_points[i]),
        }
    path = write_poses(out.poses("refined"), refined)
    if res.block is not None:  # the block itself, for photogrammetry tools (README "Products")
        from nodes.orientation.colmap_model import block_reconstruction, write_colmap

        try:
            node.log.info(
                "COLMAP model of the refined block: %s",
                write_colmap(block_reconstruction(res.block, [f.key for f in fl]), out.colmap),
            )
        except (OSError, RuntimeError, ValueError) as e:
            node.log.error("cannot write the COLMAP model of the refined block: %s", e)
    for i in np.flatnonzero(~np.asarray(res.oriented, bool)).tolist():
        failures.add(
            "refined",
            fl[i].key,
            f"not oriented ({int(res.n_points[i])} tie points, "
            f"rms {float(res.rms_px[i]):.3f} px): nominal pose kept",
        )
    failed = failures.of_pass("refined") + failures.of_pass("scan")
    n = len(fl) + len(failures.of_pass("scan"))
    if too_many(len(failed), n, node.params["max_failed_fraction"]):
        why = summary("orientation", "refined", failed, n, node.params["max_failed_fraction"])
        node.log.error("ending the run: %s", why)
        end_run(node.run_dir, node.name, why)
        return False
    poses.send(
        "poses_complete", fields={"quality": "refined", "n_frames": len(fl), "path": str(path)}
    )
    progress.update("")
    return True


def _frame(m, cams) -> Frame:
    from nodes.orientation.pipeline import Frame

    cam = m.camera
    if cam not in cams:
        raise ValueError(f"camera {cam!r} is not in the calibration ({sorted(cams)})")
    g = np.asarray(m.gray)
    c = cams[cam]
    if g.shape == (2 * c.height, 2 * c.width):  # full resolution: oriented at half, as ever
        g = bayer_to_gray_half(g)
    if g.shape != (c.height, c.width):
        raise ValueError(
            f"gray image {g.shape}: neither half resolution {(c.height, c.width)} nor full"
        )
    R = np.asarray(m.R, np.float64)
    C = np.asarray(m.C, np.float64)
    if R.shape != (3, 3) or C.shape != (3,):
        raise ValueError(f"nominal pose must be R 3x3 and C (3,), got {R.shape} and {C.shape}")
    return Frame(m.frame_id, int(m.station), cam, g.copy(), R, C)


def _send(pub, f: Frame, R, C, cov, quality, rms, n, oriented):
    pub.send(
        "camera_pose",
        fields={
            "frame_id": f.key,
            "station": f.station,
            "camera": f.camera,
            "quality": quality,
            "reprojection_rms_px": rms,
            "n_points": n,
            "oriented": oriented,
        },
        arrays={
            "R": np.ascontiguousarray(R, np.float64),
            "C": np.ascontiguousarray(C, np.float64),
            "covariance": np.ascontiguousarray(cov, np.float64),
        },
        frame_id=f.key,
    )


if __name__ == "__main__":
    sys.exit(main())
