"""The reference data regolab uses, shipped inside the repository in ``data/`` (each file's
source and licence in its folder's README; ``REGOLAB_DATA`` points elsewhere):
- ``KEPLER``: LOLA DEM of the crater Kepler, int16 half metres (read with ``scale=0.5``);
- ``TEDDY``: the Middlebury 2003 teddy pair with ground-truth disparities;
- ``VENDOR_EDS``: Nanotec's EDS of its C5-E-2-09 CiA 402 servo controller;
- ``DRIVE_EDS``: the EDS of the simulated drive (``python -m sim.drive.make_eds`` writes it),
  the motion node's default; always the repository's own, whatever ``REGOLAB_DATA`` says.
"""

from __future__ import annotations

import os
from pathlib import Path

REPOSITORY_DATA = Path(__file__).resolve().parents[2] / "data"
DATA = Path(os.environ.get("REGOLAB_DATA", REPOSITORY_DATA))
KEPLER = DATA / "lunar" / "kepler_lola.tif"
TEDDY = DATA / "stereo" / "middlebury2003" / "teddy"
VENDOR_EDS = DATA / "canopen" / "nanotec_C5-E-2-09.eds"
DRIVE_EDS = REPOSITORY_DATA / "canopen" / "regolab_drive.eds"
