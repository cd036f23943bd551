import pytest

from backend_contract import BackendContract
from daisyd.sim.backend import PyBulletBackend


class TestPyBulletBackend(BackendContract):
    @pytest.fixture
    def backend(self):
        b = PyBulletBackend()
        yield b
        b.close()
