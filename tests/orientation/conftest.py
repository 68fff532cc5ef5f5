import pytest

from .synth import render_scan


def scan(model: int, seed: int = 1, scale: str = "small"):
    """Rendered half-resolution frames of a small simulated scan with nominal and true poses."""
    sc, frames, Rt, Ct, _, cams = render_scan(model, seed, scale)
    return sc, frames, Rt, Ct, cams


_cache: dict[int, tuple] = {}


@pytest.fixture(scope="session")
def small_scan():
    def get(model):
        if model not in _cache:
            _cache[model] = scan(model)
        return _cache[model]

    return get
