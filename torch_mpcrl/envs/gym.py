"""gymnasium (>= 1.0) both ways: any ``gymnasium.Env`` as a :class:`~torch_mpcrl.Task`, and the built-ins as envs.

From gymnasium
--------------
``from_gymnasium(envs, mpc, ...)`` wraps one ``gymnasium.Env`` per agent (made
by a function ``() -> Env`` for as many agents as the run has, or given as a
list, or a ``gymnasium.vector.VectorEnv`` whose sub-envs are the agents) and a
user's :class:`~torch_mpcrl.MPC` into a task for :func:`torch_mpcrl.train`:

* **state** = the observation (a flat ``Box``, as float64), or
  ``state_from_observation(obs)``;
* **stage cost** L(s, a) = ``-reward`` of the step, unless ``cost(state, action)
  -> (B,)`` is given (then the reward is not used);
* **seeding**: the k-th reset of sub-env i is ``reset(seed=s_ik)`` with s_ik
  drawn from ``numpy.random.SeedSequence([seed, i, k])``, so a run is
  reproducible and an episodic run resumes exactly (the reset counter is in the
  checkpoint, ``state_dict``);
* **episodes**: an episodic task (``continuing=False``, the default) resets every
  sub-env at each batch start, one batch = one episode of ``batch_length``
  steps. A sub-env that terminates or truncates before the batch's last step
  is reset at once and the batch goes on from its reset observation: the
  trainer has no terminal flag, so that transition's TD error (14) bootstraps
  from V at the reset state, not from 0. At the last step of a batch the
  final observation is kept (the next batch resets anyway), so an episode of
  exactly ``batch_length`` steps is learned as the built-in episodic task is.
  Choose ``batch_length`` no longer than the env's episodes, or fold the end
  of an episode into the cost, where this matters.
  A continuing task (``continuing=True``) never resets between batches; its
  envs reset only when they end.
* **actions** are the MPC's u0 (and the explorers' noisy actions, clipped to
  ``action_low``/``action_high``, default the action space's bounds), passed to
  ``env.step`` as float64 arrays.

A gymnasium env is stepped from its own internal state: ``step(state, action)``
checks that ``state`` is the env's last observation (unless the env has a
``set_state(state)`` method, which is then called). A ``VectorEnv`` must reset
its sub-envs in the same step (``autoreset_mode=SAME_STEP``) or not at all
(``DISABLED``, then this module resets them with ``reset_mask``).

To gymnasium
------------
Importing :mod:`torch_mpcrl` registers ``"torch_mpcrl/LQR-v0"`` (continuing: never
truncated) and ``"torch_mpcrl/CartPendulum-v0"`` (truncated after
``episode_length`` = 300 steps), for
``gymnasium.make`` and ``gymnasium.make_vec``; keyword arguments are fields of the
task's ``Config`` (``gymnasium.make("torch_mpcrl/LQR-v0", initial_state_noise=0.1)``).
Observation = the state (float64), reward = -L(s, a).

Examples
--------
>>> import gymnasium
>>> import torch_mpcrl
>>> from torch_mpcrl.envs import from_gymnasium, make
>>> envs = [gymnasium.make("torch_mpcrl/LQR-v0") for _ in range(2)]
>>> lqr = make("lqr")
>>> task = from_gymnasium(envs, lqr.mpc, batch_length=20, continuing=True,
...                       theta_bounds=lqr.theta_bounds(), state_bounds=lqr.state_bounds())
>>> task.initial_state(2).shape
torch.Size([2, 2])
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from torch_mpcrl.envs.registry import make
from torch_mpcrl.mpc import MPC, NonlinearMPC
from torch_mpcrl.task import TaskDefaults

__all__ = ["from_gymnasium", "GymnasiumTask", "TaskEnv", "LQREnv", "CartPendulumEnv", "GYM_IDS"]

GYM_IDS = {"torch_mpcrl/LQR-v0": "lqr", "torch_mpcrl/CartPendulum-v0": "cartpole"}
"""gymnasium id -> built-in task name."""


def _reset_seed(seed: int, env: int, k: int) -> int:
    return int(np.random.SeedSequence([seed, env, k]).generate_state(1)[0])


class GymnasiumTask:
    """A :class:`~torch_mpcrl.Task` over gymnasium envs, one per agent (see :func:`from_gymnasium`)."""

    def __init__(
        self,
        envs,
        mpc,
        *,
        cost,
        gamma,
        batch_length,
        theta_bounds,
        state_bounds,
        continuing,
        defaults,
        name,
        seed,
        action_low,
        action_high,
        state_from_observation,
    ) -> None:
        self.mpc = mpc
        self.gamma = float(gamma)
        self.batch_length = int(batch_length)
        self.continuing = bool(continuing)
        self.defaults = defaults
        self.name = name
        self.seed = int(seed)
        self.action_low, self.action_high = action_low, action_high
        self._make = envs if callable(envs) and not isinstance(envs, gymnasium.Env) else None
        self._envs: Any = [] if self._make is not None else envs
        self._vector = isinstance(envs, gymnasium.vector.VectorEnv)
        self._cost = cost
        self._theta_bounds = theta_bounds
        self._state_bounds = state_bounds
        self._to_state = state_from_observation
        self._resets = 0  # how many times initial_state reset the envs (the seeds of the next reset)
        self._obs: torch.Tensor | None = None
        self._pending: dict | None = None
        self._t = 0  # env steps since the last initial_state
        self._like = {"dtype": mpc.theta.dtype, "device": mpc.theta.device}

    @property
    def num_envs(self) -> int | None:
        """Number of envs given (one per agent); None for an env factory (as many as the run has agents)."""
        return None if self._make is not None else self._count()

    def _count(self) -> int:
        return self._envs.num_envs if self._vector else len(self._envs)

    # ------------------------------------------------------------------ Task
    def initial_state(self, batch_size: int) -> torch.Tensor:
        """Reset every sub-env (seeded, see the module docstring); (num_envs, n) states."""
        if self._make is not None and len(self._envs) != batch_size:
            for e in self._envs:
                e.close()
            self._envs = [self._make() for _ in range(int(batch_size))]  # one env per agent
        if batch_size != self._count():
            raise ValueError(
                f"this task has {self._count()} gymnasium env(s), one per agent; it cannot give "
                f"{batch_size} initial states (pass as many envs as agents: explorers x sigmas "
                "x seeds)"
            )
        seeds = [_reset_seed(self.seed, i, self._resets) for i in range(self._count())]
        self._resets += 1
        if self._vector:
            obs, _ = self._envs.reset(seed=seeds)
        else:
            obs = np.stack([np.asarray(e.reset(seed=s)[0], dtype=np.float64) for e, s in zip(self._envs, seeds)])
        self._obs = self._state(obs)
        self._pending = None
        self._t = 0
        return self._obs.clone()

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """One ``env.step`` of every sub-env from ``state`` (their last observations): next states (B, n)."""
        return self._transition(state, action, "step")["next"].clone()

    def stage_cost(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """L(s, a): ``cost(state, action)`` if given, else ``-reward`` of the step from (s, a); (B,)."""
        if self._cost is not None:
            return self._cost(state, action)
        return self._transition(state, action, "cost")["cost"].clone()

    def theta_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The parameter box of the IDW scaling (18) given to :func:`from_gymnasium`."""
        return self._theta_bounds[0].clone(), self._theta_bounds[1].clone()

    def state_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The state box of the IDW scaling (18) given to :func:`from_gymnasium`."""
        return self._state_bounds[0].clone(), self._state_bounds[1].clone()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The reset counter (what makes an episodic run resume exactly)."""
        return {"resets": self._resets}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self._resets = int(sd["resets"])

    def reset_run(self) -> None:
        """Start over as a new task would (:func:`torch_mpcrl.train` calls it at the start of a new run, so the
        same call on the same task object twice gives the same result): the reset counter back to 0."""
        self._resets, self._obs, self._pending, self._t = 0, None, None, 0

    # ------------------------------------------------------------------ internals
    def _state(self, obs) -> torch.Tensor:
        obs = np.asarray(obs, dtype=np.float64)
        if self._to_state is not None:
            obs = np.stack([np.asarray(self._to_state(o), dtype=np.float64) for o in obs])
        return torch.as_tensor(obs, **self._like).reshape(self._count(), -1)

    def _transition(self, state: torch.Tensor, action: torch.Tensor, use: str) -> dict:
        p = self._pending
        if p is not None and use not in p["used"] and torch.equal(p["s"], state) and torch.equal(p["a"], action):
            p["used"].add(use)
            return p
        if self._obs is None:
            raise RuntimeError("call initial_state before step")
        if state.shape != self._obs.shape or not torch.equal(state.to(self._obs), self._obs):
            self._set_state(state)
        a = action.detach().to(torch.float64).cpu().numpy()
        self._t += 1
        last = not self.continuing and self._t >= self.batch_length  # the next batch starts with a reset
        if self._vector:
            obs, reward, terminated, truncated, info = self._envs.step(a)
            obs = np.asarray(obs, dtype=np.float64).reshape(self._count(), -1)
            ended = np.logical_or(terminated, truncated)
            if ended.any() and self._envs.metadata.get("autoreset_mode") == gymnasium.vector.AutoresetMode.DISABLED:
                if not last:
                    reset_obs, _ = self._envs.reset(options={"reset_mask": ended})
                    obs = np.where(ended[:, None], np.asarray(reset_obs).reshape(self._count(), -1), obs)
            elif ended.any() and last and "final_obs" in info:  # SAME_STEP: keep the true final observation
                for i in np.flatnonzero(ended):
                    obs[i] = np.asarray(info["final_obs"][i], dtype=np.float64).reshape(-1)
        else:
            out, reward = [], []
            for e, ai in zip(self._envs, a):
                o, r, term, trunc, _ = e.step(ai)
                if (term or trunc) and not last:  # reset at once: the batch goes on from the reset observation
                    o, _ = e.reset()
                out.append(np.asarray(o, dtype=np.float64))
                reward.append(float(r))
            obs = np.stack(out)
        self._obs = self._state(obs)
        cost = -torch.as_tensor(np.asarray(reward, dtype=np.float64), **self._like)
        self._pending = {
            "s": state.detach().clone(),
            "a": action.detach().clone(),
            "next": self._obs,
            "cost": cost,
            "used": {use},
        }
        return self._pending

    def _set_state(self, state: torch.Tensor) -> None:
        envs: list[Any] = [] if self._vector else [getattr(e.unwrapped, "set_state", None) for e in self._envs]
        if not envs or not all(callable(f) for f in envs):
            raise ValueError(
                "step(state, action): state is not the gymnasium envs' last observation, and the "
                "envs have no set_state(state) method to move them there (a continuing gymnasium "
                "task cannot be resumed from a checkpoint unless its envs have one)"
            )
        for f, s in zip(envs, state.detach().to(torch.float64).cpu().numpy()):
            f(s)
        self._obs = state.detach().to(**self._like).clone()

    def __repr__(self) -> str:
        kind = "VectorEnv" if self._vector else "envs"
        return f"GymnasiumTask({self.name!r}, {self.num_envs or 'per-agent'} {kind}, batch_length={self.batch_length})"


def _bounds(x, size: int, what: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x, dtype=np.float64)).reshape(-1)
    if t.numel() != size:
        raise ValueError(f"{what} must have {size} entries; got {t.numel()}")
    return t


def from_gymnasium(
    envs: Callable[[], gymnasium.Env] | gymnasium.Env | Sequence[gymnasium.Env] | gymnasium.vector.VectorEnv,
    mpc,
    *,
    batch_length: int,
    theta_bounds: tuple[Any, Any],
    state_bounds: tuple[Any, Any],
    cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    gamma: float | None = None,
    continuing: bool = False,
    defaults: TaskDefaults | None = None,
    name: str = "gym",
    seed: int = 0,
    action_low: Any = None,
    action_high: Any = None,
    state_from_observation: Callable[[np.ndarray], np.ndarray] | None = None,
) -> GymnasiumTask:
    """A :class:`~torch_mpcrl.Task` from gymnasium envs and a user's MPC.

    Parameters
    ----------
    envs : callable, gymnasium.Env, list of gymnasium.Env, or gymnasium.vector.VectorEnv
        A function ``() -> gymnasium.Env`` (the task then makes one env per agent,
        as many as the run has: the simplest choice), or fixed envs, one per agent
        (a single env: one agent). A ``VectorEnv`` needs ``autoreset_mode``
        ``SAME_STEP`` or ``DISABLED``.
    mpc : torch_mpcrl.MPC
        The parametric MPC (5)-(7) on the state (n = ``mpc.n_state``, m = ``mpc.n_action``).
    batch_length : int
        Steps per batch (per episode for an episodic task), >= 2.
    theta_bounds, state_bounds : (low, high)
        Boxes of the IDW scaling (18): (p,) around the parameters, (n,) around the states visited.
    cost : callable, optional
        ``cost(state (B, n), action (B, m)) -> (B,)``, the stage cost L; default ``-reward``.
    gamma : float, optional
        Discount factor; default ``mpc.gamma``.
    continuing : bool
        False (default): each batch is an episode started by a reset of every env.
        True: the envs are reset once, then only when they end.
    defaults : TaskDefaults, optional
        Training defaults (batches, alpha, p, noise levels); ``TaskDefaults()`` if omitted.
    name : str
        The task's name (run folders, results.json).
    seed : int
        Base of the reset seeds (see the module docstring).
    action_low, action_high : array_like, optional
        (m,) bounds for clipping action noise; default the action space's (a ``Box``), else +-inf.
    state_from_observation : callable, optional
        Maps one observation to the MPC's state (n,); default the observation itself.

    Returns
    -------
    GymnasiumTask

    Raises
    ------
    TypeError
        If ``envs`` is not gymnasium envs or ``mpc`` not a ``torch_mpcrl.MPC``.
    ValueError
        For mismatched sizes (observation vs ``mpc.n_state``, action space vs ``mpc.n_action``,
        bounds), a ``VectorEnv`` that resets on the next step, or a bad option.
    """
    if not isinstance(mpc, (MPC, NonlinearMPC)):
        raise TypeError(f"mpc must be a torch_mpcrl.MPC (or NonlinearMPC); got {type(mpc).__name__}")
    if isinstance(envs, gymnasium.Env):
        envs = [envs]
    if callable(envs) and not isinstance(envs, gymnasium.vector.VectorEnv):
        probe = envs()
        if not isinstance(probe, gymnasium.Env):
            raise TypeError(f"an env factory must return a gymnasium.Env; got {type(probe).__name__}")
        single_obs, single_act = probe.observation_space, probe.action_space
        probe.close()
    elif isinstance(envs, gymnasium.vector.VectorEnv):
        mode = envs.metadata.get("autoreset_mode", gymnasium.vector.AutoresetMode.NEXT_STEP)
        if mode == gymnasium.vector.AutoresetMode.NEXT_STEP:
            raise ValueError(
                "a VectorEnv with autoreset_mode NEXT_STEP (gymnasium.make_vec's default) resets a "
                "sub-env on the step after it ends, which skips an action of the agent; make it with "
                "gymnasium.make_vec(env_id, num_envs=..., vectorization_mode='sync', "
                "vector_kwargs={'autoreset_mode': gymnasium.vector.AutoresetMode.SAME_STEP}) "
                "(or DISABLED), or pass an env factory"
            )
        single_obs, single_act = envs.single_observation_space, envs.single_action_space
    else:
        envs = list(envs)
        if not envs or not all(isinstance(e, gymnasium.Env) for e in envs):
            raise TypeError("envs must be a gymnasium.Env, a non-empty list of them, or a gymnasium.vector.VectorEnv")
        single_obs, single_act = envs[0].observation_space, envs[0].action_space
    n, m, p = mpc.n_state, mpc.n_action, mpc.theta.numel()
    if state_from_observation is None:
        if not isinstance(single_obs, spaces.Box) or int(np.prod(single_obs.shape)) != n:
            raise ValueError(
                f"the observation space {single_obs} is not a Box of {n} entries (mpc.n_state); "
                "pass state_from_observation"
            )
    if isinstance(single_act, spaces.Box):
        if int(np.prod(single_act.shape)) != m:
            raise ValueError(f"the action space {single_act} does not have {m} entries (mpc.n_action)")
        low = single_act.low.reshape(-1) if action_low is None else action_low
        high = single_act.high.reshape(-1) if action_high is None else action_high
    else:
        low = [-math.inf] * m if action_low is None else action_low
        high = [math.inf] * m if action_high is None else action_high
    if cost is not None and not callable(cost):
        raise TypeError(f"cost must be a callable (state, action) -> (B,) or None; got {type(cost).__name__}")
    if isinstance(batch_length, bool) or int(batch_length) != batch_length or batch_length < 2:
        raise ValueError(f"batch_length must be an integer >= 2; got {batch_length!r}")
    gamma = mpc.gamma if gamma is None else float(gamma)
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must lie in (0, 1]; got {gamma}")
    tb = (_bounds(theta_bounds[0], p, "theta_bounds[0]"), _bounds(theta_bounds[1], p, "theta_bounds[1]"))
    sb = (_bounds(state_bounds[0], n, "state_bounds[0]"), _bounds(state_bounds[1], n, "state_bounds[1]"))
    return GymnasiumTask(
        envs,
        mpc,
        cost=cost,
        gamma=gamma,
        batch_length=int(batch_length),
        theta_bounds=tb,
        state_bounds=sb,
        continuing=continuing,
        defaults=defaults or TaskDefaults(),
        name=name,
        seed=seed,
        action_low=_bounds(low, m, "action_low"),
        action_high=_bounds(high, m, "action_high"),
        state_from_observation=state_from_observation,
    )


# ---------------------------------------------------------------------------- to gymnasium
class TaskEnv(gymnasium.Env):
    """A built-in task (or any task with ``n_state``/``n_action``) as a single ``gymnasium.Env``.

    Observation: the state, float64 (n,). Action: (m,) within the task's bounds
    (clipped). Reward: -L(s, a). Never terminates; an episodic task truncates
    after its ``episode_length`` steps (cart pendulum: 300), a continuing one never.
    ``reset(seed=...)`` seeds the initial-state
    noise (``Config.initial_state_noise``, 0 by default). ``set_state(s)`` moves
    the env to a state (what :func:`from_gymnasium` uses to resume).
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str | Any = "lqr", **config: Any) -> None:
        self.task = make(task, **config) if isinstance(task, str) else task
        n, m = self.task.n_state, self.task.n_action
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        self.action_space = spaces.Box(
            self.task.action_low.numpy(), self.task.action_high.numpy(), shape=(m,), dtype=np.float64
        )
        self._state: torch.Tensor | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        g = torch.Generator().manual_seed(int(self.np_random.integers(2**62)))
        self._state = self.task.initial_state(1, generator=g)
        self._t = 0
        return self._state[0].numpy().copy(), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset before step")
        a = torch.as_tensor(np.asarray(action, dtype=np.float64)).reshape(1, -1)
        a = torch.clamp(a, self.task.action_low, self.task.action_high)
        cost = self.task.stage_cost(self._state, a)
        self._state = self.task.step(self._state, a)
        self._t += 1
        truncated = not self.task.continuing and self._t >= self.task.batch_length  # an episode's end
        return self._state[0].numpy().copy(), -float(cost[0]), False, truncated, {"cost": float(cost[0])}

    def set_state(self, state) -> None:
        """Put the env in ``state`` (n,)."""
        self._state = torch.as_tensor(np.asarray(state, dtype=np.float64)).reshape(1, -1).clone()


class LQREnv(TaskEnv):
    """``torch_mpcrl/LQR-v0``: the LQR task (32)-(34) (keyword arguments: ``lqr.Config`` fields)."""

    def __init__(self, **config: Any) -> None:
        super().__init__("lqr", **config)


class CartPendulumEnv(TaskEnv):
    """``torch_mpcrl/CartPendulum-v0``: the cart pendulum (37)-(39) (keyword arguments: ``cartpole.Config`` fields)."""

    def __init__(self, **config: Any) -> None:
        super().__init__("cartpole", **config)
