"""``regolab match`` on the teddy files: a PFM that Middlebury's tools can score."""

import numpy as np
import pytest

from nodes.stereo.cli import main
from nodes.stereo.metrics import TEDDY, bad_pixels, load_teddy
from nodes.stereo.pfm import read_pfm, write_pfm


def test_pfm_round_trip(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    a[1, 2] = np.nan
    b = read_pfm(write_pfm(tmp_path / "a.pfm", a))
    assert np.isinf(b[1, 2]) and np.array_equal(np.where(np.isinf(b), 0, b), np.nan_to_num(a))


@pytest.mark.skipif(not (TEDDY / "im2.png").is_file(), reason="Middlebury teddy not in data/")
def test_match_cli_writes_scoreable_pfm(tmp_path, capsys):
    out = tmp_path / "disp.pfm"
    assert (
        main(
            [str(TEDDY / "im2.png"), str(TEDDY / "im6.png"), "--disparities", "64", "-o", str(out)]
        )
        == 0
    )
    d = read_pfm(out)
    _, _, gt, nocc = load_teddy()
    assert bad_pixels(np.where(np.isinf(d), np.nan, d), gt, nocc)["bad"] <= 7.0
    assert main([str(TEDDY / "nope.png"), str(TEDDY / "im6.png"), "-n", "64", "-o", str(out)]) == 2
    assert "cannot read" in capsys.readouterr().err
