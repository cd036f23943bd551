"""The SAC policies' means: the sinusoid and the gait symmetries it can be held to."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from daisyd import robot
from daisyd.learning.evaluate import evaluate_primitive
from daisyd.learning.policies import (
    SYMMETRIES,
    SinusoidMean,
    actor_primitive,
    distinct_images,
    make_actor,
    phase_features,
    reflect_actor,
    symmetrize_sinusoid,
)
from daisyd.learning.train import TrainingConfig, exploration_noise

T = np.linspace(0.0, 1.0, 20, endpoint=False)


@pytest.mark.parametrize("symmetry", sorted(SYMMETRIES))
def test_symmetric_mean_is_a_symmetric_sinusoid_and_stays_one_when_trained(symmetry: str) -> None:
    torch.manual_seed(0)
    actor = make_actor("sinusoid", np.random.default_rng(3), -2.0, symmetry)
    perm, sign = SYMMETRIES[symmetry]
    obs = torch.as_tensor(phase_features(T))
    opt = torch.optim.Adam(actor.parameters(), lr=0.05)
    target = torch.randn(len(T), 18)  # anything: a few steps towards it must keep the symmetry
    for step in range(4):
        prim = actor_primitive(actor)
        q, _ = prim.evaluate(T, np.zeros(18))
        with torch.no_grad():
            assert np.allclose(actor.mean_net(obs).numpy(), q, atol=1e-5)
        q_half, _ = prim.evaluate(T + 0.5, np.zeros(18))
        assert np.allclose(q_half, q[:, perm] * sign, atol=1e-9), step
        opt.zero_grad()
        ((actor.mean_net(obs) - target) ** 2).mean().backward()
        opt.step()


def test_symmetrize_keeps_a_symmetric_sinusoid() -> None:
    prim = SinusoidMean.random(np.random.default_rng(1), amplitude=0.3).primitive()
    once = symmetrize_sinusoid(prim, "mirror")
    twice = symmetrize_sinusoid(once, "mirror")
    assert np.allclose(once.evaluate(T, np.zeros(18))[0], twice.evaluate(T, np.zeros(18))[0])
    assert not np.allclose(once.evaluate(T, np.zeros(18))[0], prim.evaluate(T, np.zeros(18))[0])


def test_symmetries_do_in_the_simulator_what_they_are_for() -> None:
    """A random sinusoid turns and wanders; its mirror-symmetric part does not turn over a cycle and
    its half-turn-symmetric part stays on the spot (the simulated robot is symmetric both ways)."""
    prim = SinusoidMean.random(np.random.default_rng(2), amplitude=0.4).primitive()
    raw = evaluate_primitive(prim, 1.0, 4)
    mirror = evaluate_primitive(symmetrize_sinusoid(prim, "mirror"), 1.0, 4)
    half_turn = evaluate_primitive(symmetrize_sinusoid(prim, "half_turn"), 1.0, 4)
    assert abs(raw.heading_change_rad_per_cycle) > 0.1 and raw.displacement_m_per_cycle > 0.1
    assert abs(mirror.heading_change_rad_per_cycle) < 0.02 and mirror.lateral_drift_ratio < 0.1
    assert half_turn.displacement_m_per_cycle < 0.03 and abs(half_turn.heading_change_rad_per_cycle) > 0.1


def test_body_symmetries_are_involutions_that_commute() -> None:
    q = np.random.default_rng(0).normal(size=(5, 18))

    def apply(name: str, x: np.ndarray) -> np.ndarray:
        perm, sign = robot.BODY_SYMMETRIES[name]
        return x[:, perm] * sign

    for a in robot.BODY_SYMMETRIES:
        assert np.array_equal(apply(a, apply(a, q)), q), a
        for b in robot.BODY_SYMMETRIES:
            assert np.array_equal(apply(a, apply(b, q)), apply(b, apply(a, q))), (a, b)
    assert np.array_equal(apply("front_back", q), apply("mirror", apply("half_turn", q)))
    # Their signs on a motion's figures compose as the maps do, and every symmetry has them.
    assert set(robot.BODY_SYMMETRY_SIGNS) == set(robot.BODY_SYMMETRIES)
    walk, turn = (np.prod([robot.BODY_SYMMETRY_SIGNS[n][k] for n in ("mirror", "half_turn")]) for k in (0, 1))
    assert robot.BODY_SYMMETRY_SIGNS["front_back"] == (walk, turn)
    assert np.array_equal(q[:, robot.IDENTITY_MAP[0]] * robot.IDENTITY_MAP[1], q)
    assert np.array_equal(apply("mirror", q), robot.mirror_joints(q))
    lo, hi = robot.JOINT_LOWER[None], robot.JOINT_UPPER[None]
    for name in robot.BODY_SYMMETRIES:  # the joint range is its own image (the network's reflection relies on it)
        assert np.array_equal(np.sort(np.r_[apply(name, lo), apply(name, hi)], axis=0), np.r_[lo, hi]), name


def test_the_distinct_images_of_a_symmetric_gait() -> None:
    """A gait's own symmetry gives it back half a cycle on: a mirror-symmetric walk is counted as
    itself and its half turn (its front/back reflection is that again), a half-turn-symmetric turn as
    itself and its mirror; a gait held to no symmetry has four."""
    assert distinct_images("none") == ("identity", "mirror", "half_turn", "front_back")
    assert distinct_images("mirror") == ("identity", "half_turn")
    assert distinct_images("half_turn") == ("identity", "mirror")
    maps = {"identity": robot.IDENTITY_MAP, **robot.BODY_SYMMETRIES}
    for symmetry in SYMMETRIES:  # each image dropped plays a kept one's gait half a cycle on
        actor = make_actor("sinusoid", np.random.default_rng(1), -2.0, symmetry, amplitude=0.3)
        later = actor_primitive(actor).evaluate(T + 0.5, robot.STAND_POSE)[0]
        for name in set(robot.BODY_SYMMETRIES) - set(distinct_images(symmetry)):
            image = copy.deepcopy(actor)
            reflect_actor(image, name)
            got = actor_primitive(image).evaluate(T, robot.STAND_POSE)[0]
            twins = [k for k in distinct_images(symmetry)
                     if np.allclose(got, later[:, maps[k][0]] * maps[k][1], atol=1e-6)]
            assert len(twins) == 1, (symmetry, name)


@pytest.mark.parametrize("controller", ["sinusoid", "nn"])
@pytest.mark.parametrize("symmetry", ["none", *sorted(SYMMETRIES)])
def test_a_reflected_actor_plays_its_image(controller: str, symmetry: str) -> None:
    """Reflected in place, a policy plays ``S q_P`` of what it played, keeps its gait symmetry, and
    is itself again when reflected twice."""
    t = T + 0.0123  # off the cycle's ends, where the network's phase wraps
    for name, (perm, sign) in robot.BODY_SYMMETRIES.items():
        actor = make_actor(controller, np.random.default_rng(5), -2.0, symmetry, amplitude=0.3)
        with torch.no_grad():
            actor.log_std.copy_(torch.linspace(-3.0, -1.0, 18))
        before, std = actor_primitive(actor).evaluate(t, robot.STAND_POSE)[0], actor.log_std.detach().clone()
        reflect_actor(actor, name)
        after = actor_primitive(actor).evaluate(t, robot.STAND_POSE)[0]
        assert np.allclose(after, before[:, perm] * sign, atol=1e-5), name
        assert torch.equal(actor.log_std.detach(), std[torch.as_tensor(perm)])
        with torch.no_grad():  # the module trained is the primitive played
            assert np.allclose(actor.mean_net(torch.as_tensor(phase_features(t))).numpy(), after, atol=1e-5)
        reflect_actor(actor, name)
        assert np.allclose(actor_primitive(actor).evaluate(t, robot.STAND_POSE)[0], before, atol=1e-5)


def test_a_reflected_gait_shows_the_figures_its_image_predicts() -> None:
    """The simulated robot is its own image under the body's symmetries: a draw played through one
    walks and turns as :meth:`EvalResult.reflected` says (the turn's sense, the walk's direction)."""
    actor = make_actor("sinusoid", np.random.default_rng([9, 1]), -2.0, "half_turn", amplitude=0.3)
    seen = evaluate_primitive(actor_primitive(actor), 1.0, 2)
    assert seen.heading_change_rad_per_cycle > 0.15  # it turns left
    walker = make_actor("sinusoid", np.random.default_rng([0, 1]), -2.0, "mirror", amplitude=0.2)
    walked = evaluate_primitive(actor_primitive(walker), 1.0, 2)
    assert walked.speed_m_s < -0.08  # it walks backwards
    for draw, figures in ((actor, seen), (walker, walked)):
        for name in robot.BODY_SYMMETRIES:
            image = copy.deepcopy(draw)
            reflect_actor(image, name)
            got, want = evaluate_primitive(actor_primitive(image), 1.0, 2), figures.reflected(name)
            assert got.heading_change_rad_per_cycle == pytest.approx(want.heading_change_rad_per_cycle, abs=0.02)
            assert got.speed_m_s == pytest.approx(want.speed_m_s, abs=0.02), name


def test_training_config_symmetry_defaults_and_bad_values() -> None:
    assert TrainingConfig(primitive="forward").gait_symmetry == "mirror"
    assert TrainingConfig(primitive="turn").gait_symmetry == "half_turn"
    assert TrainingConfig(primitive="turn", controller="nn").gait_symmetry == "half_turn"
    assert TrainingConfig(primitive="forward", symmetry="none").gait_symmetry == "none"
    stored = TrainingConfig(primitive="forward").to_json()
    del stored["symmetry"]  # a run stored before symmetries existed
    assert TrainingConfig.from_json(stored).gait_symmetry == "none"
    with pytest.raises(ValueError, match="unknown symmetry"):
        TrainingConfig(symmetry="diagonal")
    assert TrainingConfig(controller="nn", symmetry="mirror").gait_symmetry == "mirror"


@pytest.mark.parametrize("symmetry", sorted(SYMMETRIES))
def test_a_symmetric_network_plays_as_it_was_trained_and_is_symmetric(symmetry: str) -> None:
    """The phase network held to a symmetry: the exported primitive (saved and loaded again) gives the
    policy's mean, and its second half-cycle is its first on the legs opposite."""
    from daisyd.library import PrimitiveLibrary
    from daisyd.primitives import NeuralPrimitive

    actor = make_actor("nn", np.random.default_rng(4), -2.0, symmetry)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    # Off the cycle's ends: the network's phase is in [0, 1), and 0 and 1 are not the same input.
    T = np.linspace(0.0, 1.0, 40, endpoint=False) + 0.0123
    target = torch.randn(len(T), 18) * 0.3
    for _ in range(5):
        mean, _ = actor.distribution(torch.from_numpy(phase_features(T)))
        loss = ((mean - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    prim = actor_primitive(actor)
    assert isinstance(prim, NeuralPrimitive) and prim.symmetry == symmetry
    loaded = PrimitiveLibrary.from_json(PrimitiveLibrary({"p": prim}).to_json()).primitives["p"]
    with torch.no_grad():
        mean = actor.distribution(torch.from_numpy(phase_features(T)))[0].double().numpy()
    q, dq = loaded.evaluate(T, robot.STAND_POSE)
    assert np.allclose(q, mean, atol=1e-5)
    perm, sign = SYMMETRIES[symmetry]
    q_half, _ = loaded.evaluate((T + 0.5) % 1.0, robot.STAND_POSE)
    assert np.allclose(q_half, q[:, perm] * sign, atol=1e-5)
    # The phase derivative is that of the symmetric angles.
    eps = 1e-3
    q_next, _ = loaded.evaluate(T + eps, robot.STAND_POSE)
    assert np.allclose((q_next - q) / eps, dq, atol=5e-2)


def test_symmetric_exploration_noise_follows_the_gait_symmetry() -> None:
    config = TrainingConfig(primitive="turn")
    assert config.symmetric_noise and TrainingConfig(primitive="forward").symmetric_noise
    assert not TrainingConfig(primitive="forward", symmetry="none").symmetric_noise
    std = np.linspace(0.05, 0.2, 18)
    noise = exploration_noise(np.random.default_rng(0), config, std)
    perm, sign = SYMMETRIES["half_turn"]
    half = config.samples_per_cycle // 2
    assert noise.shape == (config.samples_per_cycle, 18)
    assert np.allclose(noise[half:] / std, (noise[:half] / std)[:, perm] * sign)
    # Each sample is still a draw from the policy's Gaussian: spread std per joint.
    draws = np.concatenate([exploration_noise(np.random.default_rng(s), config, std) for s in range(200)])
    assert np.allclose(draws.std(axis=0), std, rtol=0.1)
    free = exploration_noise(np.random.default_rng(0), TrainingConfig(primitive="turn", symmetric_noise=False), std)
    assert not np.allclose(free[half:] / std, (free[:half] / std)[:, perm] * sign)
    with pytest.raises(ValueError, match="even number"):
        TrainingConfig(primitive="turn", samples_per_cycle=101)


def test_a_network_starts_as_the_sinusoid_drawn_from_the_same_generator() -> None:
    """Both controllers share one prior over initial gaits: the network's draw is fitted to the
    sinusoid that the same generator state draws, amplitude included (not a near-constant output)."""
    from daisyd.learning.policies import PhaseMLPMean

    for amplitude in (0.02, 0.3):
        net = PhaseMLPMean.random(np.random.default_rng(7), amplitude)
        sinusoid = SinusoidMean.random(np.random.default_rng(7), amplitude)
        obs = torch.as_tensor(phase_features(np.linspace(0.01, 0.99, 50)))
        with torch.no_grad():
            q_net, q_sin = net(obs).numpy(), sinusoid(obs).numpy()
        assert np.abs(q_net - q_sin).max() < 0.06
        swing = (q_sin.max(axis=0) - q_sin.min(axis=0)) / 2
        assert swing.mean() > amplitude / 4  # the draw moves: what is fitted is a real gait
        assert np.allclose((q_net.max(axis=0) - q_net.min(axis=0)) / 2, swing, atol=0.06)


@pytest.mark.parametrize("controller", ["sinusoid", "nn"])
@pytest.mark.parametrize("symmetry", sorted(SYMMETRIES))
def test_a_symmetric_mean_computes_its_definition(controller: str, symmetry: str) -> None:
    """The symmetric mean (the sinusoid's one product per batch, the network's one pass over both
    half-cycles) is ``(f(t) + S f_P(t + 1/2)) / 2``, and so are its gradients."""
    actor = make_actor(controller, np.random.default_rng(4), -1.0, symmetry, 0.3)
    mean, inner = actor.mean_net, actor.mean_net.inner
    perm, sign = SYMMETRIES[symmetry]
    obs = torch.as_tensor(phase_features(T))
    fast = mean(obs)
    plain = 0.5 * (inner(obs) + inner(-obs)[:, perm] * torch.as_tensor(sign, dtype=torch.float32))
    assert torch.allclose(fast, plain, atol=1e-6)
    w = torch.randn_like(fast)
    grads = [torch.autograd.grad((y * w).sum(), list(inner.parameters())) for y in (fast, plain)]
    for a, b in zip(*grads, strict=True):
        assert torch.allclose(a, b, atol=1e-5)
