"""The stereo matcher node (run as replicas): stereo_pair jobs in, depth maps out.

Input ``pairs`` (``stereo/pairs``, a work topic: each job goes to one idle replica); output
``depth`` (``stereo/depth``: depth_map, or work_failed for a job it cannot do, with its reason
and ``retry`` False when the input itself is bad). The algorithm is ``nodes.stereo.matcher.match_pair``.
With ``out`` set, each depth map is first written to ``<out>/depth/<pass_id>/<pair_id>.npz``
(``nodes.stereo.depth_files``), so that a fusion node down at the time finds it after respawn.
"""

from __future__ import annotations

import sys

PARAMS = {
    "plan": (str, ""),  # setup/plan.json: nominal_height and relief
    "nominal_height": (float, 0.0),  # metres, bin frame; used without a plan
    "relief": (float, 0.3),  # metres, +- around nominal_height
    "margin_px": (float, 4.0),  # disparity search margin for pose errors
    "max_disparities": (int, 256),
    "prefilter_sigma": (float, 0.6),
    "census_width": (int, 9),
    "census_height": (int, 7),
    "census_threshold": (int, 0),
    "census_variant": (str, "center"),
    "P1": (int, 12),
    "P2": (int, 250),
    "p2_gamma": (float, 10.0),
    "lr_max_diff": (int, 3),
    "lr_edge_radius": (int, 4),  # px: near a disparity step the check allows 0.5 px
    "lr_edge_spread": (float, 1.5),  # px: ... where the disparity spans more than this (1.0:
    # model 4 4.58 mm instead of 4.66, model 3 seams 1.18 not 1.04)
    "speckle_size": (int, 50),
    "speckle_range": (float, 3.0),
    "subpixel_radius": (int, 2),  # px: sub-pixel from the window cost; 0: SGM's own. The
    # window's size sets the DEM's sharpness (a stone is a
    # fraction of a pixel of disparity) against its noise:
    # README "What the DEM resolves"
    "threads": (int, 1),
    "out": (str, ""),  # the run's folder: depth files go to <out>/depth; "" none
}


def match_params(p: dict):
    from nodes.stereo.sgm import MatchParams

    return MatchParams(
        prefilter_sigma=p["prefilter_sigma"],
        census_window=(p["census_width"], p["census_height"]),
        census_threshold=p["census_threshold"],
        census_variant=p["census_variant"],
        P1=p["P1"],
        P2=p["P2"],
        p2_gamma=p["p2_gamma"],
        lr_max_diff=p["lr_max_diff"],
        lr_edge_radius=p["lr_edge_radius"],
        lr_edge_spread=p["lr_edge_spread"],
        speckle_size=p["speckle_size"],
        speckle_range=p["speckle_range"],
        subpixel_radius=p["subpixel_radius"],
        threads=p["threads"],
    )


def z_range(p: dict) -> tuple[float, float]:
    z, relief = p["nominal_height"], p["relief"]
    if p["plan"]:
        from nodes.lib.scan_plan import load_plan

        plan = load_plan(p["plan"])
        z, relief = plan.nominal_height, plan.relief
    return z - relief, z + relief


def main(argv=None) -> int:
    from nodes.runtime import Node
    from nodes.stereo.depth_files import write_depth_file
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
            **res.fields,
        }
        if node.params["out"]:
            try:
                write_depth_file(node.params["out"], fields, res.arrays)
            except (OSError, ValueError) as e:
                # the live message still goes out; only a fusion restart could miss it now
                node.log.error("%s", e)
        depth.send("depth_map", fields=fields, arrays=res.arrays, frame_id=f["left_id"])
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
