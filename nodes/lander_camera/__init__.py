"""The simulated lander camera: multi-resolution DEM tiles ray cast on the CPU.

Modules: ``scene`` (tile index -> layers, pyramids, shadow maps), ``horizon`` (sun horizon
sweep), ``raycast`` (numba kernel), ``camera`` (pinhole + distortion), ``photometry``
(lunar-Lambert, exposure, noise), ``render`` (one frame), ``trajectory`` (descent),
``descent`` (render a trajectory to files, the fig. 6 strip), ``testset`` (a tile set built
from the Kepler DEM or synthetic terrain), ``hil`` (pose
service helpers), ``frames`` (the site's tangent frame and the Moon's body-fixed frame);
``__main__`` is the node.
"""
