"""What both lockstep learners share: the agents' state, its checkpoints and the roll-back of a failed batch.

:class:`~torch_mpcrl.training.LockstepQLearning` (Q-learning (14)) and
:class:`~torch_mpcrl.training.LockstepDPG` (LSTD-DPG) train the same agents the same way
around their updates: every agent starts from the MPC's theta0 with its own random generator
(:func:`~torch_mpcrl.training.agents.agent_seed`), its explorer's group and IDW data set; a
batch that fails puts the trainer back at the batch start; a checkpoint holds the same
things. :class:`LockstepAgents` is that common part, the one base of the two learners; each
learner adds its ``_run_batch`` (one batch of b steps and its update), and nothing else
derives from it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from torch_mpcrl.idw import IDWVariance
from torch_mpcrl.mpc import MPCSolveError, one_thread
from torch_mpcrl.training.agents import agent_seed, explorer_groups
from torch_mpcrl.training.optim import ThetaOptimizer
from torch_mpcrl.training.qlearning import AgentSpec, BatchLog, TrainingError, collect_targets, failure
from torch_mpcrl.training.steps import greedy_rollout

__all__ = ["LockstepAgents"]

_TENSORS = ("theta", "theta_tilde", "theta_bar", "state", "exploration_cost", "previous_states")


class LockstepAgents:
    """The agents of a lockstep learner: parameters, states, generators, explorers, optimiser, checkpoints.

    Attributes
    ----------
    theta, theta_bar : torch.Tensor
        (A, p): the parameters of the batch under way, and their explored form (Algorithm 1,
        lines 4-7).
    state : torch.Tensor
        (A, n) the system's state at the next batch start.
    generators : list of torch.Generator
        One per agent: every random draw of its training.
    groups, datasets : dict
        The explorer of each (explorer, sigma) group with its rows, and each variance agent's
        IDW data set (:func:`~torch_mpcrl.training.agents.explorer_groups`).
    optim : ThetaOptimizer
        The optimiser of theta_tilde.
    global_step, batch : int
        Steps and batches done.
    exploration_cost : torch.Tensor
        (A,) the stage costs summed over training.
    history : list of dict
        Per batch: the states and actions (float32, on the CPU) for the figures.
    """

    learner: str  #: "qlearning" or "dpg": what a checkpoint records, and what it must match on resume
    task: Any
    mpc: Any
    agents: list[AgentSpec]
    alpha: float
    b: int
    p: int
    gamma: float
    project_bounds: bool
    theta: torch.Tensor
    theta_bar: torch.Tensor
    _theta_tilde: torch.Tensor
    state: torch.Tensor
    previous_states: torch.Tensor
    generators: list[torch.Generator]
    groups: dict[tuple[str, float], tuple[Any, torch.Tensor]]
    datasets: dict[int, IDWVariance]
    optim: ThetaOptimizer
    global_step: int
    batch: int
    exploration_cost: torch.Tensor
    history: list[dict[str, torch.Tensor]]

    def _start_agents(
        self,
        task: Any,
        agents: Sequence[AgentSpec],
        *,
        optimizer: Any,
        lr_scheduler: Callable[[torch.optim.Optimizer], Any] | None,
        **explorer_options: Any,
    ) -> None:
        """Every agent at the start of a run: theta0 (theta, theta_tilde = the optimiser's leaf, theta_bar),
        its generator, explorer and IDW data set (``explorer_options`` of :func:`explorer_groups`), the
        task's initial state; ``self.alpha`` and ``self.project_bounds`` are read. The MPC's device and
        dtype are the trainer's."""
        self.task, self.mpc = task, task.mpc
        self.agents = list(agents)
        A = len(self.agents)
        theta0 = self.mpc.theta.detach()
        self.generators = [torch.Generator(device=theta0.device).manual_seed(agent_seed(a)) for a in self.agents]
        self.groups, self.datasets = explorer_groups(
            task, self.agents, lambda s, th: self.mpc.value(s, theta=th), **explorer_options
        )
        self.theta = theta0.expand(A, -1).clone()
        self._theta_tilde = self.theta.clone()  # the leaf the optimiser owns, updated in place
        low, high = task.theta_bounds()
        self.optim = ThetaOptimizer(
            self._theta_tilde,
            optimizer,
            self.alpha,
            lr_scheduler,
            (low.to(theta0), high.to(theta0)) if self.project_bounds else None,
        )
        self.theta_bar = self.theta.clone()
        self.state = task.initial_state(A).to(theta0)
        self.global_step = 0
        self.batch = 0
        self.exploration_cost = torch.zeros(A, dtype=theta0.dtype, device=theta0.device)
        self.history = []
        self.previous_states = self.state[:, None, :].clone()  # (A, K, n) for variance_states

    # --------------------------------------------------------------- access
    @property
    def theta_tilde(self) -> torch.Tensor:
        """(A, p) the learned parameters theta_tilde (theta of the next batch), the optimiser's tensor."""
        return self._theta_tilde

    @theta_tilde.setter
    def theta_tilde(self, value: torch.Tensor) -> None:
        with torch.no_grad():
            self._theta_tilde.copy_(value)

    @property
    def optimizer(self) -> torch.optim.Optimizer:
        """The torch optimiser of theta_tilde."""
        return self.optim.optimizer

    @property
    def explorers(self) -> dict[tuple[str, float], Any]:
        """(explorer name, sigma) -> explorer object."""
        return {key: ex for key, (ex, _) in self.groups.items()}

    # ---------------------------------------------------------------- batch
    def _run_batch(self) -> BatchLog:
        raise NotImplementedError  # each learner's batch and update

    def _run_or_roll_back(self) -> BatchLog:
        """``self._run_batch()`` on torch's one thread (small kernels: the thread pool only costs here); on
        a :class:`TrainingError` the trainer is put back at the batch start (parameters, state, optimiser,
        generators) and the error raised on."""
        snapshot = {k: getattr(self, k).clone() for k in ("theta", "theta_tilde", "theta_bar", "state")}
        optim = self.optim.state_dict()
        rng = [g.get_state() for g in self.generators]
        try:
            with one_thread():
                return self._run_batch()
        except TrainingError:
            for k, v in snapshot.items():
                setattr(self, k, v)
            self.optim.load_state_dict(optim)
            for g, st in zip(self.generators, rng):
                g.set_state(st)
            raise

    def _end_batch(
        self,
        state: torch.Tensor,
        states: torch.Tensor,
        actions: torch.Tensor,
        costs: torch.Tensor,
        values: torch.Tensor,
        tds: torch.Tensor,
        t0: float,
    ) -> BatchLog:
        """The end of a batch, the same for both learners: the next batch's start ``state``, the step and
        cost counters, the variance statistics and p-step targets (26) into the IDW data sets (Algorithm 1,
        lines 10-14), the history for the figures, and the batch's :class:`BatchLog` (``states`` (A, b, n),
        ``actions`` (A, b, m), ``costs``, ``values`` V_theta_bar and ``tds`` (A, b); ``t0`` its start time)."""
        self.state = state
        self.global_step += states.shape[1]
        self.exploration_cost += costs.sum(1)
        var_mean, var_std, n_points = collect_targets(
            self.datasets, self.theta_bar, states, costs, values, self.gamma, self.p
        )
        self.history.append({"states": states.float().cpu(), "actions": actions.float().cpu()})
        self.previous_states = states
        self.batch += 1
        return BatchLog(
            batch=self.batch - 1,
            global_step=self.global_step,
            cost=costs.sum(1),
            update_norm=(self.theta_tilde - self.theta).norm(dim=1),
            perturbation_norm=(self.theta_bar - self.theta).norm(dim=1),
            td_mean=tds.mean(1),
            td_abs=tds.abs().mean(1),
            variance_mean=var_mean,
            variance_std=var_std,
            n_points=n_points,
            theta=self.theta_tilde.detach().clone(),
            state_mean=states.mean(1),
            action_mean=actions.mean(1),
            seconds=time.perf_counter() - t0,
        )

    def _fail(self, err: MPCSolveError | None, rows: list[int], s: torch.Tensor, j: int) -> None:
        raise failure(self.agents, err, rows, s, self.global_step + j, self.batch) from err

    # ----------------------------------------------------------- evaluation
    def exploit(self, steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each agent's learned theta_tilde run greedily from the task's initial state for ``steps`` steps:
        (A,) summed stage costs, (A, steps + 1, n) states and (A, steps, m) actions (:func:`greedy_rollout`)."""
        return greedy_rollout(self.task, self.mpc, self.theta_tilde, steps)

    # --------------------------------------------------------- checkpoints
    def _forget(self) -> None:
        """Drop what a learner keeps between batches that a fresh trainer would form anew (after a resume)."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly: parameters, state, RNGs, data sets, optimiser, history,
        and the device kind whose generators these are (copies: training on does not change them)."""
        return {
            "theta": self.theta,
            "theta_tilde": self.theta_tilde.detach().clone(),
            "theta_bar": self.theta_bar,
            "state": self.state,
            "global_step": self.global_step,
            "batch": self.batch,
            "exploration_cost": self.exploration_cost,
            "previous_states": self.previous_states,
            "generators": [g.get_state() for g in self.generators],
            "datasets": {
                i: {k: v.clone() for k, v in ds.state_dict().items()}  # buffers change in place
                for i, ds in self.datasets.items()
            },
            "history": list(self.history),
            "agents": [dataclasses.asdict(a) for a in self.agents],
            "solver_stats": dict(self.mpc.solver_stats),
            "optim": self.optim.state_dict(),
            "learner": self.learner,
            "device": self.theta.device.type,  # the random generators' kind: a run resumes on the same kind
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; the learner, the agents and the device kind must be the same.

        Raises
        ------
        ValueError
            For a checkpoint of the other learner, of other agents or of another device kind.
        """
        saved_learner = sd.get("learner", "qlearning")  # checkpoints of earlier versions: Q-learning's
        if saved_learner != self.learner:
            raise ValueError(f"the checkpoint is of a {saved_learner} trainer, not of a {self.learner} one")
        if sd["agents"] != [dataclasses.asdict(a) for a in self.agents]:
            raise ValueError("checkpoint agents differ from this trainer's agents")
        saved, device = sd.get("device", "cpu"), self.theta.device
        if saved != device.type:
            raise ValueError(
                f"the checkpoint was trained on {saved} and this trainer is on {device.type}: the agents' random "
                f"generators are {saved}'s, so the run resumes exactly only there (device={saved!r})"
            )
        for key in _TENSORS:
            setattr(self, key, sd[key].to(device, copy=True))
        self.global_step, self.batch = int(sd["global_step"]), int(sd["batch"])
        for g, st in zip(self.generators, sd["generators"]):
            g.set_state(st)
        for i, ds in self.datasets.items():
            ds.load_state_dict(sd["datasets"][i])
        self.history = list(sd["history"])
        self.mpc.solver_stats.update(sd["solver_stats"])
        if "optim" in sd:  # checkpoints of earlier versions have none
            self.optim.load_state_dict(sd["optim"])
        self._forget()
