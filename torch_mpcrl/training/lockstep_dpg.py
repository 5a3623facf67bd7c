"""LSTD deterministic policy gradient with the MPC as actor, for agents in lockstep.

The second learner beside :class:`~torch_mpcrl.training.LockstepQLearning`, with the
same agents, explorers, optimisers, run folders, checkpoints and TensorBoard. One batch
of b steps is one rollout (mpcrl's ``rollout_length``) and one update:

* theta (the policy, fixed during the batch) is perturbed by the agent's explorer into
  theta_bar (parameter noise (16), variance-based (29)-(30); the identity for action
  noise), and each step acts with a_k = pi_theta_bar(s_k) (+ action noise (15)), one
  batched MPC solve for all agents;
* at the batch end one batched call gives pi_theta(s_k) and grad_theta pi_theta(s_k)
  at every state of the rollout (exact, on the optimum's active set); the exploration
  the critic sees is a_k - pi_theta(s_k), whichever explorer made it;
* the equations of :mod:`torch_mpcrl.training.dpg`: compatible features, the LSTD
  critic v, the advantage weights w, the policy gradient g = sum_k J_k J_k' w, and the
  optimiser's step on g (SGD: theta <- theta - alpha g, mpcrl's ``GradientDescent``).

Variance-based agents store the batch's p-step V-targets (26) of the MPC's own value
V_theta_bar in their IDW data sets, as under Q-learning: the variance that drives
(29)-(30) is that of the MPC's V (docs/how-to/dpg.md says why).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch

from torch_mpcrl.explore import gaussian_steps
from torch_mpcrl.mpc import MPCSolveError
from torch_mpcrl.training.agents import perturb
from torch_mpcrl.training.dpg import (
    check_dpg_options,
    compatible_features,
    dpg_td_errors,
    lstd_advantage_weights,
    lstd_value_weights,
    monomial_features,
    policy_gradient,
    policy_jacobian,
)
from torch_mpcrl.training.lockstep_agents import LockstepAgents
from torch_mpcrl.training.qlearning import AgentSpec, BatchLog, all_finite, check_task_outputs, check_trainer_options
from torch_mpcrl.training.steps import task_step

__all__ = ["LockstepDPG"]


class LockstepDPG(LockstepAgents):
    """LSTD-DPG (Gros and Zanon 2019) for several agents in one process, one batched MPC call per step.

    Parameters
    ----------
    task : object
        A task of :mod:`torch_mpcrl.envs` (the interface of :class:`LockstepQLearning`'s).
    agents : sequence of AgentSpec
        The agents; their rows keep this order in every tensor. Every explorer applies:
        the critic sees a - pi_theta(s), from action noise or from acting with theta_bar.
    alpha : float
        Step size of the update theta <- theta - alpha g.
    batch_length : int
        b: the rollout of one update (an episode for episodic tasks).
    p : int
        Steps of the V-targets (26) of the variance explorers' IDW data sets, 1 <= p < b.
    max_samples : int
        M_max of the IDW data sets (27).
    weighting, noise_scale, beta_a, omega, variance_states, saturation
        The explorers' options, as for :class:`LockstepQLearning`.
    optimizer : {"sgd", "momentum", "adam"} or callable
        The optimiser of theta on the loss gradient g (one step per batch); ``"sgd"`` is
        theta - alpha g, mpcrl's first-order ``GradientDescent``.
    lr_scheduler : callable, optional
        ``lr_scheduler(optimizer)``, stepped once at the end of every batch.
    project_bounds : bool
        Clip theta to ``task.theta_bounds()`` after every step.
    dpg_ridge : float
        Ridge regulariser of both least-squares solves (mpcrl's 1e-6).
    dpg_degree : int
        Largest degree of the default value features (all monomials of the state).
    features : callable, optional
        Phi: states (..., n) -> features (..., F), replacing the monomials.
    dpg_natural : bool
        Step along the natural policy gradient instead of g: the advantage weights w
        themselves (g = F w with the Fisher matrix F = mean_k J_k J_k', so F^-1 g = w;
        Peters and Schaal's natural actor-critic with compatible features).

    Attributes
    ----------
    last_td, last_psi, last_w, last_v, last_gradient : torch.Tensor
        Of the last batch: the critic's TD errors (A, b), compatible features (A, b, p),
        advantage weights (A, p), critic weights (A, F) and the step's direction (A, p)
        (the policy gradient g, or w with ``dpg_natural``).
    """

    learner = "dpg"
    update = "dpg"  #: what results.json records as the run's update

    def __init__(
        self,
        task: Any,
        agents: Sequence[AgentSpec],
        alpha: float,
        batch_length: int,
        p: int,
        max_samples: int = 5000,
        weighting: Literal["exp", "inverse"] = "exp",
        noise_scale: Literal["absolute", "normalised"] = "absolute",
        beta_a: float = 1.0,
        omega: float = 0.0,
        variance_states: Literal["batch_start", "previous_batch"] = "batch_start",
        saturation: Literal["componentwise", "norm", "max"] = "componentwise",
        optimizer: str | Callable[[list[torch.Tensor]], torch.optim.Optimizer] = "sgd",
        lr_scheduler: Callable[[torch.optim.Optimizer], Any] | None = None,
        project_bounds: bool = False,
        dpg_ridge: float = 1e-6,
        dpg_degree: int = 2,
        features: Callable[[torch.Tensor], torch.Tensor] | None = None,
        dpg_natural: bool = False,
    ) -> None:
        check_trainer_options(
            agents,
            batch_length,
            p,
            update="batch",
            variance_states=variance_states,
            noise_scale=noise_scale,
            saturation=saturation,
            optimizer=optimizer,
            lr_scheduler=lr_scheduler,
            gn_regularisation=0.0,
        )
        check_dpg_options(dpg_ridge, dpg_degree, features)
        self.alpha, self.b, self.p = float(alpha), int(batch_length), int(p)
        self.variance_states, self.project_bounds = variance_states, bool(project_bounds)
        self.ridge, self.degree, self.features = float(dpg_ridge), int(dpg_degree), features
        self.natural = bool(dpg_natural)
        self.gamma = float(task.gamma)
        self._start_agents(
            task,
            agents,
            optimizer=optimizer,
            lr_scheduler=lr_scheduler,
            weighting=weighting,
            max_samples=max_samples,
            noise_scale=noise_scale,
            beta_a=beta_a,
            omega=omega,
            saturation=saturation,
        )
        self._noise: torch.Tensor | None = None  # the batch's action noise sigma zeta (A, b, m), zero off action rows
        self._noise_steps: tuple[torch.Tensor, ...] | None = None  # its b steps (A, m)
        self._clip = self._action_clip()
        self._reusable: Any = None  # the fixed-theta solver of the last whole batch (structured MPCs)

    def value_features(self, states: torch.Tensor) -> torch.Tensor:
        """Phi(s) of the critic: the user's ``features`` or the monomials of degree <= ``dpg_degree``."""
        return self.features(states) if self.features is not None else monomial_features(states, self.degree)

    # ---------------------------------------------------------------- batch
    def run_batch(self) -> BatchLog:
        """One rollout of b steps and its LSTD-DPG update.

        Raises
        ------
        TrainingError
            If an MPC solve fails, theta stops being finite, or the task's ``step`` /
            ``stage_cost`` give a wrong shape or a non-finite value; the trainer is then
            back at the state of the batch start.
        """
        return self._run_or_roll_back()

    def _rollout(self) -> tuple[torch.Tensor, ...]:
        """The batch's b steps under theta_bar: states (A, b + 1, n), actions (A, b, m), costs, V_theta_bar (A, b)."""
        task, mpc = self.task, self.mpc
        fixed, self._reusable = self._reusable, None  # the solver of the last batch that ran to its end
        if not mpc.structured:
            fixed = None
        elif fixed is not None and mpc.cost_affine:  # same rows, an affine cost: move it (LQR: 3 ms -> 30 us)
            fixed.update(self.theta_bar)
        else:
            fixed = mpc.at(self.theta_bar)
        s = self.state
        # V rows only: no action is fixed (given, so that the solve allocates none per step)
        no_action, v_rows = s.new_zeros(s.shape[0], mpc.n_action), s.new_zeros(s.shape[0], dtype=torch.bool)
        states, actions, costs, values = [s], [], [], []
        for j in range(self.b):
            try:
                if fixed is not None:
                    v, greedy, _ = fixed.solve(s, no_action, v_rows, validate=False)
                else:
                    with torch.no_grad():
                        sol = mpc(s, theta=self.theta_bar)
                    v, greedy = sol.value, sol.action
            except MPCSolveError as err:
                self._fail(err, err.rows, s, j)
            a = self._act(greedy, j)
            s_next, cost = task_step(task, s, a)
            check_task_outputs(task, self.agents, s, s_next, cost, self.global_step + j, self.batch)
            actions.append(a)
            costs.append(cost)
            values.append(v)
            states.append(s_next)
            s = s_next
        self._reusable = fixed  # a whole batch: its solver may serve the next one
        return torch.stack(states, 1), torch.stack(actions, 1), torch.stack(costs, 1), torch.stack(values, 1)

    def _run_batch(self) -> BatchLog:
        t0 = time.perf_counter()
        A, b, task = len(self.agents), self.b, self.task
        self.theta = self.theta_tilde.detach().clone()
        if not task.continuing:
            self.state = task.initial_state(A).to(self.theta)
        try:
            where = self.state if self.variance_states == "batch_start" else self.previous_states
            self.theta_bar = perturb(self.groups, self.generators, self.theta, where, self.global_step)
        except MPCSolveError as err:
            self._fail(err, err.rows, self.state, 0)
        states_all, actions, costs, values = self._rollout()
        states = states_all[:, :-1]
        # the update: pi_theta and its Jacobian at the rollout's states, then (DPG-psi, v, w, g)
        try:
            pi, jac = policy_jacobian(self.mpc.policy, states, self.theta)
        except MPCSolveError as err:
            self._fail(err, sorted({r // b for r in err.rows}), states[:, -1], b - 1)
        psi = compatible_features(jac, actions - pi)
        phi = self.value_features(states_all)
        v = lstd_value_weights(phi, costs, self.gamma, self.ridge)
        w = lstd_advantage_weights(phi, psi, costs, v, self.gamma, self.ridge)
        grad = w if self.natural else policy_gradient(jac, w)
        if not all_finite(grad):
            self._fail(None, torch.nonzero(~torch.isfinite(grad).all(1)).flatten().tolist(), states[:, -1], b - 1)
        self.optim.step(grad)
        if not all_finite(self._theta_tilde):
            bad = ~torch.isfinite(self._theta_tilde).all(1)
            self._fail(None, torch.nonzero(bad).flatten().tolist(), states[:, -1], b - 1)
        self.optim.end_batch()
        tds = dpg_td_errors(phi, costs, v, self.gamma)
        self.last_td, self.last_psi, self.last_w, self.last_v, self.last_gradient = tds, psi, w, v, grad
        return self._end_batch(states_all[:, -1], states, actions, costs, values, tds, t0)

    def _act(self, greedy: torch.Tensor, j: int) -> torch.Tensor:
        """The greedy action of theta_bar, with action noise (15) where chosen: a = pi + sigma zeta, clipped
        to the action bounds (:class:`~torch_mpcrl.explore.ActionNoise`), the normals drawn for the whole batch
        at j = 0 as Q-learning draws them; one addition for all agents (zero noise on the other rows)."""
        if j == 0:
            self._noise = None
            for explorer, rows in self.groups.values():
                if explorer.name == "action":
                    gens = [self.generators[i] for i in rows.tolist()]
                    if self._noise is None:
                        self._noise = greedy.new_zeros(len(self.agents), self.b, greedy.shape[1])
                    self._noise[rows] = explorer.sigma * gaussian_steps(self.b, greedy.shape[1:], gens, greedy)
            self._noise_steps = None if self._noise is None else self._noise.unbind(1)  # views, one a step
        if self._noise_steps is None:
            return greedy
        action = greedy + self._noise_steps[j]
        if self._clip is not None:  # (A, m) bounds: the action rows' own, +-inf on the others
            action = torch.minimum(torch.maximum(action, self._clip[0]), self._clip[1])
        return action

    def _action_clip(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(low, high), each (A, m): the action explorers' clipping bounds on their rows, +-inf elsewhere
        (None where no bound is finite: nothing to clip)."""
        theta0 = self.mpc.theta.detach()
        m, A = self.mpc.n_action, len(self.agents)
        low = torch.full((A, m), -torch.inf, dtype=theta0.dtype, device=theta0.device)
        high = torch.full((A, m), torch.inf, dtype=theta0.dtype, device=theta0.device)
        for explorer, rows in self.groups.values():
            if explorer.name == "action":
                if explorer.low is not None:
                    low[rows] = explorer.low.to(low)
                if explorer.high is not None:
                    high[rows] = explorer.high.to(high)
        return (low, high) if bool(torch.isfinite(low).any() or torch.isfinite(high).any()) else None

    # --------------------------------------------------------- checkpoints
    def _forget(self) -> None:
        self._reusable = None  # the next batch forms its solver anew, as a fresh trainer would
