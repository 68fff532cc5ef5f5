"""The inclusion's parameters (``blend.py``), declared once: ``blend.DEFAULTS`` and the fusion
node's parameters (``nodes/fusion/__main__.py``) both come from here. A module of its own,
light to import: the launcher reads the node's parameters without loading the inclusion."""

from __future__ import annotations

from nodes.runtime.params import Param

BLEND_PARAMS = {
    "scale": Param(float, 100.0, "bin metres -> lunar metres (100: 3 mm cells -> 0.3 m)"),
    "k": Param(float, 2.0, "annealing exponent of eq. 3"),
    "n": Param(int, 200, "iterations of eq. 4 (diffusion length sqrt(2 n tau) cells)"),
    "tau": Param(float, 0.2, "time step of eq. 4, cell units (stable for tau * a <= 1/4)"),
    "blend_size_m": Param(float, 2000.0, "side of the square blend tile on the site", unit="m"),
    "blend_res": Param(float, 10.0, "coarsest blend cell; finer when the base is", unit="m"),
    "a_margin_m": Param(float, 100.0, "conductivity 1 up to this outside the site", unit="m"),
    "a_taper_m": Param(float, 400.0, "then a cosine taper to 0 over this", unit="m"),
    "taper_m": Param(float, 30.0, "v_mask: cosine taper inside the site's edge", unit="m"),
    "tile_m": Param(float, 2000.0, "side of the global tiles", unit="m"),
    "keep_plane": Param(bool, True, "restore the base's plane over the site after eq. 4"),
}
