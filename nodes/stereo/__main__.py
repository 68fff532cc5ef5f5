"""The stereo matcher node (run as replicas): stereo_pair jobs in, depth maps out.

Input ``pairs`` (``stereo/pairs``, a work topic: each job goes to one idle replica); output
``depth`` (``stereo/depth``: depth_map, or work_failed for a job it cannot do, with its reason
and ``retry`` False when the input itself is bad). The algorithm is
``nodes.stereo.matcher.match_pair``.
With ``out`` set, each depth map is first written to ``<out>/depth/<pass_id>/<pair_id>.npz``
(``nodes.lib.depth_files``), so that a fusion node down at the time finds it after respawn.
A depth map of a pass in ``frames_for`` (the final one) carries the pair's two frames, their
camera model and poses: the fusion node refines its final DEM on all the frames
(``nodes.fusion.refine``).
"""

from __future__ import annotations

import sys

from nodes.runtime.params import Param, dataclass_params, make_settings
from nodes.stereo.settings import MatchParams

PARAMS = {
    "plan": Param(str, "", "setup/plan.json: nominal_height and relief"),
    "nominal_height": Param(float, 0.0, "bin frame; used without a plan", unit="m"),
    "relief": Param(float, 0.3, "+- around nominal_height", unit="m"),
    "margin_px": Param(float, 4.0, "disparity search margin for pose errors", unit="px"),
    "max_disparities": Param(int, 256, "widest disparity search"),
    # the matcher's settings; on the testbed the LR check's edge rule is on (the Census
    # window's half width), and the sub-pixel fit ends on the images' own 3 x 3 window
    # (refine_radius): its size sets the DEM's sharpness (a stone is a fraction of a pixel
    # of disparity) against its noise: README "What the DEM resolves"
    **dataclass_params(MatchParams, lr_edge_radius=4, subpixel_radius=2, refine_radius=1),
    "out": Param(str, "", 'the run\'s folder: depth files go to <out>/depth; "" none'),
    "frames_for": Param(
        list, ["refined"], "passes whose depth maps carry their frames (fusion refines on them)"
    ),
}


def match_params(p: dict) -> MatchParams:
    """The matcher's settings from the node's parameters."""
    return make_settings(MatchParams, p)


def z_range(p: dict) -> tuple[float, float]:
    z, relief = p["nominal_height"], p["relief"]
    if p["plan"]:
        from nodes.lib.scan_plan import load_plan

        plan = load_plan(p["plan"])
        z, relief = plan.nominal_height, plan.relief
    return z - relief, z + relief


def main(argv=None) -> int:
    from nodes.lib.depth_files import write_depth_file
    from nodes.runtime import Node
    from nodes.stereo.matcher import match_pair

    node = Node("stereo", PARAMS, argv)
    mp, zr = match_params(node.params), z_range(node.params)
    depth = node.output("depth")
    workspace: dict = {}  # volumes reused from pair to pair

    def fail(f: dict, reason: str, retry: bool) -> None:
        """Answer the job with its failure: the scheduler decides whether to send it again."""
        node.log.error("pair %s (%s) failed: %s", f.get("pair_id"), f.get("pass_id"), reason)
        depth.send(
            "work_failed",
            fields={
                "stage": "stereo",
                "pass_id": str(f.get("pass_id", "")),
                "item": str(f.get("pair_id", "")),
                "reason": reason,
                "retry": retry,
                "attempts": int(f.get("attempt", 0)) + 1,
                "final": False,
            },
        )

    node.ready()
    for ev in node.events():
        if ev.kind != "input" or ev.msg.type != "stereo_pair":
            continue
        f, a = ev.msg.fields, ev.msg.arrays
        try:
            res = match_pair(
                a["left"],
                a["right"],
                a["K"],
                a["dist"],
                a["R_left"],
                a["C_left"],
                a["R_right"],
                a["C_right"],
                zr,
                mp,
                node.params["margin_px"],
                node.params["max_disparities"],
                workspace,
            )
        except (ValueError, KeyError) as e:
            # bad input: the same pair fails the same way on any replica, so say not to retry
            fail(f, f"{type(e).__name__}: {e}" if isinstance(e, KeyError) else str(e), False)
            continue
        except Exception as e:  # noqa: BLE001 - e.g. MemoryError: maybe not on a retry
            node.log.exception("pair %s (%s)", f.get("pair_id"), f.get("pass_id"))
            fail(f, f"{type(e).__name__}: {e}", True)
            continue
        fields = {
            "pair_id": f["pair_id"],
            "pass_id": f["pass_id"],
            "frame_id": f["left_id"],
            "camera": f["camera"],
            "compute_s": res.timings["total_s"],
            "right_id": f["right_id"],
            **res.fields,
        }
        arrays = dict(res.arrays)
        if f["pass_id"] in node.params["frames_for"]:
            # the frames go on with their depth: fusion's final DEM is refined on every frame
            frames = ("left", "right", "R_left", "C_left", "R_right", "C_right")
            arrays.update({k: a[k] for k in frames}, frame_K=a["K"], frame_dist=a["dist"])
        if node.params["out"]:
            try:
                write_depth_file(node.params["out"], fields, arrays)
            except (OSError, ValueError) as e:
                # the live message still goes out; only a fusion restart could miss it now
                node.log.error("%s", e)
        depth.send("depth_map", fields=fields, arrays=arrays, frame_id=f["left_id"])
        node.log.info(
            "%s %s: %d disparities from %d, %.0f %% valid, %.2f s",
            f["pass_id"],
            f["pair_id"],
            res.n_disparities,
            res.min_disparity,
            100 * res.fields["valid_fraction"],
            res.timings["total_s"],
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
