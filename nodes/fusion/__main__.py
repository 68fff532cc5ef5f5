"""The fusion node: depth maps -> 3 mm DEM (preview and final) -> lunar tiles.

Inputs: ``depth`` (``stereo/depth``: depth_map, pass_complete). Outputs: ``dem``
(``fusion/dem``: dem_update), ``tiles`` (``fusion/tiles``: tiles_ready). Algorithms in
``dem.py`` (fusion), ``blend.py`` (inclusion), ``session.py`` (passes and files).

Wired in launch/pel_scan.toml (the ``fusion`` block); its base DEM is the run folder's
``site/`` (``base_kind = "site"``, written by ``sim.site``) or a GeoTIFF (``base``).

After a respawn the node first catches up from the depth files and pass announcements under
``${out}/depth`` (``FusionSession.ingest_files``), then goes on live; the pair ids fused per
pass are in ``dem/pel_dem_inputs.json``.

``dem_update``: ``x0``/``y0`` are the left and *top* edges of the grid (``y_top``), the
height array every ``preview_decimate``-th cell, ``resolution`` its cell size.

A depth map refused or a depth file unreadable is recorded in ``${out}/failures/fusion.json``
and the pass completes without it; a pass finished with more than ``max_failed_fraction`` of
its announced pairs failed, or a final DEM whose inclusion into the base fails (no tiles
would come), ends the run (exit 1, ``nodes.runtime.watchdog.end_run``) naming it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from nodes.fusion.blend_params import BLEND_PARAMS
from nodes.lib.run_folder import RunFolder
from nodes.runtime.params import Param

PARAMS = {
    "plan": Param(str, "", "setup/plan.json: dem_grid and usable_area"),
    "grid": Param(dict, {}, "or the DEM grid itself {x0, y_top, res, rows, cols}"),
    "out": Param(str, None, "the run's folder: dem/ and tiles/ go there"),
    "preview_pass": Param(str, "preview", "pass_id of the preview pass"),
    "final_pass": Param(str, "refined", "pass_id of the final pass (its DEM is included)"),
    "preview_period_s": Param(float, 5.0, "throttle of the preview rewrite", unit="s"),
    "preview_decimate": Param(int, 4, "dem_update carries every n-th cell"),
    # below the launch file's stall_timeout, which would end the run first
    "complete_timeout_s": Param(
        float,
        300.0,
        "finish an announced pass short of maps after this, the missing ones failed",
        unit="s",
    ),
    "max_edge_cells": Param(float, 5.0, "longer triangle edges are depth discontinuities"),
    # the final DEM refined on every frame that sees a cell: README "What the DEM resolves"
    "refine": Param(bool, True, "refine the final DEM on the frames (multi-image matching)"),
    "refine_radius": Param(int, 2, "the refinement's patch half width", unit="cells"),
    "refine_search_mm": Param(float, 3.0, "heights tried: the median's -+ this", unit="mm"),
    "refine_max_search_mm": Param(
        float, 6.0, "and on outward up to this while the best is at an end", unit="mm"
    ),
    "refine_min_views": Param(int, 3, "frames that must see a patch to refine it"),
    # past the second pass the DEM hardly changes (README "The final DEM refined on every frame")
    "refine_passes": Param(
        int, 2, "refinements in a row, each of the last one's DEM", choices=(1, 2, 3, 4)
    ),
    "refine_later_search_mm": Param(
        float, 1.0, "the later passes' heights tried first: the last one's -+ this", unit="mm"
    ),
    "base": Param(str, "", "base DEM GeoTIFF; empty: base_kind decides"),
    "base_kind": Param(
        str,
        "site",
        "file (`base`) | site: the run's site/ (written by sim.site) | synthetic",
        choices=("file", "site", "synthetic"),
    ),
    "base_scale": Param(float, 1.0, "raw value -> metres (0.5 for kepler_lola.tif)"),
    "global_dem": Param(str, "", "optional coarse layer under everything (priority 0)"),
    "site_lat": Param(float, -89.4427, "landing site (the paper's model 5 site)", unit="deg"),
    "site_lon": Param(float, -137.3979, "landing site", unit="deg"),
    "site_heading_deg": Param(
        float, 0.0, "azimuth of the bin's +y, clockwise from grid north", unit="deg"
    ),
    "base_crs": Param(str, "IAU_2015:30135", "CRS of site/synthetic bases"),
    **{k: p for k, p in BLEND_PARAMS.items() if k != "tile_m"},
    "tiles_radius_m": Param(float, 8000.0, "tiles written within this of the site", unit="m"),
    "max_failed_fraction": Param(float, 0.25, "of a pass's depth maps; more failed ends the run"),
}


def load_grid(params: dict):
    from nodes.fusion.dem import DemGrid, FusionError

    if params["grid"]:
        return DemGrid.from_dict(params["grid"]), None
    if not params["plan"]:
        raise FusionError("give the DEM grid: parameter 'plan' (plan.json) or 'grid'")
    from nodes.lib.scan_plan import load_plan

    plan = load_plan(params["plan"])
    return DemGrid.from_dict(plan.dem_grid), tuple(plan.usable_area)


def load_base(params: dict):
    """(base Raster, coarse global Raster or None): the files ``base`` and ``global_dem``,
    the run folder's ``site/``, or synthetic."""
    from nodes.fusion import blend
    from nodes.lib.geotiff import read_raster

    coarse = read_raster(params["global_dem"]) if params["global_dem"] else None
    if params["base"] or params["base_kind"] == "file":
        return read_raster(params["base"], params["base_scale"]), coarse
    lat, lon, crs = params["site_lat"], params["site_lon"], params["base_crs"]
    if params["base_kind"] == "site":
        run = RunFolder(params["out"])
        if coarse is None and run.site_global.is_file():
            coarse = read_raster(run.site_global)
        return read_raster(run.site_base), coarse
    if params["base_kind"] != "synthetic":
        raise ValueError(f"base_kind must be file, site or synthetic, got {params['base_kind']!r}")
    from nodes.fusion.synthetic import synthetic_base

    xy = blend.site_xy(crs, lat, lon)
    return synthetic_base(xy, size_m=3 * params["blend_size_m"] + 2000.0, crs=crs), coarse


def make_include(params: dict, out: Path, usable, log):
    from nodes.fusion import blend

    keys = (
        "scale",
        "k",
        "n",
        "tau",
        "blend_res",
        "blend_size_m",
        "a_margin_m",
        "a_taper_m",
        "taper_m",
        "keep_plane",
    )

    def include(dem):
        base, coarse = load_base(params)
        inc = blend.include_site(
            dem,
            base,
            params["site_lat"],
            params["site_lon"],
            params["site_heading_deg"],
            usable=usable,
            **{k: params[k] for k in keys},
        )
        from nodes.fusion.metrics import inclusion_metrics

        m = inclusion_metrics(inc)
        run = RunFolder(out)
        run.tiles.mkdir(parents=True, exist_ok=True)
        run.blend_metrics.write_text(json.dumps(m, indent=1))
        log.info("inclusion: %s", {k: round(v, 4) for k, v in m.items()})
        return blend.write_tiles(run.tiles, inc, base, 2000.0, params["tiles_radius_m"], coarse)

    return include


def refine_settings(params: dict) -> dict | None:
    """``refine_heights``' keyword arguments from the node's parameters; None: off."""
    if not params["refine"]:
        return None
    return {
        "radius": params["refine_radius"],
        "search_m": params["refine_search_mm"] * 1e-3,
        "max_search_m": params["refine_max_search_mm"] * 1e-3,
        "min_views": params["refine_min_views"],
        "passes": params["refine_passes"],
        "later_search_m": params["refine_later_search_mm"] * 1e-3,
    }


def main(argv=None) -> int:
    from nodes.fusion.session import FusionSession
    from nodes.lib.failures import summary, too_many
    from nodes.runtime import Node, registry
    from nodes.runtime.watchdog import Progress, end_run

    node = Node("fusion", PARAMS, argv)
    p = node.params
    out = Path(p["out"])
    grid, usable = load_grid(p)
    # the launcher's start: depth files before it are an earlier run's in the same folder
    since = registry.launch_time(node.run_dir)
    session = FusionSession(
        grid,
        out,
        p["preview_pass"],
        p["final_pass"],
        p["preview_period_s"],
        make_include(p, out, usable, node.log),
        node.log,
        p["max_edge_cells"],
        since,
        refine_settings(p),
    )
    dem_out, tiles_out = node.output("dem"), node.output("tiles")
    progress = Progress(node.run_dir, node.name)

    class RunEnded(Exception):
        """This node has ended the run (the reason is logged and recorded)."""

    def end(why: str) -> None:
        node.log.error("ending the run: %s", why)
        end_run(node.run_dir, node.name, why)
        raise RunEnded(why)

    def report_progress() -> None:
        todo = [
            (k, st, st.expected)
            for k, st in session.passes.items()
            if not st.done and st.expected is not None
        ]
        progress.update(
            ", ".join(
                f"{n - len(st.seen) - st.n_failed()} depth map(s) of "
                f"pass {k} ({len(st.seen)} of {n} fused)"
                for k, st, n in todo
            )
        )

    node.timer("preview", max(0.5, p["preview_period_s"] / 2))
    node.ready()

    def publish(pass_id, path, fused, final):
        n, expected = session.progress(pass_id)
        d = max(1, p["preview_decimate"])
        dem_out.send(
            "dem_update",
            fields={
                "pass_id": pass_id,
                "n_fused": n,
                "n_expected": expected,
                "x0": grid.x0,
                "y0": grid.y_top,
                "resolution": grid.res * d,
                "path": str(path),
                "final": final,
            },
            arrays={"height": fused.height[::d, ::d].copy()},
        )

    def finish(pass_id):
        n, expected = session.progress(pass_id)
        lost = max(0, expected - n)  # every announced map not fused has failed
        if too_many(lost, expected, p["max_failed_fraction"]):
            end(
                summary(
                    "fusion",
                    pass_id,
                    session.failures.of_pass(pass_id),
                    expected,
                    p["max_failed_fraction"],
                    n_failed=lost,
                )
            )
        path, fused = session.finish(pass_id)
        if pass_id == p["final_pass"] and session.include_error:
            end(
                f"fusion: the final DEM ({path}) could not be included into the base, no tiles: "
                f"{session.include_error}"
            )
        publish(pass_id, path, fused, pass_id == p["final_pass"])
        if pass_id == p["final_pass"] and session.index_path is not None:
            idx = json.loads(session.index_path.read_text())
            tiles_out.send(
                "tiles_ready",
                fields={"index_path": str(session.index_path), "n_tiles": len(idx["tiles"])},
            )
        session.record_inputs(pass_id)

    # subscribed already (Node() above), so what is not on disk yet will come live; what came
    # in between, the periodic sweep below finds
    try:
        for pass_id in session.ingest_files():
            finish(pass_id)
    except OSError as e:
        node.log.error("catching up from %s: %s", RunFolder(out).depth, e)
    except RunEnded:
        return 1

    for ev in node.events():
        try:
            if ev.kind == "timer" and ev.port == "preview":
                for pass_id in session.ingest_files(everything=False):
                    finish(pass_id)
                for pass_id in session.stale(p["complete_timeout_s"]):
                    n, expected = session.progress(pass_id)
                    node.log.warning(
                        "pass %s: %d of %d depth maps after %.0f s without news; fusing what came",
                        pass_id,
                        n,
                        expected,
                        p["complete_timeout_s"],
                    )
                    session.give_up_missing(
                        pass_id,
                        f"announced, not received within "
                        f"complete_timeout_s {p['complete_timeout_s']:g} s",
                    )
                    finish(pass_id)
                if session.preview_due():
                    path, fused = session.write_preview()
                    publish(p["preview_pass"], path, fused, False)
            elif ev.kind == "input" and ev.msg.type == "depth_map":
                done = session.add_depth(ev.msg.fields, ev.msg.arrays)
                if done:
                    finish(done)
            elif ev.kind == "input" and ev.msg.type == "pass_complete":
                done = session.pass_complete(ev.msg.fields)
                if done:
                    finish(done)
            if ev.kind == "input":
                report_progress()
        except RunEnded:
            return 1
        except (ValueError, OSError, KeyError) as e:
            # a bad depth map or an unwritable file must not end the node
            node.log.error("%s on %s: %s", type(e).__name__, ev.port, e)
    return 0


if __name__ == "__main__":
    sys.exit(main())
