"""The refined block of a small simulated scan as a COLMAP model, read back by pycolmap:
the same poses, rig and tie points, reprojecting as the adjustment did."""

import numpy as np
import pycolmap

from nodes.orientation.colmap_model import block_reconstruction, write_colmap
from nodes.orientation.pipeline import OrientParams, orient_frames


def test_the_refined_block_reads_back_in_pycolmap(small_scan, tmp_path):
    sc, frames, Rt, Ct, cams = small_scan(3)
    res = orient_frames(
        frames, cams, OrientParams(z_ref=sc.plan.nominal_height, relief=sc.plan.relief)
    )
    assert res.oriented.all()
    write_colmap(block_reconstruction(res.block, res.keys), tmp_path / "colmap")
    for sub in ("sparse", "text"):
        names = {p.name for p in (tmp_path / "colmap" / sub).iterdir()}
        ext = ".bin" if sub == "sparse" else ".txt"
        assert {
            f"{n}{ext}" for n in ("cameras", "images", "points3D", "rigs", "frames")
        } <= names, names
        rec = pycolmap.Reconstruction(str(tmp_path / "colmap" / sub))
        assert rec.num_images() == len(frames) and rec.num_reg_images() == len(frames)
        assert rec.num_frames() == len({f.station for f in frames}) and rec.num_rigs() == 1
        by_name = {im.name: im for im in rec.images.values()}
        assert set(by_name) == {f.key.replace("/", "_") for f in frames}
        for i, f in enumerate(frames):
            M = by_name[f.key.replace("/", "_")].cam_from_world().matrix()
            R, t = M[:, :3], M[:, 3]
            assert np.allclose(R, res.R[i], atol=1e-9)
            assert np.allclose(-R.T @ t, res.C[i], atol=1e-9)  # the bin frame, metres
        # the tie points reproject as in the adjustment (pixel convention, cameras, poses)
        assert rec.num_points3D() > 100
        err = rec.compute_mean_reprojection_error()
        assert err < 0.1, err
        assert abs(err - res.total_rms_px) < 0.05
