"""The end-of-run report: what a run left in ``out/``, scored against the simulation's truth.

``build_report(out_dir, timings)`` reads the files of a run (nodes/README.md, "Files of a
run"), computes the DEM errors of both passes (``nodes.fusion.metrics.dem_metrics``) and
the orientation errors (``nodes.orientation.evaluate.pose_errors``) against ``truth/``, draws
the error maps and a contact sheet of the descent, and writes ``report.json`` and
``report.html`` beside them (atomically). Missing pieces are reported as missing, not
invented: a run that stopped early still gets a report of what it has. Every item a stage
gave up (``<out>/failures/``, ``nodes.lib.failures``) is listed under ``failures`` (stage,
pass, item, reason, attempts).
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from nodes.lib.geotiff import RasterError, read_raster
from nodes.lib.run_folder import RunFolder
from nodes.runtime.atomic import replaced_when_complete, write_text


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def load_poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{"<station>/<camera>": (R 3x3, C (3,))}`` from a pose file of a run."""
    doc = json.loads(Path(path).read_text())
    return {k: (np.asarray(v["R"], float), np.asarray(v["C"], float)) for k, v in doc.items()}


def orientation_figures(estimated: Path, truth: Path) -> dict:
    """Pose errors of ``estimated`` against ``truth`` over the frames both contain."""
    from nodes.orientation.evaluate import pose_errors

    est, ref = load_poses(estimated), load_poses(truth)
    ids = sorted(set(est) & set(ref), key=lambda s: (int(s.split("/")[0]), s))
    if len(ids) < 3:
        return {"n_frames": len(ids), "error": "fewer than 3 frames in common with the truth"}
    e = pose_errors(
        [est[i][0] for i in ids],
        [est[i][1] for i in ids],
        [ref[i][0] for i in ids],
        [ref[i][1] for i in ids],
    )
    worst = int(np.argmax(e["rot_deg_aligned"]))
    return {
        "n_frames": len(ids),
        "n_truth": len(ref),
        "rot_rms_deg": e["rot_rms_deg"],
        "centre_rms_mm": e["centre_rms_mm"],
        "rot_rms_deg_aligned": e["rot_rms_deg_aligned"],
        "centre_rms_mm_aligned": e["centre_rms_mm_aligned"],
        "scale": e["scale"],
        "worst_frame": ids[worst],
        "worst_rot_deg_aligned": float(e["rot_deg_aligned"][worst]),
    }


def dem_figures(out: Path, stem: str) -> tuple[dict, np.ndarray | None]:
    """Errors of ``dem/<stem>.tif`` against ``truth/height.tif``; also DEM - truth (m)."""
    from nodes.fusion.metrics import dem_metrics

    run = RunFolder(out)
    try:
        dem = read_raster(run.dem_raster(stem))
        truth = read_raster(run.truth_height)
    except RasterError as e:
        return {"error": str(e)}, None
    layers = {}
    for name in ("filled", "edges"):
        p = run.dem_raster(f"{stem}_{name}")
        if p.is_file():
            layers[name] = np.nan_to_num(read_raster(p).data) > 0
    try:
        m = dem_metrics(
            dem, truth, filled=layers.get("filled"), edges=layers.get("edges"), res=dem.res
        )
    except ValueError as e:
        return {"error": str(e)}, None
    return m, dem.data - truth.data


def resolution_section(out: Path) -> tuple[dict, Path | None]:
    """The final DEM's resolution against the truth (``metrics.resolution_figures``; the
    preview's half-transfer wavelength beside it), per-feature rows into
    ``dem/pel_dem_features.json`` and the plot ``dem/resolution.png``."""
    from nodes.fusion.figures import resolution_figure
    from nodes.fusion.metrics import resolution_figures

    run = RunFolder(out)
    try:
        truth = read_raster(run.truth_height)
        dem = read_raster(run.dem_raster("pel_dem"))
    except RasterError as e:
        return {"error": str(e)}, None
    fp = run.truth_features
    features = json.loads(fp.read_text())["features"] if fp.is_file() else None
    try:
        res = resolution_figures(dem, truth, features)
        curves = {"final": res["curve"]}
        if run.dem_raster("pel_dem_preview").is_file():
            pre = resolution_figures(read_raster(run.dem_raster("pel_dem_preview")), truth)
            res["preview"] = {k: pre[k] for k in ("half_transfer_mm", "keeps")}
            curves = {"preview": pre["curve"], **curves}
    except (ValueError, RasterError) as e:
        return {"error": str(e)}, None
    scored = res.pop("features", None)
    if scored is not None:
        features_file = run.dem / "pel_dem_features.json"
        write_text(
            features_file,
            json.dumps(_jsonable({"features": scored}), indent=0),
        )
        res["features_file"] = str(features_file.relative_to(run.root))
    else:
        res["features_error"] = f"{fp} is missing: no per-feature figures"
    return res, resolution_figure(run.dem / "resolution.png", curves, scored, dem.res)


def contact_sheet(frames: list[Path], path: Path, cols: int = 4, width: int = 256) -> Path | None:
    """A grid of (at most 12) descent frames, evenly spaced from first to last, as one PNG."""
    import cv2

    if not frames:
        return None
    pick = [
        frames[i]
        for i in np.unique(np.linspace(0, len(frames) - 1, min(12, len(frames))).astype(int))
    ]
    tiles = []
    for f in pick:
        im = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if im is None:
            continue
        if im.dtype == np.uint16:
            hi = np.percentile(im, 99.5) or 1
            im = np.clip(im.astype(np.float64) * 255.0 / hi, 0, 255).astype(np.uint8)
        im = cv2.resize(
            im, (width, int(round(im.shape[0] * width / im.shape[1]))), interpolation=cv2.INTER_AREA
        )
        cv2.putText(im, f.stem, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 255, 1, cv2.LINE_AA)
        tiles.append(im)
    if not tiles:
        return None
    h = max(t.shape[0] for t in tiles)
    tiles += [np.zeros((h, width), np.uint8)] * (-len(tiles) % cols)
    rows = [
        np.hstack([np.pad(t, ((0, h - t.shape[0]), (0, 0))) for t in tiles[i : i + cols]])
        for i in range(0, len(tiles), cols)
    ]
    with replaced_when_complete(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), np.vstack(rows)):
            raise OSError(f"could not write {path}")
    return path


def descent_frames(folder: Path) -> list[Path]:
    """The frames of the last descent written into ``folder``, as its ``poses.json`` lists
    them (a folder reused by an earlier, longer descent keeps that one's extra frames)."""
    poses = folder / "poses.json"
    if not poses.is_file():
        return []
    frames = json.loads(poses.read_text()).get("frames", [])
    return [folder / f["image"] for f in frames if (folder / f["image"]).is_file()]


# the targets of the README's headline table: (what, where in report.json, factor to the
# unit, unit, limit, "<=" or ">=")
TARGETS = [
    (
        "DEM RMSE after removing the best plane",
        ("dem", "pel_dem", "rmse_plane"),
        1e3,
        "mm",
        1.5,
        "<=",
    ),
    (
        "DEM median absolute error (after the plane)",
        ("dem", "pel_dem", "median_abs_plane"),
        1e3,
        "mm",
        0.5,
        "<=",
    ),
    ("DEM coverage", ("dem", "pel_dem", "coverage"), 100.0, "%", 99.95, ">="),
    ("DEM cells filled", ("dem", "pel_dem", "filled_fraction"), 100.0, "%", 2.0, "<="),
    (
        "seam ratio (overlap borders / interior)",
        ("dem", "pel_dem", "seam_ratio"),
        1.0,
        "",
        1.2,
        "<=",
    ),
    (
        "camera rotations RMS after a similarity",
        ("orientation", "refined", "rot_rms_deg_aligned"),
        1.0,
        "deg",
        0.002,
        "<=",
    ),
    (
        "camera centres RMS after a similarity",
        ("orientation", "refined", "centre_rms_mm_aligned"),
        1.0,
        "mm",
        0.3,
        "<=",
    ),
    (
        "navigation: worst |fused / true site - 1| (KLT, ORB, odometry)",
        ("navigation", "worst_deviation_pct"),
        1.0,
        "%",
        10.0,
        "<=",
    ),
]


def target_rows(rep: dict) -> list[dict]:
    """Each target of ``TARGETS`` the report has a figure for: value, limit, pass."""
    rows = []
    for what, keys, k, unit, limit, op in TARGETS:
        v: Any = rep
        for key in keys:
            v = v.get(key) if isinstance(v, dict) else None
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            continue
        v = float(v) * k
        rows.append(
            {
                "what": what,
                "value": v,
                "unit": unit,
                "target": f"{op} {limit:g}",
                "pass": bool(v <= limit if op == "<=" else v >= limit),
            }
        )
    return rows


def build_report(
    out_dir: str | os.PathLike, timings: dict[str, float] | None = None, extra: dict | None = None
) -> dict:
    """Score the run in ``out_dir`` and write ``report.json`` and ``report.html`` there.

    timings: stage name -> seconds. Returns the report as a dict (metres, mm, degrees as the
    keys say)."""
    out = Path(out_dir)
    run = RunFolder(out)
    pictures: dict[str, Path] = {}
    rep: dict = {"out": str(out.resolve()), "timings_s": dict(timings or {}), **(extra or {})}
    rep["dem"], errors = {}, {}
    for stem, label in (
        ("pel_dem_preview", "preview (nominal poses)"),
        ("pel_dem", "final (refined poses)"),
    ):
        if run.dem_raster(stem).is_file():
            rep["dem"][stem], e = dem_figures(out, stem)
            if e is not None:
                errors[label] = e
            if (run.dem / f"{stem}.png").is_file():
                pictures[f"{stem} hillshade"] = run.dem / f"{stem}.png"
    if run.dem_raster("pel_dem").is_file():
        rep["resolution"], pic = resolution_section(out)
        if pic is not None:
            pictures["DEM resolution"] = pic
    if errors:
        from nodes.fusion.figures import error_maps

        pictures["DEM error maps"] = error_maps(run.dem / "error_maps.png", errors, limit=3e-3)
        from nodes.fusion.figures import error_histogram

        pictures["DEM error histogram"] = error_histogram(run.dem / "error_histogram.png", errors)
    truth_poses = run.truth_poses
    rep["orientation"] = {
        q: orientation_figures(run.poses(q), truth_poses)
        for q in ("preview", "refined")
        if run.poses(q).is_file() and truth_poses.is_file()
    }
    idx = run.tile_index
    if idx.is_file():
        tiles = json.loads(idx.read_text()).get("tiles", [])
        rep["tiles"] = {
            "n_tiles": len(tiles),
            "resolutions_m": sorted({t["resolution"] for t in tiles}),
        }
    frames = descent_frames(run.descent)
    rep["descent"] = {"n_frames": len(frames)}
    sheet = contact_sheet(frames, run.descent_sheet)
    if sheet:
        pictures["descent"] = sheet
    rep_nav, pic = navigation_section(run.root)
    if rep_nav is not None:
        rep["navigation"] = rep_nav
    if pic is not None:
        pictures["navigation: the fused site against the true one"] = pic
        from nodes.lander_camera.navigation import NAVIGATION_FRAMES

        if (run.root / NAVIGATION_FRAMES).is_file():
            pictures["navigation: the same frames on the fused site and on the true one"] = (
                run.root / NAVIGATION_FRAMES
            )
    from nodes.fusion.figures import timeline

    tl = timeline(run.timeline, rep["timings_s"])
    if tl is not None:
        pictures["stage timeline"] = tl
    from nodes.lib.failures import read_failures

    rep["failures"] = read_failures(out)
    rep["targets"] = target_rows(rep)
    rep["pictures"] = {k: str(v.relative_to(out)) for k, v in pictures.items()}
    rep = _jsonable(rep)
    write_text(run.report, json.dumps(rep, indent=1))
    write_text(run.report_html, render_html(rep))
    return rep


def navigation_section(root: Path) -> tuple[dict | None, Path | None]:
    """(the lander camera's ``navigation.json`` of the run, its picture), (None, None)
    without one; an unreadable one is reported as such."""
    from nodes.lander_camera.navigation import NAVIGATION_JSON, navigation_figure

    path = root / NAVIGATION_JSON
    if not path.is_file():
        return None, None
    try:
        doc = json.loads(path.read_text())
        return doc, navigation_figure(doc, root / "navigation.png")
    except (ValueError, KeyError, TypeError, OSError) as e:
        return {"error": f"{path.name}: {type(e).__name__}: {e}"}, None


def headline(rep: dict) -> list[str]:
    """The few lines a person wants at the end of a run."""
    lines = []
    for stem, m in rep.get("dem", {}).items():
        if "rmse_plane" in m:
            lines.append(
                f"{stem}: RMSE {m['rmse'] * 1e3:.2f} mm, "
                f"after plane {m['rmse_plane'] * 1e3:.2f} mm, "
                f"median |e| {m['median_abs_plane'] * 1e3:.2f} mm, "
                f"coverage {m['coverage'] * 100:.1f} %, "
                f"filled {m['filled_fraction'] * 100:.1f} %"
            )
    r = rep.get("resolution", {})
    if "half_transfer_mm" in r:
        lines.append(
            f"resolution: half the relief kept down to {r['half_transfer_mm']:.1f} mm; "
            f"stones {_pct(r.get('stone_height_ratio_median'))} of their height "
            f"(recall {_pct(r.get('stone_recall'))}), craters "
            f"{_pct(r.get('crater_depth_ratio_median'))} of their depth (medians)"
        )
    for q, o in rep.get("orientation", {}).items():
        if "rot_rms_deg" in o:
            lines.append(
                f"poses {q}: {o['rot_rms_deg']:.4f} deg / {o['centre_rms_mm']:.2f} mm RMS, aligned "
                f"{o['rot_rms_deg_aligned']:.4f} deg / {o['centre_rms_mm_aligned']:.2f} mm "
                f"({o['n_frames']} frames)"
            )
    if rep.get("descent", {}).get("n_frames"):
        lines.append(f"descent: {rep['descent']['n_frames']} frames")
    nav = rep.get("navigation", {})
    if isinstance(nav.get("worst_deviation_pct"), (int, float)):
        lines.append(
            f"navigation ({len(nav.get('approach_az_deg', [0]))} x {nav['frames']} frames from "
            f"{nav['h0_m']:g} m): fused / true site "
            f"worst deviation {nav['worst_deviation_pct']:.0f} % over KLT, ORB and odometry "
            f"(target <= {nav.get('target_pct', 10):g} %)"
        )
    fails = rep.get("failures") or []
    if fails:
        by_stage: dict[str, int] = {}
        for f in fails:
            by_stage[f.get("stage", "?")] = by_stage.get(f.get("stage", "?"), 0) + 1
        lines.append(
            f"failed items: {len(fails)} ("
            + ", ".join(f"{k} {n}" for k, n in by_stage.items())
            + "), listed in report.json"
        )
    if rep.get("ended"):
        lines.append(f"run ended early: {rep['ended']}")
    return lines


def render_html(rep: dict) -> str:
    def table(d: dict) -> str:
        rows = "".join(
            f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt(v))}</td></tr>"
            for k, v in d.items()
            if not isinstance(v, (dict, list))
        )
        return f"<table>{rows}</table>"

    parts = [
        "<!doctype html><meta charset=utf-8><title>regolab run report</title>",
        "<style>body{font:14px sans-serif;margin:2em}table{border-collapse:collapse;margin:.5em 0}"
        "th,td{border:1px solid #ccc;padding:2px 8px;text-align:left}"
        "img{max-width:48%;margin:4px}</style>",
        f"<h1>regolab run report</h1><p>{html.escape(rep.get('out', ''))}</p>",
        "<h2>Headline</h2><ul>"
        + "".join(f"<li>{html.escape(s)}</li>" for s in headline(rep))
        + "</ul>",
        _targets_html(rep.get("targets", [])),
        "<h2>Timings (s)</h2>" + table(rep.get("timings_s", {})),
    ]
    for stem, m in rep.get("dem", {}).items():
        parts.append(f"<h2>DEM {html.escape(stem)} against the truth (m)</h2>" + table(m))
    if rep.get("resolution"):
        r = rep["resolution"]
        parts.append(
            "<h2>DEM resolution against the truth (transfer at wavelength, mm)</h2>"
            + table({k: v for k, v in r.items() if k not in ("curve", "preview")})
            + table({f"keeps at {k} mm": v for k, v in r.get("keeps", {}).items()})
        )
    for q, o in rep.get("orientation", {}).items():
        parts.append(f"<h2>Poses {html.escape(q)} against the truth</h2>" + table(o))
    nav = rep.get("navigation")
    if nav and "fused" in nav:
        rows = {
            k: f"{_fmt(nav['fused'].get(k))} / {_fmt(nav['truth'].get(k))} = {_fmt(r)}"
            for k, r in nav.get("ratio", {}).items()
        }
        parts.append(
            "<h2>Navigation on the fused site / on the true one (lander camera)</h2>" + table(rows)
        )
    elif nav:
        parts.append("<h2>Navigation</h2>" + table(nav))
    fails = rep.get("failures") or []
    if fails:
        cols = ("stage", "pass_id", "item", "reason", "attempts")
        parts.append(
            f"<h2>Failed items ({len(fails)})</h2><table><tr>"
            + "".join(f"<th>{c}</th>" for c in cols)
            + "</tr>"
            + "".join(
                "<tr>" + "".join(f"<td>{html.escape(_fmt(f.get(c)))}</td>" for c in cols) + "</tr>"
                for f in fails
            )
            + "</table>"
        )
    parts.append(
        "<h2>Pictures</h2>"
        + "".join(
            f"<figure style='display:inline-block;width:48%'><img style='max-width:100%' "
            f"src='{_embedded(Path(rep.get('out', '.')) / p)}'>"
            f"<figcaption>{html.escape(k)}</figcaption></figure>"
            for k, p in rep.get("pictures", {}).items()
        )
    )
    return "\n".join(parts)


def _targets_html(rows: list[dict]) -> str:
    if not rows:
        return ""
    mark = {
        True: "<td style='color:#080'>&#10003; pass</td>",
        False: "<td style='color:#b00'>&#10007; miss</td>",
    }
    return (
        "<h2>Against the targets</h2>"
        "<table><tr><th>what</th><th>this run</th><th>target</th><th></th></tr>"
        + "".join(
            f"<tr><th>{html.escape(r['what'])}</th>"
            f"<td>{r['value']:.4g} {html.escape(r['unit'])}</td>"
            f"<td>{html.escape(r['target'])} {html.escape(r['unit'])}</td>{mark[r['pass']]}</tr>"
            for r in rows
        )
        + "</table>"
    )


def _embedded(path: Path) -> str:
    """A picture as a data URI: report.html stands alone (mailed, moved, opened anywhere)."""
    import base64

    kind = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}.get(
        path.suffix.lower(), "image/png"
    )
    try:
        data = path.read_bytes()
    except OSError:
        return html.escape(path.name)  # gone since the report was scored: a broken picture, named
    return f"data:{kind};base64,{base64.b64encode(data).decode()}"


def _pct(v) -> str:
    """A share (0..1) as a whole percentage, for a line a person reads."""
    return f"{100 * v:.0f} %" if isinstance(v, (int, float)) else "n/a"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "n/a" if v is None else str(v)
