import json
import subprocess
import sys
from multiprocessing.connection import Listener

import numpy as np
import pytest
import torch

from daisyd import robot
from daisyd.library import LibraryError, PrimitiveLibrary, current_version, list_versions
from daisyd.primitives import MirroredPrimitive, NeuralPrimitive, SinusoidPrimitive, StandStill, ToPose


def _random_sinusoid(rng):
    return SinusoidPrimitive(rng.uniform(0, 0.3, 18), rng.uniform(-np.pi, np.pi, 18), robot.STAND_POSE + 0.05)


def test_sinusoid_is_the_papers_formula(rng):
    prim = _random_sinusoid(rng)
    t = np.array([0.0, 0.25, 0.6])
    q, dq = prim.evaluate(t, robot.STAND_POSE)
    expected = prim.amplitude * np.sin(2 * np.pi * t[:, None] + prim.phase_offset) + prim.offset
    assert q.shape == (3, 18) and np.allclose(q, expected)
    eps = 1e-6
    q_eps, _ = prim.evaluate(t + eps, robot.STAND_POSE)
    assert np.allclose((q_eps - q) / eps, dq, atol=1e-4)
    assert prim.params.shape == (54,)
    assert np.allclose(SinusoidPrimitive.from_params(prim.params).params, prim.params)


def test_sinusoid_refuses_bad_parameters():
    with pytest.raises(ValueError):
        SinusoidPrimitive.from_params(np.zeros(53))
    with pytest.raises(ValueError):
        SinusoidPrimitive(np.full(18, np.nan), np.zeros(18), np.zeros(18))


def test_neural_primitive_stays_inside_the_joint_range_and_differentiates():
    torch.manual_seed(0)
    prim = NeuralPrimitive()
    t = np.linspace(0, 1, 50, endpoint=False)
    q, dq = prim.evaluate(t, robot.STAND_POSE)
    assert q.shape == (50, 18) and np.abs(dq).max() > 0
    eps = 1e-3
    q_eps, _ = prim.evaluate(t + eps, robot.STAND_POSE)
    # ReLU kinks make a finite difference wrong at a few phases; it must agree almost everywhere.
    err = np.abs((q_eps - q) / eps - dq)
    assert np.mean(err < 0.02 * np.abs(dq).max()) > 0.95
    saturated = NeuralPrimitive()
    for layer in saturated.net.body:
        if isinstance(layer, torch.nn.Linear):
            torch.nn.init.normal_(layer.weight, std=3.0)  # push the tanh into saturation
            torch.nn.init.normal_(layer.bias, std=3.0)
    q, _ = saturated.evaluate(t, robot.STAND_POSE)
    assert np.all(q >= robot.JOINT_LOWER - 1e-6) and np.all(q <= robot.JOINT_UPPER + 1e-6)
    assert np.isclose(q, robot.JOINT_UPPER, atol=1e-3).any()
    # The paper's architecture: 1 -> 64 -> 64 -> 18.
    shapes = [tuple(layer.weight.shape) for layer in prim.net.body if isinstance(layer, torch.nn.Linear)]
    assert shapes == [(64, 1), (64, 64), (18, 64)]


CORE_LIKE_RECEIVER = """
import sys
from multiprocessing.connection import Client
import numpy as np
from daisyd import robot
conn = Client(sys.argv[1], family="AF_UNIX", authkey=b"daisyd-test")
prim = conn.recv()
q, dq = prim.evaluate(np.linspace(0, 1, 8, endpoint=False), robot.STAND_POSE)
conn.send((q, dq))
"""


def test_a_neural_primitive_reaches_a_process_it_did_not_start_through_multiprocessing(tmp_path):
    # As the daemon sends a cycle to the control core: multiprocessing's pickler over a connection to a
    # process with its own authkey. Tensors pickled as torch shares them (file descriptors fetched from this
    # process) cannot be fetched there ("digest sent was rejected"), which killed the core's receiver.
    torch.manual_seed(3)
    prim = NeuralPrimitive(symmetry="mirror")
    address = str(tmp_path / "sock")
    with Listener(address, family="AF_UNIX", authkey=b"daisyd-test") as listener:
        child = subprocess.Popen([sys.executable, "-c", CORE_LIKE_RECEIVER, address], stderr=subprocess.PIPE)
        answer = None
        try:
            with listener.accept() as conn:
                conn.send(prim)
                if conn.poll(60):
                    answer = conn.recv()
        except EOFError:
            pass  # the receiver died: its stderr says why
        finally:
            _, err = child.communicate(timeout=60)
    assert child.returncode == 0 and answer is not None, err.decode()[-800:]
    q, dq = answer
    q_here, dq_here = prim.evaluate(np.linspace(0, 1, 8, endpoint=False), robot.STAND_POSE)
    np.testing.assert_array_equal(q, q_here)
    np.testing.assert_array_equal(dq, dq_here)


def test_mirror_of_a_primitive_is_its_reflection(rng):
    prim = _random_sinusoid(rng)
    mirror = MirroredPrimitive(prim)
    t = np.linspace(0, 1, 7)
    q, dq = prim.evaluate(t, robot.STAND_POSE)
    qm, dqm = mirror.evaluate(t, robot.STAND_POSE)
    assert np.allclose(qm, robot.mirror_joints(q)) and np.allclose(dqm, robot.mirror_joints(dq))
    assert np.allclose(MirroredPrimitive(mirror).evaluate(t, robot.STAND_POSE)[0], q)


def test_stand_still_holds_the_cycle_start():
    q0 = robot.STAND_POSE + 0.1
    q, dq = StandStill().evaluate(np.linspace(0, 1, 5), q0)
    assert np.allclose(q, q0) and np.all(dq == 0)


def test_to_pose_moves_from_the_cycle_start_to_its_target_and_rests_at_both_ends():
    start = robot.STAND_POSE + 0.2 * np.sin(np.arange(18))
    prim = ToPose(robot.STAND_POSE)
    t = np.linspace(0.0, 1.0, 201)
    q, dq = prim.evaluate(t, start)
    assert np.allclose(q[0], np.clip(start, robot.JOINT_LOWER, robot.JOINT_UPPER)) and np.allclose(q[-1], robot.STAND_POSE)
    assert np.allclose(dq[0], 0.0) and np.allclose(dq[-1], 0.0)
    assert np.allclose(np.gradient(q, t, axis=0)[1:-1], dq[1:-1], atol=1e-3)
    assert np.all(q >= robot.JOINT_LOWER) and np.all(q <= robot.JOINT_UPPER)


def test_library_saves_versions_and_loads_them_back(tmp_path, rng):
    torch.manual_seed(1)
    lib = PrimitiveLibrary({"forward": _random_sinusoid(rng), "turn_right": NeuralPrimitive(), "stand": StandStill()},
                           provenance={"command": "test"})
    lib.with_mirror("turn_left", "turn_right")
    assert lib.save(tmp_path) == 1
    lib.sections["coarse_models"] = {"forward": [0.3, 0.0, 0.0]}
    assert lib.save(tmp_path) == 2
    assert list_versions(tmp_path) == [1, 2] and current_version(tmp_path) == 2
    loaded = PrimitiveLibrary.load(tmp_path)
    assert loaded.version == 2 and loaded.names == ["forward", "turn_right", "stand", "turn_left"]
    assert loaded.sections["coarse_models"]["forward"] == [0.3, 0.0, 0.0]
    t = np.linspace(0, 1, 11)
    for name in lib.names:
        assert np.allclose(loaded[name].evaluate(t, robot.STAND_POSE)[0], lib[name].evaluate(t, robot.STAND_POSE)[0],
                           atol=1e-6), name
    assert isinstance(loaded["turn_left"], MirroredPrimitive)
    first = PrimitiveLibrary.load(tmp_path, version=1)
    assert "coarse_models" not in first.sections
    with pytest.raises(KeyError, match="unknown primitive"):
        loaded["jump"]


def test_library_errors_are_clear(tmp_path):
    with pytest.raises(LibraryError, match="holds no primitive library"):
        PrimitiveLibrary.load(tmp_path)
    PrimitiveLibrary({"stand": StandStill()}).save(tmp_path)
    with pytest.raises(LibraryError, match="no library version 7"):
        PrimitiveLibrary.load(tmp_path, version=7)
    path = tmp_path / "versions" / "0001" / "library.json"
    data = json.loads(path.read_text())
    data["primitives"]["stand"]["kind"] = "teleport"
    path.write_text(json.dumps(data))
    with pytest.raises(LibraryError, match="unknown kind"):
        PrimitiveLibrary.load(tmp_path)
    path.write_text("{not json")
    with pytest.raises(LibraryError, match="not valid JSON"):
        PrimitiveLibrary.load(tmp_path)
