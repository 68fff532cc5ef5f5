"""The layout of a run's folder (a launch file's ``out``), written once: every node, the
report and the simulation ask ``RunFolder(out)`` for the path of what they write or read.

    setup/calibration.json, setup/plan.json   the rig and the scan (sim.testbed, or the operator)
    truth/height.tif, height_fine.tif, poses.json, perturbations.json, landing_sites.json,
          features.json                       what the simulation knows (sim.scenario)
    site/base.tif, site/global.tif            the lunar site's base and coarse DEMs (sim.site)
    poses/<quality>.json, poses/colmap/       orientation (preview, refined; the block)
    depth/<pass_id>/...                       stereo's depth files (nodes.lib.depth_files)
    dem/<stem>.tif ...                        fusion's DEMs and their layers, figures, inputs
    tiles/index.json, tiles/blend_metrics.json  fusion's landing-site tiles
    descent/                                  the lander camera's frames (poses.json, images)
    failures/<stage>.json                     what each stage gave up (nodes.lib.failures)
    report.json, report.html, timeline.png, descent_contact_sheet.png   the report

Paths only: a ``RunFolder`` creates nothing; the writer makes the folder it writes in.
"""

from __future__ import annotations

import os
from pathlib import Path


class RunFolder:
    """The paths of one run's artefacts under ``root``."""

    # written before the chain starts; what a replay copies from an acquisition
    SETUP, TRUTH = "setup", "truth"

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"RunFolder({str(self.root)!r})"

    # --- set-up and truth ---------------------------------------------------------------
    @property
    def setup(self) -> Path:
        return self.root / self.SETUP

    @property
    def calibration(self) -> Path:
        return self.setup / "calibration.json"

    @property
    def plan(self) -> Path:
        return self.setup / "plan.json"

    @property
    def truth(self) -> Path:
        return self.root / self.TRUTH

    @property
    def truth_height(self) -> Path:
        """The true heights at the DEM grid's cell centres (GeoTIFF, bin frame)."""
        return self.truth / "height.tif"

    @property
    def truth_height_fine(self) -> Path:
        """The terrain grid itself (GeoTIFF, bin frame)."""
        return self.truth / "height_fine.tif"

    @property
    def truth_poses(self) -> Path:
        return self.truth / "poses.json"

    @property
    def truth_perturbations(self) -> Path:
        return self.truth / "perturbations.json"

    @property
    def truth_landing_sites(self) -> Path:
        return self.truth / "landing_sites.json"

    @property
    def truth_features(self) -> Path:
        return self.truth / "features.json"

    @property
    def site(self) -> Path:
        return self.root / "site"

    @property
    def site_base(self) -> Path:
        return self.site / "base.tif"

    @property
    def site_global(self) -> Path:
        return self.site / "global.tif"

    # --- what the stages write ------------------------------------------------------------
    def poses(self, quality: str) -> Path:
        """Orientation's poses of one quality (``preview``, ``refined``)."""
        return self.root / "poses" / f"{quality}.json"

    @property
    def colmap(self) -> Path:
        """Orientation's refined block as a COLMAP model (a folder)."""
        return self.root / "poses" / "colmap"

    @property
    def depth(self) -> Path:
        return self.root / "depth"

    @property
    def dem(self) -> Path:
        return self.root / "dem"

    def dem_raster(self, stem: str) -> Path:
        """``dem/<stem>.tif``: pel_dem_preview, pel_dem, and their layers (``pel_dem_count``)."""
        return self.dem / f"{stem}.tif"

    @property
    def tiles(self) -> Path:
        return self.root / "tiles"

    @property
    def tile_index(self) -> Path:
        return self.tiles / "index.json"

    @property
    def blend_metrics(self) -> Path:
        return self.tiles / "blend_metrics.json"

    @property
    def descent(self) -> Path:
        return self.root / "descent"

    @property
    def failures(self) -> Path:
        return self.root / "failures"

    @property
    def report(self) -> Path:
        return self.root / "report.json"

    @property
    def report_html(self) -> Path:
        return self.root / "report.html"

    @property
    def timeline(self) -> Path:
        """The report's picture of the stages in time."""
        return self.root / "timeline.png"

    @property
    def descent_sheet(self) -> Path:
        """The report's contact sheet of the descent frames."""
        return self.root / "descent_contact_sheet.png"


def written_since(path: str | os.PathLike, t: float) -> bool:
    """Whether ``path`` is a file last written at or after ``t`` (epoch s, the launch): this
    run's, not one an earlier run left in the same folder (what a respawned node catches up
    from)."""
    try:
        return Path(path).stat().st_mtime >= t
    except OSError:
        return False
