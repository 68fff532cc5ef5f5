"""The lander camera node: renders a descent to files, or serves poses (hardware in the loop).

Inputs: ``tiles`` (``fusion/tiles``: tiles_ready; its ``index_path`` is the tile set, unless
the ``index`` parameter names one, which is loaded at start). A node respawned after its
tiles_ready was sent catches up from ``catch_up_index`` (checked at start and every
``CATCH_UP_S``): the run's tile index, when it is newer than the launch. Outputs: ``images``
(``lander/images``, latest: every rendered frame as ``lander_image``), ``events``
(``pass_complete`` with what = "descent" when the descent is written).
Mode ``descent``: render ``n_frames`` from ``h0`` to touchdown into ``out_dir`` and, with
``exit_when_done``, exit 0. Mode ``hil``: serve ``service`` (see ``hil.py``) and, when
``hil_endpoint`` names one, the open protocol of ``PROTOCOL.md`` on that fixed ZeroMQ
endpoint (CURVE with the node's keys when it is not loopback), until stopped.
``frame``: the frame of the poses the node reports (poses.json/csv, ``lander/images``) and
of HIL requests that name none: ``site_enu`` (the tiles' CRS x, y, z up at the site) or
``moon_body_fixed`` (IAU_2015 Moon body-fixed Cartesian, m; see ``frames.py``).
"""

from __future__ import annotations

import gc
import sys
import time
from pathlib import Path

import numpy as np

from nodes.lander_camera.frames import FRAMES
from nodes.lander_camera.truth import LAYERS
from nodes.lib.geotiff import RasterError
from nodes.lib.run_folder import written_since
from nodes.runtime import Node, Param, registry
from nodes.runtime.sched import MAX_PRIORITY

TILES_WAIT_S = 60.0  # how long a tiles_ready's tile set may take to appear here
CATCH_UP_S = 2.0  # how often a node without tiles looks for catch_up_index

PARAMS = {
    "index": Param(str, "", 'tiles/index.json; "" = wait for tiles_ready'),
    "catch_up_index": Param(
        str,
        "",
        "the run's tiles/index.json: found there, newer than the launch, it stands for a "
        "tiles_ready sent while this node was down (a respawn)",
    ),
    "mode": Param(
        str,
        "descent",
        "descent: render a descent; hil: answer pose requests",
        choices=("descent", "hil"),
    ),
    "out_dir": Param(str, "", "descent frames, poses.json, poses.csv (mode descent)"),
    "n_frames": Param(int, 60, "frames of the descent"),
    "width": Param(int, 1024, "image width", unit="px"),
    "height": Param(int, 1024, "image height", unit="px"),
    "fov_deg": Param(float, 50.0, "horizontal field of view", unit="deg"),
    "dist": Param(list, [0.0, 0.0, 0.0, 0.0, 0.0], "lens distortion k1 k2 p1 p2 k3"),
    "sun_az_deg": Param(float, 135.0, "sun azimuth", unit="deg"),
    "sun_el_deg": Param(float, 1.5, "sun elevation", unit="deg"),
    "sun_facing_site": Param(
        bool, False, "true: sun_az_deg from the site's slope (it faces the sun)"
    ),
    "curvature": Param(bool, True, "the Moon's curvature in the scene"),
    "albedo": Param(float, 0.12, "surface albedo"),
    "ambient": Param(float, 1e-3, "diffuse light in the shadows / sunlight (photometry.py)"),
    "exposure": Param(str, "auto", 'auto | I/F at full scale, e.g. "0.05"'),
    "noise": Param(bool, True, "sensor noise"),
    "seed": Param(int, 0, "seed of the sensor noise"),
    "lod_bias": Param(float, 1.0, "multiplies the pixel footprint that picks the level of detail"),
    "dequantise": Param(bool, True, "heights in whole steps (LOLA): smoothed below the step"),
    "detail_m": Param(
        float, 0.0, "procedural detail over this square at touchdown; 0 = off", unit="m"
    ),
    "detail_factor": Param(int, 4, "its cells: the finest tile's / this"),
    "detail_seed": Param(int, 0, "seed of the procedural detail"),
    "landing_sites": Param(str, "", "landing_sites.json (bin frame): touch down on the first"),
    "h0": Param(float, 20000.0, "height above the site at the start", unit="m"),
    "offset_m": Param(float, 8000.0, "horizontal distance from the site at the start", unit="m"),
    "approach_az_deg": Param(
        float, 200.0, "azimuth of the start point seen from the site", unit="deg"
    ),
    "duration_s": Param(float, 600.0, "time of the descent", unit="s"),
    "write_range": Param(bool, True, "descent: a range image per frame too"),
    "truth_layers": Param(
        list, [], "descent: per frame truth/NNNNN.npz of these (truth.py)", choices=LAYERS
    ),
    "features": Param(str, "", "truth/features.json (bin frame): stones in the hazard layer"),
    "navigation_frames": Param(
        int, 0, "descent: then the navigation check over this many frames (0 = off)"
    ),
    "navigation_descents": Param(
        int, 4, "the navigation check's descents, approaches spread around the site"
    ),
    "navigation_size": Param(
        int, 256, "the navigation check's square frames (at most the descent's)", unit="px"
    ),
    "service": Param(str, "lander_camera/render", "name of the render service (mode hil)"),
    "hil_endpoint": Param(str, "", "mode hil: the open protocol (PROTOCOL.md) bound here"),
    "realtime_priority": Param(
        int,
        0,
        "mode hil: each render after the first with the node's threads on SCHED_FIFO at this "
        "priority (1-99; 0 = the normal scheduler at the launch file's nice; needs root or "
        "CAP_SYS_NICE)",
    ),
    "frame": Param(
        str,
        "site_enu",
        "poses of HIL requests (default) and poses.json/csv (frames.py)",
        choices=FRAMES,
    ),
    "exit_when_done": Param(bool, True, "the node exits when the descent is rendered"),
}


def make_renderer(p: dict, index_path: str, log):
    import psutil

    from nodes.lander_camera.camera import PinholeCamera
    from nodes.lander_camera.render import Renderer
    from nodes.lander_camera.scene import load_scene, site_facing_azimuth

    az = site_facing_azimuth(index_path) if p["sun_facing_site"] else p["sun_az_deg"]
    if p["sun_facing_site"]:
        log.info("sun azimuth %.1f deg: facing the site's slope", az)
    detail = None
    if p["detail_m"] > 0:
        from nodes.lander_camera.scene import load_index

        site = load_index(index_path)["site"]
        centre = (
            touchdown_xy(site, p["landing_sites"]) if p["landing_sites"] else (site["x"], site["y"])
        )
        detail = {
            "centre": centre,
            "size_m": p["detail_m"],
            "factor": p["detail_factor"],
            "seed": p["detail_seed"],
        }
    scene = load_scene(
        index_path,
        az,
        p["sun_el_deg"],
        p["curvature"],
        dequantise=p["dequantise"],
        detail=detail,
        log=log,
    )
    cam = PinholeCamera.from_fov(p["width"], p["height"], p["fov_deg"], p["dist"])
    exposure = p["exposure"] if p["exposure"] == "auto" else float(p["exposure"])
    r = Renderer(
        scene,
        cam,
        p["albedo"],
        exposure,
        p["noise"],
        p["seed"],
        p["lod_bias"],
        ambient=p["ambient"],
    )
    # what is loaded now lives as long as the node: out of the garbage collector's sight, so
    # that a full collection (tens of ms over the imported modules) does not land in a frame
    gc.collect()
    gc.freeze()
    log.info(
        "tiles %s: %s, %.0f MB of pyramids, rss %.0f MB",
        index_path,
        ", ".join(f"{L.name} {L.res:g} m {L.height.shape}" for L in scene.layers),
        scene.nbytes / 1e6,
        psutil.Process().memory_info().rss / 1e6,
    )
    return r


def touchdown_xy(site: dict, landing_sites: str) -> tuple[float, float]:
    """The CRS (x, y) of the first landing site of ``landing_sites`` (a JSON file of
    ``{"frame": "bin", "sites": [{"centre": [x, y], ...}]}``, bin metres), through the
    placement the tile index records (``site.bin_centre``, ``site.scale``, ``heading_deg``);
    the placed DEM's centre when the file lists no site."""
    import json

    from nodes.fusion.blend import bin_to_crs

    doc = json.loads(Path(landing_sites).read_text())
    if doc.get("frame") != "bin" or not isinstance(doc.get("sites"), list):
        raise ValueError(f"{landing_sites}: needs frame 'bin' and a list 'sites'")
    if not doc["sites"]:  # a terrain without a landing site (model 1): its centre
        return site["x"], site["y"]
    if "bin_centre" not in site:
        raise ValueError("the tile index does not record the bin placement (site.bin_centre)")
    dx = doc["sites"][0]["centre"][0] - site["bin_centre"][0]
    dy = doc["sites"][0]["centre"][1] - site["bin_centre"][1]
    return bin_to_crs(dx, dy, site["x"], site["y"], site["scale"], site.get("heading_deg", 0.0))


def run_descent(node: Node, renderer, images) -> int:
    from nodes.lander_camera.descent import render_descent
    from nodes.lander_camera.hil import image_fields
    from nodes.lander_camera.trajectory import descent

    p = node.params
    s = renderer.scene
    site = np.array([s.site["x"], s.site["y"], 0.0])
    if p["landing_sites"]:
        site[:2] = touchdown_xy(s.site, p["landing_sites"])
        node.log.info(
            "touchdown on the landing site at x=%.1f y=%.1f (%s)", *site[:2], p["landing_sites"]
        )
    site[2] = float(s.height(site[0], site[1]))
    poses = descent(
        site,
        p["n_frames"],
        p["h0"],
        offset_m=p["offset_m"],
        approach_az_deg=p["approach_az_deg"],
        duration_s=p["duration_s"],
    )

    sf = s.site_frame if p["frame"] != "site_enu" else None

    def progress(k, n, f):
        images.send(
            "lander_image", *image_fields(f, k, p["frame"], sf), sim_time=f.t, frame_id=p["frame"]
        )
        node.log.info(
            "descent frame %d/%d: altitude %.0f m, %.2f s", k + 1, n, f.altitude_m, f.render_s
        )

    recs = render_descent(
        renderer,
        poses,
        p["out_dir"],
        progress,
        p["write_range"],
        stop=lambda: node.stopping,
        frame=p["frame"],
        layers=tuple(p["truth_layers"]),
        stones=load_stones(p, s.site, node.log),
        landing_sites=load_landing_sites(p, s.site, node.log),
    )
    return len(recs)


def load_stones(p: dict, site: dict, log):
    """The stones of param ``features`` placed on the tiles (``truth.stones_in_crs``); None
    without the param or when the file or placement is missing (logged: hazards from slopes
    only)."""
    if not p["features"]:
        return None
    import json

    from nodes.lander_camera.truth import stones_in_crs

    try:
        stones = stones_in_crs(json.loads(Path(p["features"]).read_text()), site)
    except (OSError, ValueError, KeyError, TypeError) as e:
        log.error("param features %s: %s (hazards from slopes only)", p["features"], e)
        return None
    log.info("%d stones of %s in the hazard layer", len(stones), p["features"])
    return stones


def load_landing_sites(p: dict, site: dict, log):
    """The outlines of param ``landing_sites`` placed on the tiles (``truth.landing_sites_in_crs``);
    None without the param or when it cannot be placed (logged)."""
    if not p["landing_sites"]:
        return None
    import json

    from nodes.lander_camera.truth import landing_sites_in_crs

    try:
        return landing_sites_in_crs(json.loads(Path(p["landing_sites"]).read_text()), site)
    except (OSError, ValueError, KeyError, TypeError) as e:
        log.error("param landing_sites %s: %s (no landing_site truth layer)", p["landing_sites"], e)
        return None


def answer(hil, body) -> tuple[dict, object, str]:
    """(reply body, frame or None, pose frame) of one HIL request; a failed one gives
    ``hil.error_reply`` (``ok`` false, the reason in ``error``) and no frame."""
    from nodes.lander_camera.hil import RequestError, error_reply

    if hil is None:
        return (
            error_reply(RequestError("no tile set loaded yet (waiting for tiles_ready)"), body),
            None,
            "",
        )
    try:
        rep, f, frame = hil.handle(body)
    except (RequestError, ValueError) as e:
        return error_reply(e, body), None, ""
    except Exception as e:  # a fault of the server: the client hears of it, the node goes on
        import logging

        logging.getLogger("regolab.lander_camera").exception("HIL request failed")
        return error_reply(RuntimeError(f"internal error {type(e).__name__}: {e}"), body), None, ""
    rep["ok"] = True
    return rep, f, frame


def publish(images, hil, f, frame: str) -> None:
    """A rendered HIL frame on ``lander/images``, its pose in ``frame``."""
    if f is None:
        return
    from nodes.lander_camera.hil import image_fields

    images.send(
        "lander_image",
        *image_fields(f, hil.last_request_id, frame, hil.site_frame(frame)),
        sim_time=f.t,
        frame_id=frame,
    )


def serve_open(sock, hil, images, log) -> None:
    """Answer every queued request of the open protocol's ROUTER (PROTOCOL.md): the last
    frame is the msgpack request, the frames before it the envelope the reply goes back with."""
    import msgpack
    import zmq

    from nodes.lander_camera.hil import RequestError, error_reply

    while True:
        try:
            frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
        except zmq.Again:
            return
        envelope, payload = frames[:-1], frames[-1]
        body = None
        try:
            body = msgpack.unpackb(payload.buffer, raw=False, strict_map_key=True)
        except Exception as e:  # msgpack raises several types for bad bytes
            rep, f, frame = (
                error_reply(RequestError(f"the request is not a msgpack map: {e}")),
                None,
                "",
            )
        else:
            rep, f, frame = answer(hil, body)
        if not rep.get("ok"):
            log.info("HIL request refused: %s", rep.get("error"))
        try:
            data = msgpack.packb(rep, use_bin_type=True)
        except (TypeError, ValueError, OverflowError) as e:  # a value msgpack cannot carry
            log.exception("HIL reply not packed")
            data, f = (
                msgpack.packb(
                    error_reply(RuntimeError(f"internal error packing the reply: {e}"), body)
                ),
                None,
            )
        sock.send_multipart([*envelope, data], copy=False)
        del rep, data
        publish(images, hil, f, frame)


def navigation_check(p: dict, renderer, index_path: str, log) -> None:
    """After a descent of a run's tiles: the same descent on the fused and on the true site
    (``navigation.evaluate_run``) into the run's navigation.json, for its report; skipped,
    with a warning, when the run has no truth or DEM (tiles of another origin)."""
    from nodes.lander_camera.navigation import evaluate_run
    from nodes.lib.run_folder import RunFolder

    run = RunFolder(Path(index_path).parent.parent)  # <run>/tiles/index.json
    missing = [
        str(f) for f in (run.dem_raster("pel_dem"), run.truth_height) if not Path(f).is_file()
    ]
    if missing:
        log.warning("navigation check skipped: %s not found", ", ".join(missing))
        return
    t0 = time.monotonic()
    size = min(p["navigation_size"], p["width"], p["height"])
    try:
        res = evaluate_run(
            run.root,
            frames=p["navigation_frames"],
            size=size,
            fused_scene=renderer.scene,
            descents=p["navigation_descents"],
        )
    except (ValueError, OSError, RasterError) as e:
        log.error("navigation check: %s", e)
        return
    log.info(
        "navigation check (%d descents of %d frames, %d px, %.0f s): fused / truth %s; "
        "worst %.1f %%",
        p["navigation_descents"],
        p["navigation_frames"],
        size,
        time.monotonic() - t0,
        ", ".join(f"{k} {v:.2f}" for k, v in res["ratio"].items() if v is not None),
        res["worst_deviation_pct"] if res["worst_deviation_pct"] is not None else float("nan"),
    )


def record_failure(index: str, e: Exception) -> None:
    """A tile set that cannot be loaded, in ``$REGOLAB_OUT/failures/`` for the report."""
    import os

    from nodes.lib.failures import FailureLog

    if os.environ.get("REGOLAB_OUT"):
        try:
            FailureLog(os.environ["REGOLAB_OUT"], "lander_camera").add("descent", index, str(e))
        except OSError:
            pass  # the log line above already names the tile


def main(argv=None) -> int:
    node = Node("lander_camera", PARAMS, argv)
    p = node.params
    if p["mode"] == "descent" and not p["out_dir"]:
        node.log.error("param out_dir is required in mode descent")
        return 2
    if not 0 <= p["realtime_priority"] <= MAX_PRIORITY or (
        p["realtime_priority"] and p["mode"] != "hil"
    ):
        # a descent renders without pause: at that class it would starve the whole run
        node.log.error(
            "param realtime_priority: %d; 1-%d in mode hil only, 0 = off",
            p["realtime_priority"],
            MAX_PRIORITY,
        )
        return 2
    images = node.output("images")
    events = node.output("events")
    renderer = None
    index_path = p["index"]
    started = False
    if p["index"]:
        if not Path(p["index"]).is_file():
            node.log.error("param index: %s not found", p["index"])
            return 2
        try:
            renderer = make_renderer(p, p["index"], node.log)
            if p["frame"] != "site_enu":
                _ = renderer.scene.site_frame  # fails here, not at the first pose
        except (RasterError, ValueError) as e:
            node.log.error("param index %s: %s", p["index"], e)
            record_failure(p["index"], e)
            return 2
        if p["mode"] == "descent":
            node.timer("start", 0.01)
    elif p["catch_up_index"]:
        node.timer("catch_up", CATCH_UP_S)
    launched = registry.launch_time(node.run_dir)
    hil = None
    open_sock = None
    if p["mode"] == "hil":
        from nodes.lander_camera.hil import HilServer

        node.service(p["service"])
        if p["hil_endpoint"]:
            import zmq

            from nodes.runtime.transport import TransportError

            try:
                open_sock = node.bind_socket("hil", zmq.ROUTER, p["hil_endpoint"])
            except TransportError as e:
                node.log.error("param hil_endpoint: %s", e)
                return 2
            node.log.info("HIL protocol (PROTOCOL.md) on %s", p["hil_endpoint"])
    node.ready()
    for ev in node.events():
        go = False
        found = None  # a tile set to load: from tiles_ready, or caught up from the run folder
        if ev.kind == "input" and ev.msg.type == "tiles_ready" and renderer is None:
            found = ev.msg.fields["index_path"]
            # on another host than fusion's the tile set arrives after its message (the
            # launcher copies it there: [hosts] sync, nodes/runtime/hosts.py)
            deadline = time.monotonic() + TILES_WAIT_S
            while not Path(found).is_file() and not node.stopping:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.2)
        elif ev.kind == "timer" and ev.port == "catch_up" and renderer is None:
            if written_since(p["catch_up_index"], launched):
                found = p["catch_up_index"]
                node.log.info("tiles caught up from %s (their tiles_ready came before)", found)
        if found is not None:
            try:
                index_path = found
                renderer = make_renderer(p, index_path, node.log)
                if p["frame"] != "site_enu":
                    _ = renderer.scene.site_frame
            except (RasterError, ValueError) as e:
                # no descent without its tiles: this required node's exit ends the run
                node.log.error("tiles %s: %s", found, e)
                record_failure(found, e)
                return 1
            go = p["mode"] == "descent"
        elif ev.kind == "timer" and ev.port == "start" and not started:
            go = True
        elif ev.kind == "service":
            if renderer is not None and (hil is None or hil.base is not renderer):
                hil = HilServer(
                    renderer,
                    p["frame"],
                    stones=load_stones(p, renderer.scene.site, node.log),
                    landing_sites=load_landing_sites(p, renderer.scene.site, node.log),
                    realtime_priority=p["realtime_priority"],
                )
            body, f, frame = answer(hil, ev.msg.fields["body"])
            if f is None and not body.get("ok", True):
                ev.reply(error=body["error"])
                continue
            ev.reply(body)
            del body
            publish(images, hil, f, frame)
        elif ev.kind == "socket" and ev.port == "hil":
            if renderer is not None and (hil is None or hil.base is not renderer):
                hil = HilServer(
                    renderer,
                    p["frame"],
                    stones=load_stones(p, renderer.scene.site, node.log),
                    landing_sites=load_landing_sites(p, renderer.scene.site, node.log),
                    realtime_priority=p["realtime_priority"],
                )
            serve_open(open_sock, hil, images, node.log)
        if go:
            started = True
            n = run_descent(node, renderer, images)
            if p["navigation_frames"] > 0:
                navigation_check(p, renderer, index_path, node.log)
            events.send("pass_complete", {"pass_id": "descent", "n_items": n, "what": "descent"})
            node.log.info("descent written: %d frames in %s", n, p["out_dir"])
            if p["exit_when_done"]:
                node.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
