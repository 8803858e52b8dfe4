"""Tests of the latent HJ safety critic, its DDPG training in imagination and the least-restrictive filter.

The analytic tests use the double integrator toward a wall (:class:`DoubleIntegratorWall`) with the
true state as the "latent": ``step_fn`` is the true dynamics and ``margin_fn`` the true signed distance,
so the learned critic can be compared with the exact discrete-time viability kernel. They use a small
discount (``gamma = 0.99``; the paper uses 0.9999) and tiny networks so that training takes seconds.
"""

from __future__ import annotations

import logging
import math

import pytest
import torch
from safetensors.torch import load_file, save_file

from lerobot_safety.checkpoints import CheckpointMismatchError, write_weights_manifest
from lerobot_safety.hj import (
    DoubleIntegratorWall,
    FilterDecision,
    HJConfig,
    HJNetworks,
    HJSafetyFilter,
    HJTrainer,
    LatentDynamics,
    Reason,
    ReplayBuffer,
    Transitions,
    hj_actor_loss,
    hj_critic_loss,
    hj_ddpg_loss,
    hj_target,
    least_restrictive_filter,
    load_hj_networks,
    margin_reward,
)

SYSTEM = DoubleIntegratorWall(dt=0.1, u_max=1.0, wall=1.0)
TRAIN_BOX = ((-2.0, 1.5), (-2.0, 2.0))  # (x range, v range) of the imagination start states
GRID_BOX = ((-1.0, 1.5), (-1.5, 1.5))  # evaluation grid, inside the training box
BAND = 0.1  # |x_max - wall| < BAND is the thin boundary band excluded from the sign check
EPS = 0.2


@pytest.fixture(scope="module", autouse=True)
def _single_thread():
    """Tiny networks run much faster single-threaded on a shared 2-core machine (restored afterwards)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def cpu_config(**overrides) -> HJConfig:
    """CPU-small profile for the analytic system (the paper profile is ``HJConfig()``)."""
    base = dict(
        margin_lambda=1.0,  # the analytic margin is O(1) already (learned margins: paper's 0.1)
        gamma=0.99,
        critic_hidden_dims=(64, 64),
        actor_hidden_dims=(64, 64),
        critic_lr=1e-3,
        actor_lr=3e-3,
        weight_decay=0.0,
        replay_capacity=20_000,
        batch_size=256,
        horizon=16,
        num_rollouts=128,
        updates_per_iteration=10,
        iterations=100,
        exploration_std=0.3,
        random_action_prob=0.2,
        tau=0.05,
        eval_every=50,
        seed=0,
    )
    base.update(overrides)
    return HJConfig(**base)


def start_states(n: int = 20_000, seed: int = 0) -> torch.Tensor:
    return SYSTEM.uniform_states(n, *TRAIN_BOX, generator=torch.Generator().manual_seed(seed))


def grid(n: int = 51) -> torch.Tensor:
    (x0, x1), (v0, v1) = GRID_BOX
    x, v = torch.meshgrid(torch.linspace(x0, x1, n), torch.linspace(v0, v1, n), indexing="ij")
    return torch.stack([x.reshape(-1), v.reshape(-1)], dim=-1)


def sign_agreement(nets: HJNetworks) -> float:
    """Fraction of grid points off the boundary band where ``sign V(z) = sign Q(z, pi(z))`` is right."""
    z = grid()
    off_band = (SYSTEM.braking_max_position(z) - SYSTEM.wall).abs() >= BAND
    learned_safe = nets.q_fallback(z) > 0
    return float((learned_safe == SYSTEM.viable(z))[off_band].float().mean())


@pytest.fixture(scope="module")
def trained() -> HJTrainer:
    trainer = HJTrainer(SYSTEM.dynamics(), start_states(), cpu_config())
    trainer.train(validation_fn=sign_agreement, progress=False)
    return trainer


# ------------------------------------------------------------------------------- analytic system
def test_closed_form_kernel_matches_brute_force_braking():
    z = grid(41)
    x_max = z[:, 0].clone()
    state = z.clone()
    brake = torch.full((z.shape[0], 1), -SYSTEM.u_max)
    for _ in range(100):  # v <= 1.5 stops within 15 steps
        state = SYSTEM.step(state, brake)
        x_max = torch.maximum(x_max, state[:, 0])
    torch.testing.assert_close(SYSTEM.braking_max_position(z), x_max, atol=1e-5, rtol=0)
    not_a_tie = (x_max - SYSTEM.wall).abs() > 1e-5  # float round-off decides exact ties only
    assert torch.equal(SYSTEM.viable(z)[not_a_tie], (x_max <= SYSTEM.wall)[not_a_tie])
    # the kernel is a strict subset of the safe half-space x <= wall
    assert SYSTEM.viable(z).float().mean() < (z[:, 0] <= SYSTEM.wall).float().mean()


# ------------------------------------------------------------------------- learned critic vs truth
def test_critic_sign_matches_viability_kernel(trained: HJTrainer):
    nets = trained.networks
    with torch.no_grad():
        assert sign_agreement(nets) >= 0.95
        # state-action values: Q(z, a) > 0 iff z is safe and f(z, a) is viable (the margin is taken at z)
        z = grid()
        for u in (-1.0, 1.0):
            a = torch.full((z.shape[0], 1), u)
            z_next = SYSTEM.step(z, a)
            truth = (SYSTEM.margin(z) >= 0) & SYSTEM.viable(z_next)
            off_band = ((SYSTEM.braking_max_position(z_next) - SYSTEM.wall).abs() >= BAND) & (
                (SYSTEM.margin(z)).abs() >= BAND
            )
            agree = ((nets.critic(z, a) > 0) == truth)[off_band].float().mean()
            assert agree >= 0.9, f"Q(z, {u}) sign agreement {agree:.3f}"
    history = trained.history
    assert len(history["critic_loss"]) == trained.config.iterations
    assert all(math.isfinite(v) for v in history["critic_loss"])
    assert history["critic_loss"][-1] < history["critic_loss"][0]
    assert 0.0 < history["frac_q_neg"][-1] < 1.0
    assert trained.best_score is not None and trained.best_score >= 0.95


@pytest.mark.parametrize("nominal_u", [1.0, 0.0], ids=["accelerate", "coast"])
def test_filter_keeps_closed_loop_safe_where_nominal_fails(trained: HJTrainer, nominal_u: float):
    gen = torch.Generator().manual_seed(123)
    candidates = SYSTEM.uniform_states(4000, (-1.0, 0.5), (0.1, 1.0), generator=gen)
    starts = candidates[SYSTEM.braking_max_position(candidates) <= 0.8][:50]  # safely viable starts
    assert starts.shape[0] == 50
    shield = trained.make_filter(eps=EPS)

    def rollout(filtered: bool, steps: int = 150) -> tuple[int, float]:
        z = starts.clone()
        violated = torch.zeros(z.shape[0], dtype=torch.bool)
        interventions = 0
        for _ in range(steps):
            nominal = torch.full((z.shape[0], 1), nominal_u)
            if filtered:
                decision = shield.decide(z, nominal)
                interventions += int(decision.intervened.sum())
                assert set(decision.reason) <= {Reason.ACCEPTED, Reason.Q_BELOW_EPS}
                action = decision.action
            else:
                action = nominal
            z = SYSTEM.step(z, action)
            violated |= SYSTEM.margin(z) < 0
        return int(violated.sum()), interventions / (steps * z.shape[0])

    nominal_violations, _ = rollout(filtered=False)
    filtered_violations, intervention_rate = rollout(filtered=True)
    assert nominal_violations > 0
    assert filtered_violations == 0
    assert 0.0 < intervention_rate < 0.9  # least restrictive: the nominal still runs much of the time


# ------------------------------------------------------------------------------- Bellman backup
def test_hj_target_by_hand():
    r = torch.tensor([0.5, 0.5, -0.2, 0.3])
    v_next = torch.tensor([0.8, 0.1, 0.9, -0.4])
    gamma = 0.9
    # y = 0.1 r + 0.9 min(r, V')
    expected = torch.tensor([0.05 + 0.45, 0.05 + 0.09, -0.02 - 0.18, 0.03 - 0.36])
    torch.testing.assert_close(hj_target(r, v_next, gamma), expected)
    # termination at the horizon replaces V' by r(z') only where done
    done = torch.tensor([False, True, False, True])
    r_next = torch.tensor([0.0, 0.2, 0.0, 0.25])
    expected_done = torch.tensor([0.5, 0.05 + 0.9 * 0.2, -0.2, 0.03 + 0.9 * 0.25])
    torch.testing.assert_close(hj_target(r, v_next, gamma, done=done, r_next=r_next), expected_done)
    # the fixed point of a state that never changes is its own margin
    torch.testing.assert_close(hj_target(r, r, gamma), r)


def test_critic_loss_horizon_treatment():
    """Truncation (default) bootstraps the last transition from the target critic; termination uses r(z')."""
    trainer = HJTrainer(SYSTEM.dynamics(), start_states(500), cpu_config(batch_size=64, horizon=2))
    trainer.collect()
    nets, gamma = trainer.networks, trainer.config.gamma
    batch = trainer.buffer.sample(64, trainer.generator)
    batch = batch._replace(done=torch.ones_like(batch.done))
    with torch.no_grad():
        v_next = nets.critic_target(batch.z_next, nets.actor_target(batch.z_next))
    _, truncated = hj_critic_loss(nets, batch, gamma, bootstrap_at_horizon=True)
    _, terminated = hj_critic_loss(nets, batch, gamma, bootstrap_at_horizon=False)
    torch.testing.assert_close(truncated["mean_target"], hj_target(batch.r, v_next, gamma).mean())
    expected = ((1 - gamma) * batch.r + gamma * torch.minimum(batch.r, batch.r_next)).mean()
    torch.testing.assert_close(terminated["mean_target"], expected)


def test_imagination_batch_layout_and_margin_at_z():
    cfg = cpu_config(num_rollouts=7, horizon=4, replay_capacity=256, batch_size=8)
    trainer = HJTrainer(SYSTEM.dynamics(), start_states(100), cfg)
    batch, dropped = trainer.imagine(trainer.sample_start(7))
    assert dropped == 0 and batch.num_transitions == 28
    assert batch.z.shape == (28, 2) and batch.a.shape == (28, 1) and batch.r.shape == (28,)
    lam = cfg.margin_lambda
    torch.testing.assert_close(batch.r, margin_reward(SYSTEM.margin(batch.z), lam))
    torch.testing.assert_close(batch.r_next, margin_reward(SYSTEM.margin(batch.z_next), lam))
    torch.testing.assert_close(batch.z_next, SYSTEM.step(batch.z, batch.a))
    # time-major: transition t+1 of each rollout starts where transition t ended
    torch.testing.assert_close(batch.z[7:], batch.z_next[:-7])
    assert batch.done.tolist() == [False] * 21 + [True] * 7
    assert (batch.a >= -1).all() and (batch.a <= 1).all()


def test_imagination_drops_nonfinite_transitions():
    def step(z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        z_next = SYSTEM.step(z, a)
        z_next[0] = float("nan")  # rollout 0 blows up at every step
        return z_next

    dyn = LatentDynamics(step, SYSTEM.margin, latent_dim=2, action_dim=1)
    trainer = HJTrainer(dyn, start_states(100), cpu_config(num_rollouts=5, horizon=3, batch_size=8))
    stats = trainer.collect()
    assert stats["dropped_nonfinite"] == 3 and len(trainer.buffer) == 12
    assert torch.isfinite(trainer.buffer.sample(64).z_next).all()


def _walk_to_the_end(continuation: bool, stop: bool = True) -> HJTrainer:
    """A 1-D latent that moves by the action (bounds [0.99, 1.01], so every step adds about 1) from 0, with a
    margin of 5 - z and an episode that ends once z passes 1.5, i.e. with the second step."""
    def cont(z: torch.Tensor) -> torch.Tensor:
        return (z[:, 0] < 1.5).float()

    dyn = LatentDynamics(lambda z, a: z + a, lambda z: 5.0 - z[:, 0], latent_dim=1, action_dim=1,
                         action_low=torch.tensor([0.99]), action_high=torch.tensor([1.01]),
                         continue_fn=cont if continuation else None)
    cfg = cpu_config(num_rollouts=3, horizon=5, batch_size=4, exploration_std=0.0, random_action_prob=0.0,
                     stop_at_episode_end=stop)
    return HJTrainer(dyn, torch.zeros(10, 1), cfg)


def test_imagination_stops_where_the_episode_ends():
    """The step that ends the episode is kept as terminal; the rollout's later steps, past the end, are not."""
    trainer = _walk_to_the_end(continuation=True)
    batch, dropped = trainer.imagine(trainer.sample_start(3))
    assert dropped == 0 and batch.num_transitions == 6  # 2 steps of each of the 3 rollouts
    assert batch.terminal.tolist() == [False] * 3 + [True] * 3
    torch.testing.assert_close(batch.z[:3, 0], torch.zeros(3))
    assert ((batch.z_next[3:, 0] > 1.9) & (batch.z_next[3:, 0] < 2.1)).all()
    assert trainer.collect()["imagined_episode_ends"] == 3.0
    # without a continuation head (or with stop_at_episode_end off) all 5 steps stay, none terminal
    for trainer in (_walk_to_the_end(continuation=False), _walk_to_the_end(continuation=True, stop=False)):
        batch, _ = trainer.imagine(trainer.sample_start(3))
        assert batch.num_transitions == 15 and not batch.terminal.any()


def test_terminal_transition_backs_up_its_own_margin():
    """y = r(z) on a terminal transition (absorbing: (1 - gamma) r + gamma min(r, r)); the others bootstrap."""
    trainer = HJTrainer(SYSTEM.dynamics(), start_states(500), cpu_config(batch_size=64, horizon=2))
    trainer.collect()
    nets, gamma = trainer.networks, trainer.config.gamma
    batch = trainer.buffer.sample(64, trainer.generator)
    terminal = torch.arange(64) % 2 == 0
    with torch.no_grad():
        v_next = nets.critic_target(batch.z_next, nets.actor_target(batch.z_next))
    _, metrics = hj_critic_loss(nets, batch._replace(terminal=terminal), gamma)
    expected = torch.where(terminal, batch.r, (1 - gamma) * batch.r + gamma * torch.minimum(batch.r, v_next))
    torch.testing.assert_close(metrics["mean_target"], expected.mean())
    # the replay buffer keeps the flags (and stores False for batches that have none)
    buffer = ReplayBuffer(8, latent_dim=2, action_dim=1)
    buffer.add(batch.index(torch.arange(4))._replace(terminal=terminal[:4]))
    buffer.add(batch.index(torch.arange(4))._replace(terminal=None))
    assert buffer._data.terminal.tolist() == [True, False, True, False, False, False, False, False]


def test_replay_buffer_ring_overwrites_oldest():
    buf = ReplayBuffer(capacity=5, latent_dim=1, action_dim=1)

    def batch(values: list[float]) -> Transitions:
        t = torch.tensor(values)
        done = torch.zeros(len(values), dtype=torch.bool)
        return Transitions(t[:, None], t[:, None], t[:, None], t, t, done)

    buf.add(batch([0, 1, 2]))
    buf.add(batch([3, 4, 5, 6]))
    assert len(buf) == 5
    assert sorted(buf._data.r.tolist()) == [2, 3, 4, 5, 6]
    buf.add(batch([float(i) for i in range(10, 22)]))  # larger than the capacity: newest 5 kept
    assert sorted(buf._data.r.tolist()) == [17, 18, 19, 20, 21]
    sample = buf.sample(100, torch.Generator().manual_seed(0))
    assert set(sample.r.tolist()) <= {17.0, 18.0, 19.0, 20.0, 21.0}
    with pytest.raises(RuntimeError, match="empty"):
        ReplayBuffer(3, 1, 1).sample(2)


# ------------------------------------------------------------------------- gradient separation
def _clone_params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _unchanged(module: torch.nn.Module, before: list[torch.Tensor]) -> bool:
    return all(torch.equal(p, q) for p, q in zip(module.parameters(), before, strict=True))


def test_critic_and_actor_updates_are_separated():
    trainer = HJTrainer(SYSTEM.dynamics(), start_states(500), cpu_config(batch_size=64))
    trainer.collect()
    nets = trainer.networks
    batch = trainer.buffer.sample(64, trainer.generator)

    actor, critic = _clone_params(nets.actor), _clone_params(nets.critic)
    targets = _clone_params(nets.critic_target) + _clone_params(nets.actor_target)
    trainer.critic_update(batch)
    assert not _unchanged(nets.critic, critic)
    assert _unchanged(nets.actor, actor)
    assert all(p.grad is None for p in nets.actor.parameters())

    critic = _clone_params(nets.critic)
    nets.critic.zero_grad(set_to_none=True)  # drop the critic step's gradients
    trainer.actor_update(batch.z)
    assert not _unchanged(nets.actor, actor)
    assert _unchanged(nets.critic, critic)
    assert all(p.grad is None for p in nets.critic.parameters())  # frozen during the actor loss
    assert all(p.requires_grad for p in nets.critic.parameters())  # and unfrozen again afterwards

    # target networks move only through the Polyak update
    now = list(nets.critic_target.parameters()) + list(nets.actor_target.parameters())
    assert all(torch.equal(p, q) for p, q in zip(now, targets, strict=True))
    nets.update_targets(trainer.config.tau)
    now = list(nets.critic_target.parameters()) + list(nets.actor_target.parameters())
    assert not all(torch.equal(p, q) for p, q in zip(now, targets, strict=True))


# ------------------------------------------------------------------------------------ fail closed
@pytest.fixture(scope="module")
def shield() -> HJSafetyFilter:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        nets = HJNetworks(2, 1, (16, 16), (16, 16))
    return HJSafetyFilter(nets, eps=0.0, safe_default=torch.tensor([-0.5]))


def test_least_restrictive_rule_is_strict_and_elementwise():
    nominal = torch.tensor([[1.0], [1.0], [1.0], [float("nan")]])
    fallback = torch.tensor([[-1.0], [-1.0], [-1.0], [-1.0]])
    q = torch.tensor([0.31, 0.3, float("nan"), 0.9])
    d = least_restrictive_filter(q, nominal, fallback, eps=0.3)
    assert d.action.squeeze(-1).tolist() == [1.0, -1.0, -1.0, -1.0]
    assert d.intervened.tolist() == [False, True, True, True]
    assert d.reason == [Reason.ACCEPTED, Reason.Q_BELOW_EPS, Reason.Q_NOT_FINITE, Reason.NOMINAL_NOT_FINITE]
    assert d.fail_closed == [False, False, True, True]
    inf = least_restrictive_filter(torch.tensor([float("inf")]), torch.ones(1, 1), -torch.ones(1, 1), 0.3)
    assert inf.reason == [Reason.Q_NOT_FINITE] and inf.action.item() == -1.0
    bad = least_restrictive_filter(torch.ones(4), torch.ones(4, 2), fallback, eps=0.3)
    assert bad.reason == [Reason.NOMINAL_BAD_SHAPE] * 4 and torch.equal(bad.action, fallback)


def test_decide_accepts_and_unbatched(shield: HJSafetyFilter):
    z = torch.tensor([0.1, 0.2])
    q = float(shield.q_value(z[None], torch.tensor([[0.3]])))
    d = shield.decide(z, torch.tensor([0.3]), eps=q - 1.0)
    assert isinstance(d, FilterDecision) and d.reason == [Reason.ACCEPTED]
    assert d.action.item() == pytest.approx(0.3) and d.q_value.item() == pytest.approx(q)
    d = shield.decide(z, torch.tensor([0.3]), eps=q + 1.0)
    assert d.reason == [Reason.Q_BELOW_EPS] and d.intervened.tolist() == [True]
    torch.testing.assert_close(d.action, shield.fallback(z[None]))
    assert shield.fallback(z).shape == (1,)


def test_fail_closed_nan_latent_gives_safe_default(shield: HJSafetyFilter, caplog):
    z = torch.tensor([[0.1, 0.2], [float("nan"), 0.0], [0.3, float("inf")]])
    with caplog.at_level(logging.WARNING, logger="lerobot_safety.hj.filter"):
        d = shield.decide(z, torch.zeros(3, 1), eps=-10.0)  # would accept anything computable
    assert d.reason == [Reason.ACCEPTED, Reason.LATENT_NOT_FINITE, Reason.LATENT_NOT_FINITE]
    assert d.action.squeeze(-1).tolist() == [0.0, -0.5, -0.5]
    assert d.used_safe_default.tolist() == [False, True, True]
    assert d.intervened.tolist() == [False, True, True]
    assert "latent_not_finite" in caplog.text
    info = d.info()
    assert info["hj_reason"] == ["accepted", "latent_not_finite", "latent_not_finite"]
    assert info["hj_intervened"] == [False, True, True] and math.isnan(info["hj_q_value"][1])
    assert shield.fallback(z[1]).tolist() == [-0.5]


def test_fail_closed_bad_nominal_gives_fallback(shield: HJSafetyFilter):
    z = torch.tensor([[0.1, 0.2], [0.4, -0.1]])
    fallback = shield.fallback(z)
    d = shield.decide(z, torch.tensor([[float("nan")], [0.2]]), eps=-10.0)
    assert d.reason == [Reason.NOMINAL_NOT_FINITE, Reason.ACCEPTED]
    torch.testing.assert_close(d.action[0], fallback[0])
    assert d.action[1].item() == pytest.approx(0.2)
    for wrong in (torch.zeros(2, 3), torch.zeros(3, 1), torch.zeros(2), [[0.0], [0.0]], None):
        d = shield.decide(z, wrong, eps=-10.0)
        assert d.reason == [Reason.NOMINAL_BAD_SHAPE] * 2, wrong
        torch.testing.assert_close(d.action, fallback)
    d = shield.decide(z, torch.tensor([[1.5], [-0.2]]), eps=-10.0)  # outside the [-1, 1] box
    assert d.reason == [Reason.NOMINAL_OUT_OF_BOUNDS, Reason.ACCEPTED]
    torch.testing.assert_close(d.action[0], fallback[0])


def test_fail_closed_critic_or_actor_exception(shield: HJSafetyFilter, monkeypatch, caplog):
    z = torch.tensor([[0.1, 0.2], [0.4, -0.1]])
    fallback = shield.fallback(z)

    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(shield.networks.critic, "forward", boom)
    with caplog.at_level(logging.WARNING, logger="lerobot_safety.hj.filter"):
        d = shield.decide(z, torch.zeros(2, 1), eps=-10.0)
    assert d.reason == [Reason.CRITIC_ERROR] * 2 and "boom" in (d.error or "")
    torch.testing.assert_close(d.action, fallback)
    assert torch.isnan(d.q_value).all() and "critic_error" in caplog.text

    monkeypatch.setattr(shield.networks.actor, "forward", boom)  # now even the fallback fails
    d = shield.decide(z, torch.zeros(2, 1), eps=-10.0)
    assert d.reason == [Reason.FALLBACK_ERROR] * 2 and d.used_safe_default.all()
    assert d.action.squeeze(-1).tolist() == [-0.5, -0.5]
    assert shield.fallback(z).squeeze(-1).tolist() == [-0.5, -0.5]
    monkeypatch.undo()
    assert shield.decide(z, torch.zeros(2, 1), eps=-10.0).reason == [Reason.ACCEPTED] * 2

    # an unexpected exception elsewhere in the filter still yields the fallback
    monkeypatch.setattr(shield, "_decide", boom)
    d = shield.decide(z, torch.zeros(2, 1), eps=10.0)
    monkeypatch.undo()
    assert d.reason == [Reason.FILTER_ERROR] * 2 and "boom" in (d.error or "")
    torch.testing.assert_close(d.action, fallback)
    assert shield.decide(z, torch.zeros(2, 1), eps=float("nan")).reason == [Reason.Q_BELOW_EPS] * 2


def test_fail_closed_unusable_latent(shield: HJSafetyFilter):
    for z in (torch.zeros(3), torch.zeros(2, 2, 2), "not a latent"):
        d = shield.decide(z, torch.zeros(1, 1))
        assert d.reason == [Reason.LATENT_BAD_SHAPE] and d.action.tolist() == [[-0.5]]
        assert d.used_safe_default.tolist() == [True]


def test_safe_default_defaults_to_zero_and_is_validated():
    low, high = torch.tensor([0.5, -1.0]), torch.tensor([1.0, 1.0])
    nets = HJNetworks(2, 2, (8,), (8,), action_low=low, action_high=high)
    assert HJSafetyFilter(nets).safe_default.tolist() == [0.5, 0.0]  # zeros clamped into the box
    with pytest.raises(ValueError, match="safe_default"):
        HJSafetyFilter(nets, safe_default=torch.tensor([float("nan"), 0.0]))


# ------------------------------------------------------------------------------ checkpoints
def test_save_load_roundtrip_and_strict_keys(trained: HJTrainer, tmp_path):
    path = tmp_path / "hj.safetensors"
    trained.save(path)
    z = grid(11)
    a = torch.linspace(-1, 1, z.shape[0])[:, None]
    with torch.no_grad():
        expected_q = trained.networks.critic(z, a)
        expected_pi = trained.networks.actor(z)

    nets, config = load_hj_networks(path)
    assert config == trained.config
    with torch.no_grad():
        assert torch.equal(nets.critic(z, a), expected_q) and torch.equal(nets.actor(z), expected_pi)
    fresh = HJTrainer(SYSTEM.dynamics(), start_states(10), cpu_config(seed=5))
    fresh.load(path)
    with torch.no_grad():
        assert torch.equal(fresh.networks.critic(z, a), expected_q)
    shield = HJSafetyFilter.from_file(path, eps=EPS)
    assert torch.equal(shield.decide(z, a).q_value, expected_q)

    state = load_file(str(path))
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    del state["critic.net.0.weight"]
    broken = tmp_path / "broken.safetensors"
    save_file(state, str(broken), metadata=metadata)
    with pytest.raises(CheckpointMismatchError, match="does not list broken.safetensors"):
        load_hj_networks(broken)  # a manifest beside it that does not know the file
    write_weights_manifest(tmp_path, [broken.name])  # checksummed as it is now: the key check still refuses it
    with pytest.raises(CheckpointMismatchError, match=r"missing: \['critic.net.0.weight'\]"):
        load_hj_networks(broken)
    with pytest.raises(CheckpointMismatchError, match=r"missing: \['critic.net.0.weight'\]"):
        fresh.load(broken)
    with pytest.raises(FileNotFoundError):
        load_hj_networks(tmp_path / "nope.safetensors")


def test_best_checkpoint_is_kept_and_restored():
    cfg = cpu_config(iterations=6, eval_every=2, updates_per_iteration=2, batch_size=64, num_rollouts=16)
    trainer = HJTrainer(SYSTEM.dynamics(), start_states(500), cfg)
    scores = iter([0.1, 0.9, 0.5])
    snapshots: list[dict[str, torch.Tensor]] = []

    def score(nets: HJNetworks) -> float:
        snapshots.append({k: v.clone() for k, v in nets.state_dict().items()})
        return next(scores)

    history = trainer.train(validation_fn=score, progress=False, restore_best=True)
    assert history["val_iteration"] == [2.0, 4.0, 6.0] and history["val_score"] == [0.1, 0.9, 0.5]
    assert trainer.best_iteration == 4 and trainer.best_score == 0.9
    current = trainer.networks.state_dict()
    assert all(torch.equal(current[k], snapshots[1][k]) for k in current)


# ------------------------------------------------------------------------------ determinism
def _short_run(seed: int, stochastic: bool) -> torch.Tensor:
    def step(z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:  # a stochastic "prior" using the global RNG
        return SYSTEM.step(z, a) + (0.01 * torch.randn_like(z) if stochastic else 0.0)

    dyn = LatentDynamics(step, SYSTEM.margin, latent_dim=2, action_dim=1)
    cfg = cpu_config(seed=seed, iterations=3, updates_per_iteration=3, batch_size=64, num_rollouts=32)
    trainer = HJTrainer(dyn, start_states(500), cfg)
    trainer.train(progress=False)
    with torch.no_grad():
        z = grid(9)
        return trainer.networks.critic(z, trainer.networks.actor(z))


def test_same_seed_same_critic():
    torch.manual_seed(1234)  # the global RNG state must not matter
    first = _short_run(seed=3, stochastic=True)
    torch.manual_seed(99)
    assert torch.equal(first, _short_run(seed=3, stochastic=True))
    assert not torch.equal(first, _short_run(seed=4, stochastic=True))


# ------------------------------------------------------------------------------ validation
def test_invalid_configs_and_dynamics_raise():
    for bad in (dict(gamma=1.0), dict(gamma=0.0), dict(tau=0.0), dict(batch_size=0), dict(replay_capacity=8)):
        with pytest.raises(ValueError, match="invalid HJConfig"):
            HJConfig(**bad)
    with pytest.raises(ValueError, match="high > low"):
        LatentDynamics(SYSTEM.step, SYSTEM.margin, 2, 1, torch.tensor([1.0]), torch.tensor([-1.0]))
    with pytest.raises(ValueError, match="start_states"):
        HJTrainer(SYSTEM.dynamics(), torch.zeros(4, 3), cpu_config())
    wide = HJNetworks(2, 1, (8,), (8,), action_low=torch.tensor([-2.0]), action_high=torch.tensor([2.0]))
    with pytest.raises(ValueError, match="action bounds differ"):
        HJTrainer(SYSTEM.dynamics(), start_states(10), cpu_config(), networks=wide)
    bad_margin = LatentDynamics(SYSTEM.step, lambda z: z, 2, 1)
    trainer = HJTrainer(bad_margin, start_states(10), cpu_config(num_rollouts=4, batch_size=8))
    with pytest.raises(ValueError, match="margin_fn must return shape"):
        trainer.collect()
    assert HJConfig.from_dict(cpu_config().to_dict()) == cpu_config()


def test_joint_loss_gives_the_separate_gradients():
    """One backward of critic_loss + actor_loss (single-optimiser loops, e.g. lerobot-train) separates too."""
    trainer = HJTrainer(SYSTEM.dynamics(), start_states(500), cpu_config(batch_size=64))
    trainer.collect()
    nets, cfg = trainer.networks, trainer.config
    batch = trainer.buffer.sample(64, trainer.generator)

    nets.zero_grad(set_to_none=True)
    hj_critic_loss(nets, batch, cfg.gamma)[0].backward()
    critic_grads = [p.grad.clone() for p in nets.critic.parameters()]
    assert all(p.grad is None for p in nets.actor.parameters())
    nets.zero_grad(set_to_none=True)
    hj_actor_loss(nets, batch.z).backward()
    actor_grads = [p.grad.clone() for p in nets.actor.parameters()]
    assert all(p.grad is None for p in nets.critic.parameters())

    nets.zero_grad(set_to_none=True)
    loss, metrics = hj_ddpg_loss(nets, batch, cfg.gamma)
    loss.backward()
    for p, g in zip(nets.critic.parameters(), critic_grads, strict=True):
        torch.testing.assert_close(p.grad, g)
    for p, g in zip(nets.actor.parameters(), actor_grads, strict=True):
        torch.testing.assert_close(p.grad, g)
    targets = list(nets.critic_target.parameters()) + list(nets.actor_target.parameters())
    assert all(p.grad is None for p in targets)
    assert {"critic_loss", "actor_loss", "mean_q", "frac_q_neg"} <= set(metrics)


def test_checkpoint_restores_non_default_action_bounds(tmp_path):
    from lerobot_safety.hj import save_hj_networks

    low, high = torch.tensor([0.5, -2.0]), torch.tensor([1.0, 3.0])
    with torch.random.fork_rng():
        torch.manual_seed(0)
        nets = HJNetworks(3, 2, (8,), (8,), action_low=low, action_high=high)
    z = 10 * torch.randn(64, 3, generator=torch.Generator().manual_seed(0))
    save_hj_networks(nets, tmp_path / "box.safetensors")
    loaded, config = load_hj_networks(tmp_path / "box.safetensors")  # built with [-1, 1], then loaded
    assert config is None
    assert torch.equal(loaded.action_low, low) and torch.equal(loaded.action_high, high)
    with torch.no_grad():
        actions = loaded.actor(z)
        assert torch.equal(actions, nets.actor(z))
    assert ((actions >= low) & (actions <= high)).all()
