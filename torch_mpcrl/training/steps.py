"""The MPC solves of one step of Algorithm 1 for all agents in lockstep.

Each step needs pi_theta_bar(s+) and V_theta_bar(s+) (the next action and the value
stored for the targets (26)), V_theta_tilde(s+) and Q_theta_tilde(s, a) for (14), and
grad_theta Q_theta_tilde(s, a), exact by the envelope theorem. Where the MPC is
structured (``mpc.structured``: theta only in the cost) all 3A rows are one solve of a
:class:`~torch_mpcrl.mpc.FixedThetaMPC` made at the batch start (theta_bar is fixed for
the batch, and so is theta_tilde unless ``update == "step"``, where only the offsets
that move with theta are redone); otherwise two batched calls of the MPC.
"""

from __future__ import annotations

from typing import Any

import torch

from torch_mpcrl.mpc import one_thread

__all__ = ["StepSolves", "greedy_rollout", "task_step"]


class StepSolves:
    """The per-step solves of a lockstep trainer, and the fixed-theta solver it keeps across batches.

    Parameters
    ----------
    mpc : MPC
        The task's MPC.
    update : str
        The trainer's theta_tilde update (``"step"`` moves theta_tilde within a batch).

    Attributes
    ----------
    fixed : FixedThetaMPC or None
        The solver of the batch under way (None where the MPC is not structured).
    """

    def __init__(self, mpc: Any, update: str) -> None:
        self.mpc, self.update = mpc, update
        self.fixed = None
        self._reusable = None  # the last whole batch's solver
        self._fixed_mask: torch.Tensor | None = None

    def start_batch(self, theta_bar: torch.Tensor, theta_tilde: torch.Tensor) -> None:
        """Form (or, for an affine cost, move) the batch's solver for rows [theta_bar, theta_tilde, theta_tilde]."""
        prepared, self._reusable = self._reusable, None  # from the last batch that ran to its end
        self.fixed = None
        if self.mpc.structured:
            rows = torch.cat([theta_bar, theta_tilde, theta_tilde])
            if self.mpc.cost_affine and prepared is not None:
                # the same MPC and 3A rows; an affine cost: the last batch's Jacobian holds, its
                # factorisations too where the weights did not move (the LQR task: 3 ms -> 30 us)
                prepared.update(rows)
                self.fixed = prepared
            else:
                self.fixed = self.mpc.at(rows)

    def end_batch(self) -> None:
        """The batch ran to its end: its solver may serve the next batch."""
        self._reusable = self.fixed

    def forget(self) -> None:
        """The next batch forms its solver anew (after a restore, as a fresh trainer would)."""
        self._reusable = None

    def values(
        self,
        s: torch.Tensor,
        a: torch.Tensor,
        s_next: torch.Tensor,
        last: bool,
        theta_bar: torch.Tensor,
        theta_tilde: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        """pi_theta_bar(s+), V_theta_bar(s+), V_theta_tilde(s+), Q_theta_tilde(s, a) and its theta-gradient (A, p).

        At the batch's ``last`` step pi_theta_bar(s+) and V_theta_bar(s+) are not needed
        by the unstructured path (the next batch starts anew).
        """
        A, mpc = theta_tilde.shape[0], self.mpc
        if self.fixed is None:
            with torch.no_grad():
                rows = theta_tilde if last else torch.cat([theta_bar, theta_tilde])
                nxt = mpc(s_next if last else torch.cat([s_next, s_next]), theta=rows)
            theta_q = theta_tilde.detach().requires_grad_(True)
            q = mpc.q_value(s, a, theta=theta_q)
            (grad_q,) = torch.autograd.grad(q.sum(), theta_q)  # rows are independent: per-row gradients
            return nxt.action[:A], nxt.value[:A], nxt.value[-A:], q.detach(), grad_q
        fixed = self._fixed_rows(A, theta_tilde.device)
        if self.update == "step":  # theta_tilde moved since the last step: new offsets, same factorisations
            self.fixed.update(torch.cat([theta_bar, theta_tilde, theta_tilde]), validate=False)
        value, u, grad = self.fixed.solve(
            torch.cat([s_next, s_next, s]), torch.cat([a, a, a]), fixed, theta_gradient=True, validate=False
        )
        return u[:A], *value.split(A), grad[2 * A :]

    def _fixed_rows(self, A: int, device: torch.device) -> torch.Tensor:
        """Row mask [V rows (2A), Q rows (A)] of the step's joint solve."""
        if self._fixed_mask is None or self._fixed_mask.shape[0] != 3 * A:
            self._fixed_mask = torch.arange(3 * A, device=device) >= 2 * A
        return self._fixed_mask


def greedy_rollout(
    task: Any, mpc: Any, theta: torch.Tensor, steps: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The exploitation run: each row's theta (A, p) run greedily (u = pi_theta(s), no noise) from the task's
    initial state for ``steps`` steps.

    Returns
    -------
    cost : torch.Tensor
        (A,) summed stage cost over ``steps``.
    states : torch.Tensor
        (A, steps + 1, n).
    actions : torch.Tensor
        (A, steps, m).
    """
    A = theta.shape[0]
    s = task.initial_state(A).to(theta)
    states, actions = [s], []
    cost = torch.zeros(A, dtype=s.dtype, device=s.device)
    with torch.no_grad(), one_thread():
        for _ in range(steps):
            a = mpc(s, theta=theta).action
            s_next, c = task_step(task, s, a, cost_first=True)  # the order of the original rollout
            cost += c
            s = s_next
            states.append(s)
            actions.append(a)
    return cost, torch.stack(states, 1), torch.stack(actions, 1)


def task_step(task: Any, s: torch.Tensor, a: torch.Tensor, cost_first: bool = False) -> tuple[Any, Any]:
    """The true system's ``task.step(s, a)`` and ``task.stage_cost(s, a)`` (that order, or the cost first),
    called with ``s`` and ``a`` on the task's own device (that of ``task.action_low``), which may differ from
    the MPC's (``train(device=...)``); tensor results come back on ``s``'s device, unchecked
    (:func:`~torch_mpcrl.training.qlearning.check_task_outputs` checks them)."""
    env = task.action_low.device
    s_env, a_env = (s, a) if env == s.device else (s.to(env), a.to(env))  # the usual case: no copies
    if cost_first:
        cost = task.stage_cost(s_env, a_env)
        s_next = task.step(s_env, a_env)
    else:
        s_next = task.step(s_env, a_env)
        cost = task.stage_cost(s_env, a_env)
    if env != s.device:
        s_next, cost = (x.to(s.device) if isinstance(x, torch.Tensor) else x for x in (s_next, cost))
    return s_next, cost
