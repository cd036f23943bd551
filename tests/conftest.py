import numpy as np
import pytest

from daisyd.sim.backend import PyBulletBackend


@pytest.fixture
def sim():
    """A fresh simulated Daisy standing at the origin (lockstep, perfect tracking)."""
    backend = PyBulletBackend()
    yield backend
    backend.close()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
