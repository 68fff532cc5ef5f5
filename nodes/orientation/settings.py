"""The orientation's settings (``OrientParams``): the fields the orientation node exposes are
its parameters too (``nodes/orientation/__main__.py``), declared here once with their help and
unit. A module of its own, light to import: the launcher reads the node's parameters without
loading the pipeline (scipy, numba, pycolmap)."""

from __future__ import annotations

from dataclasses import dataclass

from nodes.runtime.params import param


@dataclass
class OrientParams:
    """The orientation's settings; those the orientation node exposes are its parameters too
    (``param``: help and unit, nodes/runtime/params.py)."""

    max_points: int = param(300, "Förstner points per frame")
    grid: int = param(5, "cells per side over which they are spread")
    sigma: float = param(1.5, "structure-tensor scale", unit="px")
    half: int = param(7, "template half size", unit="px")
    min_overlap: float = param(0.25, "fraction of a frame's points that must fall into the other")
    z_ref: float = param(0.0, "nominal terrain height (plan.nominal_height)", unit="m")
    relief: float = param(0.3, "heights searched within z_ref +- relief (plan.relief)", unit="m")
    pose_px: float = param(4.0, "search margin for the nominal poses' error", unit="px")
    min_ncc: float = param(0.7, "smallest accepted normalised cross-correlation")
    lsm_sigma_px: float = param(0.1, "largest accepted LSM position std", unit="px")
    gric_sigma_px: float = param(0.05, "matching noise for GRIC", unit="px")
    ransac_px: float = param(1.0, "RANSAC inlier distance", unit="px")
    min_pair: int = param(12, "matches for a pair to count")
    check_px: float = param(6.0, "triplet test: reprojection with nominal poses", unit="px")
    min_points: int = param(15, "observations for a frame to be oriented")
    max_rms_px: float = param(0.3, "a frame above this after adjustment is not oriented", unit="px")
    sigma_t: float = param(0.002, "axis / beam translation uncertainty (1 sigma)", unit="m")
    sigma_r_deg: float = param(0.02, "beam rotation uncertainty (1 sigma)", unit="deg")
    threads: int = param(1, "Ceres threads of the final adjustment (the machine is shared)")
