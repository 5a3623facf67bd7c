"""Batched Q-learning with an MPC, Algorithm 1 of the paper, for agents in lockstep.

Each agent a has three parameter vectors (rows of (A, p) tensors):

* theta       -- the policy parameters, fixed during a batch (Algorithm 1, line 5);
* theta_bar   -- theta perturbed by the agent's explorer at the batch start
                 (line 6-7; eqs. 16 and 29-30), used to act (line 9; eqs. 17, 31);
* theta_tilde -- the learning parameters, updated every step by (14):
                 theta_tilde += alpha delta_tilde grad_theta_tilde Q_theta_tilde(s_k, a_k),
                 delta_tilde = L(s_k, a_k) + gamma V_theta_tilde(s_k+1) - Q_theta_tilde(s_k, a_k),
                 and copied into theta at the next batch boundary (line 5).
                 (14) is an SGD step of size alpha on the semi-gradient loss
                 -(delta.detach() Q_theta_tilde).sum(); other torch optimisers
                 and a batch Gauss-Newton step are options.

Every step solves the MPC once for all agents' policy and bootstrap values
(V at s_k+1 under theta_bar and theta_tilde, one batched call) and once for
their Q values with gradients (a second call: the Q problem (7) has the extra
constraint u_0 = a). Variance-based agents also collect the p-step V-targets
(26) of their batch into their IDW data set (lines 10-14) before the next
perturbation reads it; collecting them at the batch end is equivalent to
Algorithm 1, which reads the data set only at batch starts.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch

from torch_mpcrl.explore import gaussian_steps
from torch_mpcrl.mpc import MPCSolveError
from torch_mpcrl.training.agents import perturb
from torch_mpcrl.training.lockstep_agents import LockstepAgents
from torch_mpcrl.training.qlearning import (
    AgentSpec,
    BatchLog,
    all_finite,
    check_task_outputs,
    check_trainer_options,
    gauss_newton_step,
    td_error,
)
from torch_mpcrl.training.steps import StepSolves, task_step

__all__ = ["LockstepQLearning"]


_MALLOC_TUNED = False


def _keep_freed_memory() -> None:
    """Ask glibc to keep freed memory up to 256 MB instead of returning it to the system.

    The IDW statistics of a batch make arrays of Q x M_max = 300 x 5000 doubles (12 MB);
    glibc serves such blocks by mmap and unmaps them on free, so every one is paid
    again in page faults (10-20 % of a full cart-pendulum batch, measured with
    getrusage: ~6000 minor faults per batch, ~600 with this). Once per process; a no-op
    where the C library is not glibc.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return
    _MALLOC_TUNED = True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        libc.mallopt(M_MMAP_THRESHOLD, 128 << 20)
        libc.mallopt(M_TRIM_THRESHOLD, 256 << 20)
    except (OSError, AttributeError):
        pass


class LockstepQLearning(LockstepAgents):
    """Algorithm 1 for several agents in one process, one batched MPC call per step.

    Parameters
    ----------
    task : object
        A task of :mod:`torch_mpcrl.envs` (or anything with the same interface:
        ``mpc``, ``step``, ``stage_cost``, ``initial_state``, ``theta_bounds``,
        ``state_bounds``, ``gamma``, ``continuing``, ``action_low/high``).
    agents : sequence of AgentSpec
        The agents; their rows keep this order in every tensor.
    alpha : float
        Step size of (14).
    batch_length : int
        b: steps between parameter updates (an episode for episodic tasks).
    p : int
        Steps of the V-targets (26), 1 <= p < b.
    max_samples : int
        M_max of the IDW data sets (27).
    update : {"step", "batch", "gauss-newton"}
        ``"step"``: theta_tilde follows (14) at every step (literal). ``"batch"``:
        theta_tilde stays at theta during the batch and the boundary applies the
        batch mean of the increments alpha delta grad Q. ``"gauss-newton"``:
        theta_tilde stays at theta during the batch and the boundary sets
        theta + alpha (sum g g' + lambda I)^-1 sum delta g over the batch's steps
        (:func:`gauss_newton_step`; not printed in the paper).
    weighting : {"exp", "inverse"}
        IDW weighting (21) or (20).
    noise_scale : {"absolute", "normalised"}
        Parameter noise sigma * N(0, I), or scaled by half the width of the
        task's parameter bounds (section III, "normalized parameters").
    beta_a, omega : float
        GLIE decay of the variance perturbation (section V-B).
    variance_states : {"batch_start", "previous_batch"}
        Where grad_theta r^2 of (29) is evaluated: at the state of the batch
        start (literal: r^2(theta, s) at the current s), or averaged over the
        states visited in the previous batch (a smoother direction).
    saturation : {"componentwise", "norm", "max"}
        Reading of the bound sat(., -2 sigma, 2 sigma) of (30) for the variance
        explorers (see :func:`torch_mpcrl.explore.saturate`); componentwise is literal.
    optimizer : {"sgd", "momentum", "adam"} or callable
        The optimiser that updates theta_tilde, an (A, p) leaf tensor it owns, on
        the semi-gradient loss -(delta.detach() Q_theta_tilde).sum() (rows are
        independent, so per-element optimisers keep agents independent).
        ``"sgd"`` is SGD(lr=alpha), i.e. (14) exactly; ``"momentum"`` is
        SGD(lr=alpha, momentum=0.9); ``"adam"`` is Adam(lr=alpha). A callable gets
        ``[theta_tilde]`` and returns a ``torch.optim.Optimizer`` (its own lr).
        With ``update="batch"`` it steps once per batch on the batch-mean gradient;
        with ``"gauss-newton"`` once per batch on minus the Gauss-Newton direction
        (so "sgd" gives theta + alpha d).
    lr_scheduler : callable, optional
        ``lr_scheduler(optimizer)`` -> a ``torch.optim.lr_scheduler`` object, stepped
        once at the end of every batch.
    project_bounds : bool
        Clip theta_tilde to ``task.theta_bounds()`` after every optimiser step.
    gn_regularisation : float
        Relative regulariser of ``update="gauss-newton"``: lambda =
        gn_regularisation * trace(sum g g') / p.

    Attributes
    ----------
    last_td, last_grad_q : torch.Tensor
        TD errors (A, b) and gradients grad_theta Q (A, b, p) of the last batch.
    """

    learner = "qlearning"

    def __init__(
        self,
        task: Any,
        agents: Sequence[AgentSpec],
        alpha: float,
        batch_length: int,
        p: int,
        max_samples: int = 5000,
        update: Literal["step", "batch", "gauss-newton"] = "step",
        weighting: Literal["exp", "inverse"] = "exp",
        noise_scale: Literal["absolute", "normalised"] = "absolute",
        beta_a: float = 1.0,
        omega: float = 0.0,
        variance_states: Literal["batch_start", "previous_batch"] = "batch_start",
        saturation: Literal["componentwise", "norm", "max"] = "componentwise",
        optimizer: str | Callable[[list[torch.Tensor]], torch.optim.Optimizer] = "sgd",
        lr_scheduler: Callable[[torch.optim.Optimizer], Any] | None = None,
        project_bounds: bool = False,
        gn_regularisation: float = 1e-6,
    ) -> None:
        check_trainer_options(
            agents,
            batch_length,
            p,
            update=update,
            variance_states=variance_states,
            noise_scale=noise_scale,
            saturation=saturation,
            optimizer=optimizer,
            lr_scheduler=lr_scheduler,
            gn_regularisation=gn_regularisation,
        )
        _keep_freed_memory()
        self.alpha, self.b, self.p = float(alpha), int(batch_length), int(p)
        self.update, self.variance_states = update, variance_states
        self.saturation, self.project_bounds = saturation, bool(project_bounds)
        self.gn_regularisation = float(gn_regularisation)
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
        self._action_noise: dict[tuple[str, float], torch.Tensor] = {}  # a batch's normals per action group
        self.solves = StepSolves(self.mpc, update)  # the MPC solves of each step

    # ---------------------------------------------------------------- batch
    def run_batch(self) -> BatchLog:
        """One batch of Algorithm 1 (lines 4-17 for b consecutive steps).

        Raises
        ------
        TrainingError
            If an MPC solve fails (after the MPC's retry), theta_tilde stops
            being finite, or the task's ``step``/``stage_cost`` give a wrong shape
            or a non-finite value; the trainer is then back at the state of the
            batch start.
        """
        return self._run_or_roll_back()

    def _run_batch(self) -> BatchLog:
        t0 = time.perf_counter()
        A, b, mpc, task = len(self.agents), self.b, self.mpc, self.task
        # lines 4-7: theta <- theta_tilde, perturb to theta_bar
        self.theta = self.theta_tilde.clone()
        if not task.continuing:
            self.state = task.initial_state(A).to(self.theta)
        try:
            where = self.state if self.variance_states == "batch_start" else self.previous_states
            self.theta_bar = perturb(self.groups, self.generators, self.theta, where, self.global_step)
            with torch.no_grad():
                sol = mpc(self.state, theta=self.theta_bar)
        except MPCSolveError as err:
            self._fail(err, err.rows, self.state, 0)
        greedy, v_bar = sol.action, sol.value
        self.solves.start_batch(self.theta_bar, self.theta_tilde)
        # the batch's records, one entry per step (stacked to (A, b, ...) after the loop)
        steps: list[list[torch.Tensor]] = [[] for _ in range(6)]  # grads: grad_theta Q
        states_k, actions_k, costs_k, values_k, tds_k, grads_k = steps
        s = self.state
        for j in range(b):
            a = self._act(greedy, j)  # line 9 (with action noise (15) where chosen)
            s_next, cost = task_step(task, s, a)
            check_task_outputs(self.task, self.agents, s, s_next, cost, self.global_step + j, self.batch)
            for record, x in zip((states_k, actions_k, costs_k, values_k), (s, a, cost, v_bar)):
                record.append(x)
            last = j == b - 1
            try:  # pi_theta_bar(s+), V_theta_bar(s+), V_theta_tilde(s+) and Q_theta_tilde(s, a) with its gradient
                nxt_action, nxt_value, v_tilde_next, q, grad_q = self.solves.values(
                    s, a, s_next, last, self.theta_bar, self.theta_tilde
                )
            except MPCSolveError as err:
                self._fail(err, err.rows, s, j)
            delta = td_error(cost, v_tilde_next, q, self.gamma)
            if self.update == "step":
                # gradient of the semi-gradient loss -(delta.detach() Q).sum(), one row per agent;
                # an SGD step of size alpha on it is (14)
                loss_grad = -delta[:, None] * grad_q
                # a non-finite gradient makes theta_tilde non-finite (checked next), unless the
                # projection onto the bounds clips it: then it is checked itself
                if self.project_bounds and not all_finite(loss_grad):
                    self._fail(None, torch.nonzero(~torch.isfinite(loss_grad).all(1)).flatten().tolist(), s, j)
                self.optim.step(loss_grad)
                self._check_finite(s, j)
            tds_k.append(delta)
            grads_k.append(grad_q)
            if not last:
                greedy, v_bar = nxt_action, nxt_value
            s = s_next
        states, actions, grads = torch.stack(states_k, 1), torch.stack(actions_k, 1), torch.stack(grads_k, 1)
        costs, values, tds = torch.stack(costs_k, 1), torch.stack(values_k, 1), torch.stack(tds_k, 1)
        if self.update != "step":  # the per-step gradients of (14), checked once for the batch
            bad = ~torch.isfinite(tds[:, :, None] * grads).all(2)  # (A, b)
            if bad.any():
                j = int(torch.nonzero(bad.any(0))[0])
                self._fail(None, torch.nonzero(bad[:, j]).flatten().tolist(), states[:, j], j)
        if self.update == "batch":  # batch mean of the gradients of (14), one step
            self.optim.step(-(tds[:, :, None] * grads).sum(1) / b)
        elif self.update == "gauss-newton":
            self.optim.step(-gauss_newton_step(grads, tds, self.gn_regularisation))
        if self.update != "step":
            self._check_finite(s, b - 1)
        self.optim.end_batch()
        self.last_td, self.last_grad_q = tds, grads
        self.solves.end_batch()  # only a batch that ran to its end hands its solver on
        # lines 10-14: the batch's variance statistics, then its p-step targets (26) into D
        return self._end_batch(s, states, actions, costs, values, tds, t0)

    def _check_finite(self, s: torch.Tensor, j: int) -> None:
        if not all_finite(self._theta_tilde):
            bad = ~torch.isfinite(self._theta_tilde).all(1)
            self._fail(None, torch.nonzero(bad).flatten().tolist(), s, j)

    def _act(self, greedy: torch.Tensor, j: int) -> torch.Tensor:
        """Line 9 at step j of the batch: the greedy action, with action noise (15) where chosen
        (its normals drawn for the whole batch at j = 0, the same numbers as step by step)."""
        action = greedy
        for key, (explorer, rows) in self.groups.items():
            if explorer.name == "action":
                action = action.clone()
                gens = [self.generators[i] for i in rows.tolist()]
                if j == 0:
                    self._action_noise[key] = gaussian_steps(self.b, greedy.shape[1:], gens, greedy)
                action[rows] = explorer.act(greedy[rows], gens, noise=self._action_noise[key][:, j])
        return action

    # --------------------------------------------------------- checkpoints
    def _forget(self) -> None:
        self.solves.forget()  # the next batch forms its solver anew, as a fresh trainer would
