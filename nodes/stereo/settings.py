"""The matcher's settings (``MatchParams``): each field is also a parameter of the stereo node
(``nodes/stereo/__main__.py``), declared here once with its help and unit. A module of its own,
light to import: the launcher reads the node's parameters without loading the matcher."""

from __future__ import annotations

from dataclasses import dataclass

from nodes.runtime.params import param


@dataclass(frozen=True)
class MatchParams:
    """Matcher settings; the defaults are tuned on Middlebury teddy (see tests/stereo)."""

    prefilter_sigma: float = param(0.6, "Gaussian blur before Census (noise)", unit="px")
    census_width: int = param(9, "Census window width", unit="px")
    census_height: int = param(7, "Census window height", unit="px")
    census_threshold: int = param(0, "grey levels (variant center)")
    census_variant: str = param("center", "Census reference", choices=("center", "mean"))
    P1: int = param(12, "SGM penalty of a 1 px disparity step, Hamming units (63 bits at 9x7)")
    P2: int = param(250, "SGM penalty of a larger step, Hamming units")
    p2_gamma: float = param(10.0, "P2 falls with the grey step (grey levels); 0: constant P2")
    lr_max_diff: int = param(3, "left-right check tolerance; < 0 switches the check off", unit="px")
    # near a disparity step SGM bridges occlusions with ramps that a loose check lets through;
    # off by default: on slanted surfaces (teddy) it invalidates good pixels too. The stereo
    # node turns it on for the testbed, where a pixel of disparity is centimetres of height
    lr_edge_radius: int = param(
        0, "near a disparity step (within this) the check allows 0.5 px; 0: off", unit="px"
    )
    lr_edge_spread: float = param(
        1.5, "... where the disparity spans more than this within lr_edge_radius", unit="px"
    )
    speckle_size: int = param(50, "regions smaller than this are removed", unit="px")
    speckle_range: float = param(3.0, "disparity step inside a region", unit="px")
    threads: int = param(1, "2: the two SGM sweeps side by side")
    subpixel: str = param(
        "equiangular", "SGM's own sub-pixel fit", choices=("equiangular", "parabola")
    )
    subpixel_radius: int = param(
        3, "> 0: sub-pixel from the window cost (subpixel.py); 0: SGM's own", unit="px"
    )
    refine_radius: int = param(
        0, "> 0: then least squares on the images (refine_continuous)", unit="px"
    )
    refine_min_texture: float = param(
        25.0, "a window with less grey-level variance keeps the window-cost fit (grey levels^2)"
    )

    @property
    def census_window(self) -> tuple[int, int]:
        """(width, height) of the Census window, pixels."""
        return (self.census_width, self.census_height)
