"""The reference data regolab uses, shipped inside the repository in ``data/`` (each file's
source and licence in its folder's README; ``REGOLAB_DATA`` points elsewhere):
- ``KEPLER``: LOLA DEM of the crater Kepler, int16 half metres (read with ``scale=0.5``);
- ``TEDDY``: the Middlebury 2003 teddy pair with ground-truth disparities;
- ``VENDOR_EDS``: Nanotec's EDS of its C5-E-2-09 CiA 402 servo controller.
"""

from __future__ import annotations

import os
from pathlib import Path

DATA = Path(os.environ.get("REGOLAB_DATA", Path(__file__).resolve().parents[1] / "data"))
KEPLER = DATA / "lunar" / "kepler_lola.tif"
TEDDY = DATA / "stereo" / "middlebury2003" / "teddy"
VENDOR_EDS = DATA / "canopen" / "nanotec_C5-E-2-09.eds"
