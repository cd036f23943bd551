"""A training run that starts from the library's own primitive (daisyd.learning.warmstart)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from daisyd.learning.train import TrainingConfig, TrainingSession
from daisyd.learning.warmstart import WarmStartSession
from daisyd.library import SHIPPED_LIBRARY, SHIPPED_NN_LIBRARY, PrimitiveLibrary, fingerprint
from daisyd.primitives import NeuralPrimitive, SinusoidPrimitive

PHASES = np.linspace(0.0, 1.0, 25, endpoint=False)


def _angles(primitive: object) -> np.ndarray:
    q, _ = primitive.evaluate(PHASES, np.zeros(18))  # type: ignore[attr-defined]
    return np.asarray(q)


@pytest.mark.parametrize("symmetry", ["none", "mirror"])
def test_the_run_starts_from_the_primitive_given(tmp_path: Path, symmetry: str) -> None:
    start = PrimitiveLibrary.load(SHIPPED_LIBRARY)["forward"]
    assert isinstance(start, SinusoidPrimitive)
    config = TrainingConfig(primitive="forward", iterations=1, symmetry=symmetry, init_candidates=1)
    session = WarmStartSession(tmp_path / "run", config, start)
    try:
        assert np.allclose(_angles(session.primitive), _angles(start), atol=1e-5)
        assert session.samples == 0 and session.iteration == 0
    finally:
        session.close()
    # A random draw is far from it: the start is what made the difference.
    plain = TrainingConfig(primitive="forward", iterations=1, symmetry=symmetry, init_candidates=1, seed=3)
    drawn = TrainingSession(tmp_path / "drawn", plain)
    try:
        assert not np.allclose(_angles(drawn.primitive), _angles(start), atol=1e-2)
    finally:
        drawn.close()


def test_a_network_starts_from_the_network_given(tmp_path: Path) -> None:
    start = PrimitiveLibrary.load(SHIPPED_NN_LIBRARY)["forward"]
    assert isinstance(start, NeuralPrimitive)
    config = TrainingConfig(primitive="forward", controller="nn", iterations=1, symmetry=start.symmetry,
                            init_candidates=1)
    session = WarmStartSession(tmp_path / "run", config, start)
    try:
        assert np.allclose(_angles(session.primitive), _angles(start), atol=1e-5)
    finally:
        session.close()
    other = "none" if start.symmetry != "none" else "mirror"
    with pytest.raises(ValueError, match="symmetry"):
        WarmStartSession(tmp_path / "other", TrainingConfig(primitive="forward", controller="nn", iterations=1,
                                                            symmetry=other, init_candidates=1), start)


def test_refusals(tmp_path: Path) -> None:
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    with pytest.raises(ValueError, match="init_candidates"):
        WarmStartSession(tmp_path / "a", TrainingConfig(primitive="forward", iterations=1), library["forward"])
    config = TrainingConfig(primitive="turn", iterations=1, symmetry="none", init_candidates=1)
    WarmStartSession(tmp_path / "b", config, library["turn_right"]).close()
    again = WarmStartSession(tmp_path / "b", config, library["turn_right"])  # resumed with the same start: fine
    again.close()
    with pytest.raises(ValueError, match="another primitive"):
        WarmStartSession(tmp_path / "b", config, library["forward"])
    assert fingerprint(library["forward"]) != fingerprint(library["turn_right"])
