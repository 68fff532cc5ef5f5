"""The reference data regolab uses, shipped beside the repository in ``../shared/data``.

The folder is the repository's sibling ``shared/`` (``REGOLAB_SHARED`` overrides it):
- ``KEPLER``: LOLA DEM of the crater Kepler, int16 half metres (read with ``scale=0.5``);
- ``TEDDY``: the Middlebury 2003 teddy pair with ground-truth disparities;
- ``VENDOR_EDS``: Nanotec's EDS of its C5-E-2-09 CiA 402 servo controller.
"""
from __future__ import annotations

import os
from pathlib import Path

SHARED = Path(os.environ.get("REGOLAB_SHARED", Path(__file__).resolve().parents[2] / "shared"))
KEPLER = SHARED / "data" / "lunar" / "kepler_lola.tif"
TEDDY = SHARED / "data" / "stereo" / "middlebury2003" / "teddy"
VENDOR_EDS = SHARED / "data" / "canopen" / "nanotec_C5-E-2-09.eds"
