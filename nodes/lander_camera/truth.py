"""Truth layers of a rendered frame: what each pixel sees, from the scene the frame was cast in.

Per pixel (H, W), from the ray's hit (range along the ray, the layer hit) and the finest
level of that layer's heights (site_enu, the scene frame):

- ``range``: float32 m along the ray, NaN = sky (the frame's own range image);
- ``position``: (H, W, 3) float32 hit point, in the request's frame (m);
- ``normal``: (H, W, 3) float32 unit surface normal, in the request's frame;
- ``slope_deg``: float32, the normal's angle to the local vertical (the sphere's radial at
  the hit, not the site's z: 0.66 deg apart 20 km from the site);
- ``incidence_deg``: float32, the angle between the normal and the sun;
- ``shadow``: uint8, 1 = in shadow (the lit fraction of the horizon map below 1/2, or the
  sun behind the facet), 0 = sunlit, 255 = sky;
- ``hazard``: uint8, 1 = slope above ``hazard_slope_deg`` or on a stone of at least
  ``hazard_size_m`` from the site's feature list (``truth/features.json`` of the run, where
  the node is given it: ``stones_in_crs``), 0 = safe, 255 = sky;
- ``tile``: int8 index of the tile layer hit (``info``'s ``tiles``, highest priority
  first), -1 = sky;
- ``site``: uint8, 1 = the pixel sees the landing site's DEM (the highest-priority tile);
- ``landing_site``: uint8, 1 = inside the outline of a landing site of the run's
  ``truth/landing_sites.json`` (where the node is given it: ``landing_sites_in_crs``), 0 =
  outside, 255 = sky.

NaN (float layers) or the sky value (integer layers) where the ray meets no terrain.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the renderer's modules compile with numba: imported where they run
    from .frames import SiteFrame
    from .render import Frame, Renderer

LAYERS = (
    "range",
    "position",
    "normal",
    "slope_deg",
    "incidence_deg",
    "shadow",
    "hazard",
    "tile",
    "site",
    "landing_site",
)
HAZARD_SLOPE_DEG = 10.0
HAZARD_SIZE_M = 0.3


def stones_in_crs(features: dict, site: dict) -> np.ndarray:
    """(N, 6) float64 rows (cx, cy, a, b, angle_rad, sharp) of the stones of a feature list
    (``{"frame": "bin", "features": [...]}``, sim/scenario.py) placed as the tile index's
    ``site`` records (``bin_centre``, ``scale``, ``heading_deg``: bin metres x scale, turned
    clockwise by the heading, the bin centre at site x, y): CRS metres, semi-axes a >= b in
    metres, the major axis's angle counterclockwise from CRS x."""
    import math

    if features.get("frame") != "bin" or not isinstance(features.get("features"), list):
        raise ValueError("the feature list needs frame 'bin' and a list 'features'")
    if "bin_centre" not in site or "scale" not in site:
        raise ValueError(
            "the tile index does not record the bin placement (site.bin_centre, site.scale)"
        )
    h = math.radians(float(site.get("heading_deg", 0.0)))
    ch, sh = math.cos(h), math.sin(h)
    k = float(site["scale"])
    rows = []
    for f in features["features"]:
        if f.get("kind") != "stone":
            continue
        dx = f["centre"][0] - site["bin_centre"][0]
        dy = f["centre"][1] - site["bin_centre"][1]
        a, b = f["semi_axes"]
        rows.append(
            (
                site["x"] + k * (dx * ch + dy * sh),
                site["y"] + k * (-dx * sh + dy * ch),
                k * a,
                k * b,
                math.radians(f["angle_deg"]) - h,
                float(bool(f.get("sharp"))),
            )
        )
    return np.array(rows, np.float64).reshape(-1, 6)


def landing_sites_in_crs(doc: dict, site: dict) -> list[np.ndarray]:
    """The outlines ((n, 2) CRS metres) of the landing sites of ``truth/landing_sites.json``
    (``{"frame": "bin", "sites": [{"outline": [[x, y], ...]}, ...]}``), placed as the tile
    index's ``site`` records (``stones_in_crs``)."""
    if doc.get("frame", "bin") != "bin" or not isinstance(doc.get("sites"), list):
        raise ValueError("the landing sites need frame 'bin' and a list 'sites'")
    if "bin_centre" not in site or "scale" not in site:
        raise ValueError(
            "the tile index does not record the bin placement (site.bin_centre, site.scale)"
        )
    from nodes.fusion.blend import bin_to_crs

    out = []
    for s in doc["sites"]:
        xy = np.asarray(s["outline"], np.float64).reshape(-1, 2)
        x, y = bin_to_crs(
            xy[:, 0] - site["bin_centre"][0],
            xy[:, 1] - site["bin_centre"][1],
            site["x"],
            site["y"],
            site["scale"],
            site.get("heading_deg", 0.0),
        )
        out.append(np.column_stack([x, y]))
    return out


def on_stones(x: np.ndarray, y: np.ndarray, stones: np.ndarray, min_size_m: float) -> np.ndarray:
    """Boolean mask of the points (x, y) (N,) inside the footprint of a stone (rows of
    ``stones_in_crs``) whose size (2 a) is at least ``min_size_m``: an ellipse, or the
    rectangle of a sharp block."""
    out = np.zeros(x.shape, bool)
    big = stones[2 * stones[:, 2] >= min_size_m]
    if len(big) == 0 or x.size == 0:
        return out
    from scipy.spatial import cKDTree

    tree = cKDTree(np.column_stack([x, y]))
    for cx, cy, a, b, ang, sharp in big:
        idx = np.asarray(tree.query_ball_point((cx, cy), a * (1.415 if sharp else 1.0)), int)
        if idx.size == 0:
            continue
        c, s = np.cos(ang), np.sin(ang)
        u = ((x[idx] - cx) * c + (y[idx] - cy) * s) / a
        v = (-(x[idx] - cx) * s + (y[idx] - cy) * c) / b
        inside = np.maximum(np.abs(u), np.abs(v)) <= 1.0 if sharp else u * u + v * v <= 1.0
        out[idx[inside]] = True
    return out


def hit_points(renderer: Renderer, f: Frame) -> np.ndarray:
    """(H, W, 3) float64 scene points of the frame's hits (NaN = sky)."""
    d = renderer.camera.rays().astype(np.float64) @ np.asarray(f.R, float)  # rows R^T d
    return np.asarray(f.C, float) + d * f.range[..., None].astype(np.float64)


def surface_normals(scene, X: np.ndarray, layer: np.ndarray) -> np.ndarray:
    """(..., 3) unit normals (site_enu) of the bilinear finest level of the layer hit at the
    points X (..., 3); NaN where layer < 0. Central differences a quarter cell wide."""
    from .scene import sample_bilinear

    n = np.full(X.shape, np.nan)
    for i, L in enumerate(scene.layers):
        m = layer == i
        if not m.any():
            continue
        xmin, xmax, ymin, ymax = L.box
        x, y = np.clip(X[m, 0], xmin, xmax), np.clip(X[m, 1], ymin, ymax)
        e = 0.25 * L.res

        def h(xx, yy, L=L):
            return sample_bilinear(L.height, L.x0, L.y0, L.res, xx, yy).astype(np.float64)

        # one-sided at the layer's border (the samples end there)
        xa, xb = np.minimum(x + e, xmax), np.maximum(x - e, xmin)
        ya, yb = np.minimum(y + e, ymax), np.maximum(y - e, ymin)
        gx = (h(xa, y) - h(xb, y)) / (xa - xb)
        gy = (h(x, ya) - h(x, yb)) / (ya - yb)
        v = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        n[m] = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return n


def truth_layers(
    renderer: Renderer,
    f: Frame,
    names,
    site_frame: SiteFrame | None = None,
    hazard_slope_deg: float = HAZARD_SLOPE_DEG,
    stones: np.ndarray | None = None,
    hazard_size_m: float = HAZARD_SIZE_M,
    landing_sites: list | None = None,
) -> dict[str, np.ndarray]:
    """The layers ``names`` (of ``LAYERS``) of frame ``f`` rendered by ``renderer``; vectors
    in the body-fixed frame when ``site_frame`` is given, else site_enu; ``stones``: rows of
    ``stones_in_crs`` for the hazard layer (None: slopes only); ``landing_sites``: outlines
    of ``landing_sites_in_crs`` for the landing_site layer (None: all 0)."""
    from .scene import sample_bilinear

    s = renderer.scene
    sky = f.layer < 0
    X = hit_points(renderer, f)
    out: dict[str, np.ndarray] = {}
    need_n = {"normal", "slope_deg", "incidence_deg", "shadow", "hazard"} & set(names)
    if need_n:
        nrm = surface_normals(s, X, f.layer)
        if s.curvature:  # the sphere's centre lies R under the site's tangent point
            up = X - np.array([s.site["x"], s.site["y"], -s.radius_m])
            up /= np.linalg.norm(up, axis=-1, keepdims=True)
        else:
            up = np.array([0.0, 0.0, 1.0])
        slope = np.degrees(np.arccos(np.clip(np.sum(nrm * up, axis=-1), -1.0, 1.0)))
        cos_i = nrm @ s.sun_vector
    for k in names:
        if k == "range":
            out[k] = f.range
        elif k == "position":
            P = X if site_frame is None else site_frame.to_body_fixed(X)
            out[k] = P.astype(np.float32)
        elif k == "normal":
            N = nrm if site_frame is None else nrm @ site_frame.axes.T
            out[k] = N.astype(np.float32)
        elif k == "slope_deg":
            out[k] = slope.astype(np.float32)
        elif k == "incidence_deg":
            out[k] = np.degrees(np.arccos(np.clip(cos_i, -1.0, 1.0))).astype(np.float32)
        elif k == "shadow":
            lit = np.full(f.layer.shape, np.nan)
            for i, L in enumerate(s.layers):
                m = f.layer == i
                if m.any():
                    lit[m] = sample_bilinear(
                        s.level_view(s.lflat, i, 0), L.x0, L.y0, L.res, X[m, 0], X[m, 1]
                    )
            sh = ((lit < 0.5) | (cos_i <= 0.0)).astype(np.uint8)
            sh[sky] = 255
            out[k] = sh
        elif k == "hazard":
            hz = slope > hazard_slope_deg
            if stones is not None:
                hit = ~sky
                hz[hit] |= on_stones(X[hit, 0], X[hit, 1], stones, hazard_size_m)
            hz = hz.astype(np.uint8)
            hz[sky] = 255
            out[k] = hz
        elif k == "tile":
            out[k] = f.layer.copy()
        elif k == "site":
            # the highest-priority tile, and the procedural detail laid over it
            site = (f.layer == 0) | (
                (f.layer == 1) if s.layers[0].name.endswith("+detail") else False
            )
            out[k] = site.astype(np.uint8)
        elif k == "landing_site":
            m = np.zeros(f.layer.shape, bool)
            hit = ~sky
            if landing_sites:
                from matplotlib.path import Path as Polygon

                pts = X[hit][:, :2]
                inside = np.zeros(len(pts), bool)
                for outline in landing_sites:
                    inside |= Polygon(outline).contains_points(pts)
                m[hit] = inside
            ls = m.astype(np.uint8)
            ls[sky] = 255
            out[k] = ls
        else:
            raise ValueError(f"unknown truth layer {k!r} (known: {', '.join(LAYERS)})")
    return out
