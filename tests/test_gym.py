"""gymnasium both ways: the built-ins as registered envs (check_env), and gymnasium envs as Tasks."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import torch_mpcrl
from torch_mpcrl.envs import from_gymnasium, make
from torch_mpcrl.training import AgentSpec, LockstepQLearning

IDS = {"torch_mpcrl/LQR-v0": "lqr", "torch_mpcrl/CartPendulum-v0": "cartpole"}
#: what check_env may say about the paper's spaces: unbounded states (both) and inputs (LQR has none)
BOX_ADVICE = (
    "Box action space minimum value is -infinity",
    "Box action space maximum value is infinity",
    "recommend using a symmetric and normalized space",
    "Box observation space minimum value is -infinity",
    "Box observation space maximum value is infinity",
    "is different from the unwrapped version",
)


@pytest.mark.parametrize("env_id", list(IDS))
def test_registered_envs_pass_check_env(env_id):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gymnasium.make(env_id)
        check_env(env.unwrapped)
        check_env(env)
    for w in caught:
        assert any(a in str(w.message) for a in BOX_ADVICE), str(w.message)


@pytest.mark.parametrize("env_id", list(IDS))
def test_registered_envs_step_the_task(env_id):
    task = make(IDS[env_id])
    env = gymnasium.make(env_id)
    obs, _ = env.reset(seed=3)
    s = task.initial_state(1)
    np.testing.assert_array_equal(obs, s[0].numpy())
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, size=env.action_space.shape)
        obs, reward, terminated, truncated, _ = env.step(a)
        a_t = torch.as_tensor(a)[None]
        assert reward == pytest.approx(-task.stage_cost(s, a_t).item(), abs=1e-15)
        s = task.step(s, a_t)
        np.testing.assert_allclose(obs, s[0].numpy(), rtol=0, atol=1e-15)
        assert not terminated and not truncated


def test_cart_pendulum_env_truncates_after_its_episode_and_lqr_never():
    env = gymnasium.make("torch_mpcrl/CartPendulum-v0", episode_length=4)
    env.reset(seed=0)
    assert [env.step(np.zeros(1))[3] for _ in range(4)] == [False, False, False, True]
    lqr = gymnasium.make("torch_mpcrl/LQR-v0")
    lqr.reset(seed=0)
    assert not any(lqr.step(np.zeros(2))[3] for _ in range(300))


def test_reset_seed_drives_the_initial_state_noise():
    def first(seed):
        env = gymnasium.make("torch_mpcrl/LQR-v0", initial_state_noise=0.1)
        return env.reset(seed=seed)[0]

    np.testing.assert_array_equal(first(1), first(1))
    assert not np.array_equal(first(1), first(2))


@pytest.mark.parametrize("env_id", list(IDS))
def test_make_vec_gives_batched_versions(env_id):
    vec = gymnasium.make_vec(env_id, num_envs=3, vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (3, make(IDS[env_id]).n_state)
    obs, reward, *_ = vec.step(np.zeros((3,) + vec.single_action_space.shape))
    assert reward.shape == (3,)


def _direct(task, agents, batches, **kw):
    trainer = LockstepQLearning(task, agents, **kw)
    for _ in range(batches):
        trainer.run_batch()
    cost, _, _ = trainer.exploit(5)
    return trainer, cost


@pytest.mark.parametrize("kind", ["list", "vector"])
def test_lqr_through_gymnasium_learns_what_the_builtin_task_learns(kind):
    """Round trip: LQR-v0 envs + the LQR MPC as a Task train exactly like the built-in task (1e-12)."""
    lqr = make("lqr")
    agents = [AgentSpec("param", s, 0.1) for s in (0, 1)] + [AgentSpec("variance", 0, 0.1)]
    if kind == "list":
        envs = [gymnasium.make("torch_mpcrl/LQR-v0") for _ in agents]
    else:
        envs = gymnasium.make_vec(
            "torch_mpcrl/LQR-v0", num_envs=len(agents), vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}
        )
    task = from_gymnasium(
        envs,
        lqr.mpc,
        batch_length=40,
        continuing=True,
        theta_bounds=lqr.theta_bounds(),
        state_bounds=lqr.state_bounds(),
        name="lqr-gym",
    )
    torch_mpcrl.check_task(task)
    kw = dict(alpha=0.1, batch_length=40, p=10, max_samples=500)
    ref, ref_cost = _direct(make("lqr"), agents, 2, **kw)
    got, got_cost = _direct(task, agents, 2, **kw)
    torch.testing.assert_close(got.theta_tilde, ref.theta_tilde, rtol=0, atol=1e-12)
    torch.testing.assert_close(got.exploration_cost, ref.exploration_cost, rtol=0, atol=1e-12)
    torch.testing.assert_close(got_cost, ref_cost, rtol=0, atol=1e-12)


def test_episodic_cart_pendulum_through_gymnasium_matches_the_builtin_task():
    """One batch = one episode of the env (truncated at its end): the final state is kept, as built in."""
    cart = make("cartpole", episode_length=12, p_step=4, exploitation_steps=6)
    envs = [gymnasium.make("torch_mpcrl/CartPendulum-v0", episode_length=12)]
    task = from_gymnasium(
        envs,
        cart.mpc,
        batch_length=12,
        theta_bounds=cart.theta_bounds(),
        state_bounds=cart.state_bounds(),
        name="cart-gym",
    )
    assert task.continuing is False
    agents = [AgentSpec("param", 0, 0.01)]
    kw = dict(alpha=0.005, batch_length=12, p=4, max_samples=100, update="batch")
    ref, _ = _direct(cart, agents, 2, **kw)
    got, _ = _direct(task, agents, 2, **kw)
    torch.testing.assert_close(got.theta_tilde, ref.theta_tilde, rtol=0, atol=1e-12)
    torch.testing.assert_close(got.exploration_cost, ref.exploration_cost, rtol=0, atol=1e-12)
    for h_ref, h_got in zip(ref.history, got.history):
        torch.testing.assert_close(h_got["states"], h_ref["states"], rtol=0, atol=1e-6)


class _Ends(gymnasium.Env):
    """x+ = x + u, observation x, reward -x^2; terminates when x > 2 (a user env with episode ends)."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (1,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([self.np_random.uniform(0.0, 0.1)])
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.x + np.asarray(action, dtype=np.float64)
        return self.x.copy(), -float(self.x[0] ** 2), bool(self.x[0] > 2.0), False, {}


def _integrator_mpc():
    def cost(theta):
        B = theta.shape[0]
        eye = torch.eye(2, dtype=theta.dtype).expand(B, 2, 2)
        ref = torch.cat([theta[:, :1], torch.zeros_like(theta[:, :1])], 1)
        return torch_mpcrl.QuadraticCost(eye, ref, eye[:, :1, :1], theta[:, :1], theta[:, 1])

    return torch_mpcrl.MPC(
        [[1.0]], [[1.0]], horizon=3, cost=cost, theta0=[0.0, 0.0], gamma=0.9, u_min=[-1.0], u_max=[1.0]
    )


def _ends_task(n=2, **kw):
    return from_gymnasium(
        [_Ends() for _ in range(n)],
        _integrator_mpc(),
        batch_length=kw.pop("batch_length", 8),
        theta_bounds=([-1, -1], [1, 1]),
        state_bounds=([-3], [3]),
        **kw,
    )


def test_stage_cost_is_minus_reward_and_resets_are_seeded():
    task = _ends_task()
    s0 = task.initial_state(2)
    again = _ends_task().initial_state(2)
    torch.testing.assert_close(s0, again, rtol=0, atol=0)  # same seed, same reset seeds
    assert not torch.equal(s0[0], s0[1])  # each sub-env its own seed
    assert not torch.equal(task.initial_state(2), s0)  # the next reset draws new seeds
    other = _ends_task(seed=5).initial_state(2)
    assert not torch.equal(other, s0)
    s = task.initial_state(2)
    a = torch.full((2, 1), 0.5, dtype=torch.float64)
    nxt = task.step(s, a)
    torch.testing.assert_close(nxt, s + 0.5)
    torch.testing.assert_close(task.stage_cost(s, a), (s[:, 0] + 0.5) ** 2)  # -reward of that step
    # the exploitation order (cost first, then step) gives the same single transition
    cost = task.stage_cost(nxt, a)
    torch.testing.assert_close(task.step(nxt, a), nxt + 0.5)
    torch.testing.assert_close(cost, (nxt[:, 0] + 0.5) ** 2)


def test_a_given_cost_function_replaces_the_reward():
    task = _ends_task(cost=lambda s, a: 3.0 * a[:, 0])
    s = task.initial_state(2)
    a = torch.ones(2, 1, dtype=torch.float64)
    torch.testing.assert_close(task.stage_cost(s, a), torch.full((2,), 3.0, dtype=torch.float64))


def test_a_sub_env_that_terminates_mid_batch_is_reset_and_at_the_last_step_kept():
    task = _ends_task(batch_length=6, continuing=True)
    s = task.initial_state(2)
    a = torch.ones(2, 1, dtype=torch.float64)
    assert ((s[:, 0] > 0) & (s[:, 0] < 0.1)).all()
    s1 = task.step(s, a)
    s2 = task.step(s1, a)  # x0 + 2 > 2: terminated, reset at once (a reset state is in [0, 0.1])
    assert (s1[:, 0] > 1.0).all() and (s2[:, 0] < 0.1).all()
    episodic = _ends_task(batch_length=2)
    s = episodic.initial_state(2)
    for _ in range(2):
        s = episodic.step(s, a)
    assert (s[:, 0] > 2.0).all()  # the batch's last step: the final observation is kept


def test_a_state_other_than_the_envs_last_observation_is_refused():
    task = _ends_task()
    s = task.initial_state(2)
    with pytest.raises(ValueError, match="not the gymnasium envs' last observation"):
        task.step(s + 1.0, torch.zeros(2, 1, dtype=torch.float64))


def test_builtin_envs_can_be_moved_to_a_state():
    lqr = make("lqr")
    task = from_gymnasium(
        [gymnasium.make("torch_mpcrl/LQR-v0")],
        lqr.mpc,
        batch_length=10,
        continuing=True,
        theta_bounds=lqr.theta_bounds(),
        state_bounds=lqr.state_bounds(),
    )
    task.initial_state(1)
    s = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    a = torch.tensor([[0.1, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(task.step(s, a), lqr.step(s, a), rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    "build, error, message",
    [
        (
            lambda: from_gymnasium(
                gymnasium.make("torch_mpcrl/CartPendulum-v0"),
                make("lqr").mpc,
                batch_length=5,
                theta_bounds=make("lqr").theta_bounds(),
                state_bounds=make("lqr").state_bounds(),
            ),
            ValueError,
            "is not a Box of 2 entries",
        ),
        (
            lambda: from_gymnasium(
                gymnasium.make_vec("torch_mpcrl/LQR-v0", num_envs=2),
                make("lqr").mpc,
                batch_length=5,
                theta_bounds=make("lqr").theta_bounds(),
                state_bounds=make("lqr").state_bounds(),
            ),
            ValueError,
            "autoreset_mode",
        ),
        (
            lambda: from_gymnasium(
                [], make("lqr").mpc, batch_length=5, theta_bounds=([0], [1]), state_bounds=([0], [1])
            ),
            TypeError,
            "non-empty list",
        ),
        (
            lambda: from_gymnasium(
                [_Ends()], torch.nn.Linear(1, 1), batch_length=5, theta_bounds=([0], [1]), state_bounds=([0], [1])
            ),
            TypeError,
            "torch_mpcrl.MPC",
        ),
        (lambda: _ends_task(batch_length=1), ValueError, "batch_length must be an integer >= 2"),
        (
            lambda: from_gymnasium(
                [_Ends()], _integrator_mpc(), batch_length=5, theta_bounds=([0], [1]), state_bounds=([0], [1])
            ),
            ValueError,
            "theta_bounds[0] must have 2 entries",
        ),
    ],
)
def test_from_gymnasium_refuses_what_it_cannot_use(build, error, message):
    with pytest.raises(error) as info:
        build()
    assert message in str(info.value)


def test_initial_state_needs_one_env_per_agent():
    with pytest.raises(ValueError, match="one per agent"):
        _ends_task(n=2).initial_state(3)


def test_train_on_a_gymnasium_task_and_resume_exactly(tmp_path):
    """Episodic gymnasium task through torch_mpcrl.train: a run stopped after batch 1 resumes to the same result."""

    def task():
        return _ends_task(
            n=2,
            batch_length=8,
            defaults=torch_mpcrl.TaskDefaults(total_batches=3, exploitation_steps=4, p_step=3, alpha=0.05),
        )

    full = torch_mpcrl.train(task(), explore="param", seeds=2, logdir=tmp_path / "a", progress=False)
    part = torch_mpcrl.train(
        task(), explore="param", seeds=2, logdir=tmp_path / "b", progress=False, save_every=1, batches=1
    )
    # continue the 1-batch run's checkpoint as a 3-batch run: same config but for batches
    import json

    cfg = json.loads((part.run_dir / "config.json").read_text())
    cfg["batches"] = None
    (part.run_dir / "config.json").write_text(json.dumps(cfg))
    (part.run_dir / "results.json").unlink()
    ckpt_path = sorted(part.run_dir.glob("checkpoint_*.pt"))[-1]
    ckpt = torch.load(ckpt_path, weights_only=False)
    ckpt["args"] = cfg
    torch.save(ckpt, ckpt_path)
    ckpt_path.with_name(ckpt_path.name + ".sha256").unlink()  # edited by hand: its checksum no longer holds
    resumed = torch_mpcrl.train(
        task(), explore="param", seeds=2, logdir=tmp_path / "b", progress=False, save_every=1, resume=part.run_dir
    )
    for a, b in zip(full.records, resumed.records):
        assert a["theta"] == pytest.approx(b["theta"], abs=1e-12, rel=0)
        assert a["exploration_cost"] == pytest.approx(b["exploration_cost"], abs=1e-12, rel=0)
        assert a["exploitation_cost"] == pytest.approx(b["exploitation_cost"], abs=1e-12, rel=0)


def test_docstring_examples():
    import doctest

    import torch_mpcrl.envs.gym

    result = doctest.testmod(torch_mpcrl.envs.gym, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
