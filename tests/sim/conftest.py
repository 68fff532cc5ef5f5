import pytest

from sim.scenario import Scenario


@pytest.fixture(scope="session")
def sc3():
    """The small model-3 scenario most tests share (built once)."""
    return Scenario(model=3, seed=1, scale="small")
