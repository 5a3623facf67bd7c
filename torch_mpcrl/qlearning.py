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

import copy
import dataclasses
import math
import time
import zlib
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
import torch

from torch_mpcrl.explore import SATURATIONS, _gaussian_steps, make_explorer
from torch_mpcrl.idw import IDWVariance
from torch_mpcrl.mpc import MPCSolveError, one_thread

__all__ = ["AgentSpec", "BatchLog", "LockstepQLearning", "TrainingError", "td_error", "p_step_targets",
           "gauss_newton_step", "UPDATES", "OPTIMIZERS"]

UPDATES = ("step", "batch", "gauss-newton")
"""Values of ``LockstepQLearning(update=...)``."""
OPTIMIZERS = ("sgd", "momentum", "adam")
"""Named optimisers of ``LockstepQLearning(optimizer=...)``."""


class TrainingError(RuntimeError):
    """A batch could not be completed (an MPC solve failed or theta became non-finite).

    The trainer is restored to the state it had at the start of that batch, so
    a checkpoint written after this error resumes there.

    Attributes
    ----------
    step : int
        Global step at which the failure happened.
    agents : list[str]
        Names of the agents concerned.
    """

    def __init__(self, message: str, step: int, agents: list[str]) -> None:
        super().__init__(message)
        self.step, self.agents = step, agents


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """One learning agent: its explorer, noise level and seed (and, in a sweep, its open choices)."""

    explore: str
    seed: int
    sigma: float
    sweep: bool = False  #: part of a sigma sweep: the name carries sigma
    #: in a sweep of open choices, the agent's ((option, value), ...), e.g. (("saturation", "norm"),);
    #: they do not enter its seed, so the agents of one seed share their random draws across choices
    choices: tuple = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "choices", tuple((str(k), v) for k, v in self.choices))  # JSON lists -> tuples

    @property
    def name(self) -> str:
        """Run name, e.g. ``variance_seed0``, ``variance_sigma0.1_seed0`` (sigma sweep),
        ``variance_saturation-norm_seed0`` (sweep of an open choice)."""
        label = self.explore + "".join(f"_{k}-{v}" for k, v in self.choices)
        if self.sweep:
            return f"{label}_sigma{self.sigma:g}_seed{self.seed}"
        return f"{label}_seed{self.seed}"


@dataclasses.dataclass
class BatchLog:
    """What one batch produced, one row per agent (all tensors on CPU)."""

    batch: int  #: index of the batch
    global_step: int  #: steps done after the batch
    cost: torch.Tensor  #: (A,) summed stage cost of the batch
    update_norm: torch.Tensor  #: (A,) |theta_new - theta_old| at the boundary
    perturbation_norm: torch.Tensor  #: (A,) |theta_bar - theta|
    td_mean: torch.Tensor  #: (A,) mean TD error of the batch
    td_abs: torch.Tensor  #: (A,) mean |TD error|
    variance_mean: torch.Tensor  #: (A,) mean IDW variance (24) along the batch (nan if unused)
    variance_std: torch.Tensor  #: (A,) its standard deviation
    n_points: torch.Tensor  #: (A,) size of the IDW data set
    theta: torch.Tensor  #: (A, p) theta after the boundary
    state_mean: torch.Tensor  #: (A, n)
    action_mean: torch.Tensor  #: (A, m)
    seconds: float  #: wall time of the batch


def _all_finite(t: torch.Tensor) -> bool:
    """``bool(torch.isfinite(t).all())``; in NumPy for a CPU tensor (a per-step check: ~2 us, not ~7)."""
    if t.device.type == "cpu" and t.dtype in (torch.float64, torch.float32):
        return bool(np.isfinite(t.detach().numpy()).all())
    return bool(torch.isfinite(t).all())


def td_error(cost: torch.Tensor, next_value: torch.Tensor, q_value: torch.Tensor,
             gamma: float) -> torch.Tensor:
    """TD error of (12) / (14): delta = L(s, a) + gamma V(s+) - Q(s, a), elementwise."""
    return cost + gamma * next_value - q_value


def p_step_targets(costs: torch.Tensor, values: torch.Tensor, gamma: float, p: int) -> torch.Tensor:
    """The p-step V-targets (26) of one batch, for every start that has p successors.

    Parameters
    ----------
    costs : torch.Tensor
        (A, b) stage costs L(s_j, a_j) of the batch.
    values : torch.Tensor
        (A, b) V_theta_bar(s_j) at the visited states.
    gamma : float
        Discount factor.
    p : int
        Steps before bootstrapping, 1 <= p < b.

    Returns
    -------
    torch.Tensor
        (A, b - p): entry i is V_t(s_i) = sum_{l<p} gamma^l L_{i+l} + gamma^p V(s_{i+p}).
    """
    b = costs.shape[1]
    if not 1 <= p < b:
        raise ValueError(f"p must satisfy 1 <= p < batch length {b}; got {p}")
    disc = gamma ** torch.arange(p, dtype=costs.dtype, device=costs.device)
    windows = costs[:, : b - 1].unfold(1, p, 1)  # (A, b - p, p), window i = L_i .. L_{i+p-1}
    return windows @ disc + gamma**p * values[:, p:]


def gauss_newton_step(grads: torch.Tensor, deltas: torch.Tensor, regularisation: float = 1e-6) -> torch.Tensor:
    """The Gauss-Newton (least-squares) direction of a batch, (sum g g' + lambda I)^-1 sum delta g.

    With ``update="gauss-newton"`` the trainer sets theta_tilde = theta + alpha d
    at the batch boundary, d this direction: the regularised least-squares fit
    of the TD errors by the Q gradients (what mpcrl calls second-order LSTD
    Q-learning with an approximate Hessian). The paper prints only the
    first-order (14).

    Parameters
    ----------
    grads : torch.Tensor
        (A, b, p) g_k = grad_theta Q_theta(s_k, a_k) of each step of the batch.
    deltas : torch.Tensor
        (A, b) TD errors delta_k.
    regularisation : float
        Relative Tikhonov term: lambda = regularisation * trace(sum g g') / p per
        row (a fraction of the mean eigenvalue), so it does not depend on the
        scale of Q. A row whose lambda is 0 gets the minimum-norm solution.

    Returns
    -------
    torch.Tensor
        (A, p) directions d.
    """
    if grads.dim() != 3 or deltas.shape != grads.shape[:2]:
        raise ValueError(f"grads must be (A, b, p) and deltas (A, b); got {tuple(grads.shape)}, {tuple(deltas.shape)}")
    p = grads.shape[-1]
    h = grads.transpose(1, 2) @ grads  # (A, p, p)
    rhs = (deltas[:, :, None] * grads).sum(1)  # (A, p)
    lam = regularisation * h.diagonal(dim1=1, dim2=2).sum(1) / p
    h = h + lam[:, None, None] * torch.eye(p, dtype=h.dtype, device=h.device)
    driver = "gelsd" if h.device.type == "cpu" else None
    return torch.linalg.lstsq(h, rhs[:, :, None], driver=driver).solution[:, :, 0]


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


def _agent_seed(spec: AgentSpec) -> int:
    """A seed that depends only on the agent (its explorer and seed), not on its neighbours."""
    key = f"{spec.explore}/{spec.seed}" + (f"/{spec.sigma!r}" if spec.sweep else "")
    return zlib.crc32(key.encode()) ^ (spec.seed * 0x9E3779B1 & 0xFFFFFFFF)


class LockstepQLearning:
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

    def __init__(self, task: Any, agents: Sequence[AgentSpec], alpha: float, batch_length: int,
                 p: int, max_samples: int = 5000,
                 update: Literal["step", "batch", "gauss-newton"] = "step",
                 weighting: Literal["exp", "inverse"] = "exp",
                 noise_scale: Literal["absolute", "normalised"] = "absolute",
                 beta_a: float = 1.0, omega: float = 0.0,
                 variance_states: Literal["batch_start", "previous_batch"] = "batch_start",
                 saturation: Literal["componentwise", "norm", "max"] = "componentwise",
                 optimizer: str | Callable[[list[torch.Tensor]], torch.optim.Optimizer] = "sgd",
                 lr_scheduler: Callable[[torch.optim.Optimizer], Any] | None = None,
                 project_bounds: bool = False, gn_regularisation: float = 1e-6) -> None:
        if not agents:
            raise ValueError("agents must not be empty")
        if not 1 <= p < batch_length:
            raise ValueError(f"p must satisfy 1 <= p < batch_length ({batch_length}); got {p}")
        if update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}; got {update!r}")
        if variance_states not in ("batch_start", "previous_batch"):
            raise ValueError(f"variance_states must be 'batch_start' or 'previous_batch'; got {variance_states!r}")
        if noise_scale not in ("absolute", "normalised"):
            raise ValueError(f"noise_scale must be 'absolute' or 'normalised'; got {noise_scale!r}")
        if saturation not in SATURATIONS:
            raise ValueError(f"saturation must be one of {SATURATIONS}; got {saturation!r}")
        if not (callable(optimizer) or optimizer in OPTIMIZERS):
            raise ValueError(f"optimizer must be one of {OPTIMIZERS} or a callable; got {optimizer!r}")
        if lr_scheduler is not None and not callable(lr_scheduler):
            raise TypeError(f"lr_scheduler must be None or a callable optimizer -> scheduler; got {lr_scheduler!r}")
        if not (math.isfinite(gn_regularisation) and gn_regularisation >= 0):
            raise ValueError(f"gn_regularisation must be finite and >= 0; got {gn_regularisation}")
        _keep_freed_memory()
        self.task, self.mpc = task, task.mpc
        self.agents = list(agents)
        self.alpha, self.b, self.p = float(alpha), int(batch_length), int(p)
        self.update, self.variance_states = update, variance_states
        self.saturation, self.project_bounds = saturation, bool(project_bounds)
        self.gn_regularisation = float(gn_regularisation)
        self.gamma = float(task.gamma)
        A = len(self.agents)
        theta0 = self.mpc.theta.detach()
        dtype, device = theta0.dtype, theta0.device
        low, high = task.theta_bounds()
        s_low, s_high = task.state_bounds()
        scale = None if noise_scale == "absolute" else ((high - low) / 2).to(theta0)
        self.generators = [torch.Generator(device=device).manual_seed(_agent_seed(a)) for a in self.agents]
        self.groups: dict[tuple[str, float], tuple[Any, torch.Tensor]] = {}
        self._action_noise: dict[tuple[str, float], torch.Tensor] = {}  # a batch's normals per action group
        self.datasets: dict[int, IDWVariance] = {}
        for name, sigma in dict.fromkeys((a.explore, a.sigma) for a in self.agents):
            rows = [i for i, a in enumerate(self.agents) if (a.explore, a.sigma) == (name, sigma)]
            datasets = []
            if name.startswith("variance"):
                for i in rows:
                    self.datasets[i] = IDWVariance(torch.cat([low, s_low]), torch.cat([high, s_high]),
                                                   weighting=weighting, max_samples=max_samples,
                                                   dtype=dtype, device=device)
                    datasets.append(self.datasets[i])
            explorer = make_explorer(name, sigma, action_low=task.action_low,
                                     action_high=task.action_high, scale=scale,
                                     value=lambda s, th: self.mpc.value(s, theta=th),
                                     datasets=datasets, beta_a=beta_a, omega=omega,
                                     saturation=saturation)
            self.groups[(name, sigma)] = (explorer, torch.tensor(rows, dtype=torch.long, device=device))
        self.theta = theta0.expand(A, -1).clone()
        self._theta_tilde = self.theta.clone()  # the leaf the optimiser owns, updated in place
        self._bounds = (low.to(theta0), high.to(theta0))
        self.optimizer = self._make_optimizer(optimizer)
        self.lr_scheduler = lr_scheduler(self.optimizer) if lr_scheduler is not None else None
        self.theta_bar = self.theta.clone()
        self.state = task.initial_state(A).to(theta0)
        self.global_step = 0
        self.batch = 0
        self.exploration_cost = torch.zeros(A, dtype=dtype, device=device)
        self.history: list[dict[str, torch.Tensor]] = []  # per batch: states, actions (float32)
        self.previous_states = self.state[:, None, :].clone()  # (A, K, n) for variance_states
        self._prepared = self._reusable = None  # the batch's FixedThetaMPC, and the last whole batch's

    @property
    def theta_tilde(self) -> torch.Tensor:
        """(A, p) learning parameters theta_tilde, the tensor the optimiser updates in place."""
        return self._theta_tilde

    @theta_tilde.setter
    def theta_tilde(self, value: torch.Tensor) -> None:
        with torch.no_grad():
            self._theta_tilde.copy_(value)

    def _make_optimizer(self, optimizer) -> torch.optim.Optimizer:
        params = [self._theta_tilde]
        if callable(optimizer):
            opt = optimizer(params)
            if not isinstance(opt, torch.optim.Optimizer):
                raise TypeError(f"optimizer factory must return a torch.optim.Optimizer; got {type(opt)}")
            owned = [q for group in opt.param_groups for q in group["params"]]
            if len(owned) != 1 or owned[0] is not self._theta_tilde:
                raise ValueError("optimizer factory must optimise exactly the list of parameters it is given")
            return opt
        if optimizer == "sgd":
            return torch.optim.SGD(params, lr=self.alpha)
        if optimizer == "momentum":
            return torch.optim.SGD(params, lr=self.alpha, momentum=0.9)
        return torch.optim.Adam(params, lr=self.alpha)

    def _optimizer_step(self, loss_grad: torch.Tensor) -> None:
        """One optimiser step on theta_tilde, given the gradient (A, p) of its loss."""
        group = self.optimizer.param_groups[0]
        if (type(self.optimizer) is torch.optim.SGD and len(self.optimizer.param_groups) == 1
                and not (group["momentum"] or group["weight_decay"] or group["maximize"])):
            with torch.no_grad():  # what SGD.step does here (param += -lr grad), without its per-call overhead
                self._theta_tilde.add_(loss_grad, alpha=-group["lr"])
        else:
            self._theta_tilde.grad = loss_grad.detach().clone()
            self.optimizer.step()
            self._theta_tilde.grad = None
        if self.project_bounds:
            with torch.no_grad():
                self._theta_tilde.copy_(torch.maximum(torch.minimum(self._theta_tilde, self._bounds[1]),
                                                      self._bounds[0]))

    def _optim_state(self) -> dict[str, Any]:
        """Deep copies of the optimiser's (and scheduler's) state."""
        return copy.deepcopy({"optimizer": self.optimizer.state_dict(),
                              "lr_scheduler": None if self.lr_scheduler is None
                              else self.lr_scheduler.state_dict()})

    def _load_optim_state(self, st: dict[str, Any]) -> None:
        st = copy.deepcopy(st)
        self.optimizer.load_state_dict(st["optimizer"])
        if self.lr_scheduler is not None and st.get("lr_scheduler") is not None:
            self.lr_scheduler.load_state_dict(st["lr_scheduler"])

    # ---------------------------------------------------------------- batch
    def run_batch(self) -> BatchLog:
        """One batch of Algorithm 1 (lines 4-17 for b consecutive steps).

        Raises
        ------
        TrainingError
            If an MPC solve fails (after the MPC's retry) or theta_tilde stops
            being finite; the trainer is then back at the state of the batch start.
        """
        snapshot = {k: getattr(self, k).clone() for k in ("theta", "theta_tilde", "theta_bar", "state")}
        optim = self._optim_state()
        rng = [g.get_state() for g in self.generators]
        try:
            with one_thread():  # small kernels: torch's thread pool only costs here (benchmarks/README.md)
                return self._run_batch()
        except TrainingError:
            for k, v in snapshot.items():
                setattr(self, k, v)
            self._load_optim_state(optim)
            for g, st in zip(self.generators, rng):
                g.set_state(st)
            raise

    def _run_batch(self) -> BatchLog:
        t0 = time.perf_counter()
        A, b, mpc, task = len(self.agents), self.b, self.mpc, self.task
        # lines 4-7: theta <- theta_tilde, perturb to theta_bar
        self.theta = self.theta_tilde.clone()
        if not task.continuing:
            self.state = task.initial_state(A).to(self.theta)
        try:
            self.theta_bar = self._perturb(self.theta, self.state)
            with torch.no_grad():
                sol = mpc(self.state, theta=self.theta_bar)
        except MPCSolveError as err:
            self._fail(err, err.rows, self.state, 0)
        greedy, v_bar = sol.action, sol.value
        prepared, self._reusable = self._reusable, None  # from the last batch that ran to its end
        self._prepared = None
        if mpc.structured:  # theta_bar is fixed for the batch (and theta_tilde too unless update == "step")
            rows = torch.cat([self.theta_bar, self.theta_tilde, self.theta_tilde])
            if mpc.cost_affine and prepared is not None:
                # the same MPC and 3A rows; an affine cost: the last batch's Jacobian holds, its
                # factorisations too where the weights did not move (the LQR task: 3 ms -> 30 us)
                prepared.update(rows)
                self._prepared = prepared
            else:
                self._prepared = mpc.at(rows)
        # the batch's records, one entry per step (stacked to (A, b, ...) after the loop)
        states, actions, costs, values, tds, grads = [], [], [], [], [], []  # grads: grad_theta Q
        s = self.state
        for j in range(b):
            a = self._act(greedy, j)  # line 9 (with action noise (15) where chosen)
            s_next = task.step(s, a)
            cost = task.stage_cost(s, a)
            states.append(s), actions.append(a), costs.append(cost), values.append(v_bar)
            last = j == b - 1
            try:  # pi_theta_bar(s+), V_theta_bar(s+), V_theta_tilde(s+) and Q_theta_tilde(s, a) with its gradient
                nxt_action, nxt_value, v_tilde_next, q, grad_q = self._step_values(s, a, s_next, last)
            except MPCSolveError as err:
                self._fail(err, err.rows, s, j)
            delta = td_error(cost, v_tilde_next, q, self.gamma)
            if self.update == "step":
                # gradient of the semi-gradient loss -(delta.detach() Q).sum(), one row per agent;
                # an SGD step of size alpha on it is (14)
                loss_grad = -delta[:, None] * grad_q
                # a non-finite gradient makes theta_tilde non-finite (checked next), unless the
                # projection onto the bounds clips it: then it is checked itself
                if self.project_bounds and not _all_finite(loss_grad):
                    self._fail(None, torch.nonzero(~torch.isfinite(loss_grad).all(1)).flatten().tolist(), s, j)
                self._optimizer_step(loss_grad)
                self._check_finite(s, j)
            tds.append(delta), grads.append(grad_q)
            if not last:
                greedy, v_bar = nxt_action, nxt_value
            s = s_next
        states, actions, grads = torch.stack(states, 1), torch.stack(actions, 1), torch.stack(grads, 1)
        costs, values, tds = torch.stack(costs, 1), torch.stack(values, 1), torch.stack(tds, 1)
        if self.update != "step":  # the per-step gradients of (14), checked once for the batch
            bad = ~torch.isfinite(tds[:, :, None] * grads).all(2)  # (A, b)
            if bad.any():
                j = int(torch.nonzero(bad.any(0))[0])
                self._fail(None, torch.nonzero(bad[:, j]).flatten().tolist(), states[:, j], j)
        if self.update == "batch":  # batch mean of the gradients of (14), one step
            self._optimizer_step(-(tds[:, :, None] * grads).sum(1) / b)
        elif self.update == "gauss-newton":
            self._optimizer_step(-gauss_newton_step(grads, tds, self.gn_regularisation))
        if self.update != "step":
            self._check_finite(s, b - 1)
        if self.lr_scheduler is not None:
            self.lr_scheduler.step()
        self.last_td, self.last_grad_q = tds, grads
        self.state = s
        self.global_step += b
        self.exploration_cost += costs.sum(1)
        var_mean, var_std, n_points = self._collect_targets(states, costs, values)
        self.history.append({"states": states.float(), "actions": actions.float()})
        self.previous_states = states
        self.batch += 1
        self._reusable = self._prepared  # only a batch that ran to its end hands its solver on
        return BatchLog(
            batch=self.batch - 1, global_step=self.global_step, cost=costs.sum(1),
            update_norm=(self.theta_tilde - self.theta).norm(dim=1),
            perturbation_norm=(self.theta_bar - self.theta).norm(dim=1),
            td_mean=tds.mean(1), td_abs=tds.abs().mean(1), variance_mean=var_mean,
            variance_std=var_std, n_points=n_points, theta=self.theta_tilde.clone(),
            state_mean=states.mean(1), action_mean=actions.mean(1),
            seconds=time.perf_counter() - t0,
        )

    def _step_values(self, s, a, s_next, last):
        """The MPC solves of one step of Algorithm 1 for all agents.

        Returns pi_theta_bar(s+) and V_theta_bar(s+) (the next step's action and the value
        stored for the targets (26)), V_theta_tilde(s+) and Q_theta_tilde(s, a) for (14),
        and grad_theta Q_theta_tilde(s, a) (A, p), exact by the envelope theorem. With the
        structured native backend all rows are one solve of a :class:`FixedThetaMPC` made
        at the batch start (theta_bar is fixed for the batch, and so is theta_tilde unless
        ``update == "step"``, where only the offsets that move with theta are redone).
        """
        A, mpc = len(self.agents), self.mpc
        if self._prepared is None:
            with torch.no_grad():
                rows = self.theta_tilde if last else torch.cat([self.theta_bar, self.theta_tilde])
                nxt = mpc(s_next if last else torch.cat([s_next, s_next]), theta=rows)
            theta_q = self.theta_tilde.detach().requires_grad_(True)
            q = mpc.q_value(s, a, theta=theta_q)
            (grad_q,) = torch.autograd.grad(q.sum(), theta_q)  # rows are independent: per-row gradients
            return nxt.action[:A], nxt.value[:A], nxt.value[-A:], q.detach(), grad_q
        fixed = self._fixed_rows(A)
        if self.update == "step":  # theta_tilde moved since the last step: new offsets, same factorisations
            self._prepared.update(torch.cat([self.theta_bar, self.theta_tilde, self.theta_tilde]),
                                  validate=False)
        value, u, grad = self._prepared.solve(torch.cat([s_next, s_next, s]), torch.cat([a, a, a]),
                                              fixed, theta_gradient=True, validate=False)
        return u[:A], *value.split(A), grad[2 * A:]

    def _fixed_rows(self, A: int) -> torch.Tensor:
        """Row mask [V rows (2A), Q rows (A)] of the step's joint solve."""
        if getattr(self, "_fixed_mask", None) is None or self._fixed_mask.shape[0] != 3 * A:
            self._fixed_mask = torch.arange(3 * A, device=self.theta.device) >= 2 * A
        return self._fixed_mask

    def _check_finite(self, s: torch.Tensor, j: int) -> None:
        if not _all_finite(self._theta_tilde):
            bad = ~torch.isfinite(self._theta_tilde).all(1)
            self._fail(None, torch.nonzero(bad).flatten().tolist(), s, j)

    def _fail(self, err: MPCSolveError | None, rows: list[int], s: torch.Tensor, j: int) -> None:
        A = len(self.agents)
        idx = sorted({r % A for r in rows})
        names = [self.agents[i].name for i in idx]
        states = "; ".join(f"{self.agents[i].name}: s = {s[i].tolist()}" for i in idx)
        what = f"MPC solve failed ({err})" if err is not None else "non-finite theta update"
        raise TrainingError(f"step {self.global_step + j} (batch {self.batch}): {what} for {names}; "
                            f"states: {states}", self.global_step + j, names) from err

    def _perturb(self, theta: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        theta_bar = theta.clone()
        where = state if self.variance_states == "batch_start" else self.previous_states
        for explorer, rows in self.groups.values():
            gens = [self.generators[i] for i in rows.tolist()]
            theta_bar[rows] = explorer.perturb(theta[rows], where[rows], gens, self.global_step)
        return theta_bar

    def _act(self, greedy: torch.Tensor, j: int) -> torch.Tensor:
        """Line 9 at step j of the batch: the greedy action, with action noise (15) where chosen
        (its normals drawn for the whole batch at j = 0, the same numbers as step by step)."""
        action = greedy
        for key, (explorer, rows) in self.groups.items():
            if explorer.name == "action":
                action = action.clone()
                gens = [self.generators[i] for i in rows.tolist()]
                if j == 0:
                    self._action_noise[key] = _gaussian_steps(self.b, greedy.shape[1:], gens, greedy)
                action[rows] = explorer.act(greedy[rows], gens, noise=self._action_noise[key][:, j])
        return action

    def _collect_targets(self, states, costs, values):
        """Variance statistics of the batch, then its p-step targets (26) into D (lines 10-14)."""
        A = len(self.agents)
        nan = torch.full((A,), math.nan, dtype=costs.dtype)
        var_mean, var_std, n_points = nan.clone(), nan.clone(), torch.zeros(A, dtype=torch.long)
        if not self.datasets:
            return var_mean, var_std, n_points
        targets = p_step_targets(costs, values, self.gamma, self.p)
        for i, ds in self.datasets.items():
            eta = torch.cat([self.theta_bar[i].expand(self.b, -1), states[i]], dim=1)
            if ds.n_points:
                with torch.no_grad():
                    r2 = ds(eta, values[i])
                var_mean[i], var_std[i] = r2.mean(), r2.std()
            ds.add(eta[: self.b - self.p], targets[i])
            n_points[i] = ds.n_points
        return var_mean, var_std, n_points

    # ----------------------------------------------------------- evaluation
    def exploit(self, steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Run each agent's learned theta greedily from the task's initial state.

        Returns
        -------
        cost : torch.Tensor
            (A,) summed stage cost over ``steps``.
        states : torch.Tensor
            (A, steps + 1, n).
        actions : torch.Tensor
            (A, steps, m).
        """
        A = len(self.agents)
        s = self.task.initial_state(A).to(self.theta)
        theta = self.theta_tilde
        states, actions = [s], []
        cost = torch.zeros(A, dtype=s.dtype, device=s.device)
        with torch.no_grad(), one_thread():
            for _ in range(steps):
                a = self.mpc(s, theta=theta).action
                cost += self.task.stage_cost(s, a)
                s = self.task.step(s, a)
                states.append(s)
                actions.append(a)
        return cost, torch.stack(states, 1), torch.stack(actions, 1)

    # --------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly: parameters, state, RNGs, data sets, optimiser.

        The tensors are copies: training on after this call does not change them.
        """
        return {
            "theta": self.theta, "theta_tilde": self.theta_tilde.detach().clone(), "theta_bar": self.theta_bar,
            "state": self.state, "global_step": self.global_step, "batch": self.batch,
            "exploration_cost": self.exploration_cost, "previous_states": self.previous_states,
            "generators": [g.get_state() for g in self.generators],
            "datasets": {i: {k: v.clone() for k, v in ds.state_dict().items()}  # buffers change in place
                         for i, ds in self.datasets.items()},
            "history": list(self.history), "agents": [dataclasses.asdict(a) for a in self.agents],
            "solver_stats": dict(self.mpc.solver_stats),
            "optim": self._optim_state(),
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; the agents must be the same."""
        if sd["agents"] != [dataclasses.asdict(a) for a in self.agents]:
            raise ValueError("checkpoint agents differ from this trainer's agents")
        for key in ("theta", "theta_tilde", "theta_bar", "state", "exploration_cost", "previous_states"):
            setattr(self, key, sd[key].clone())
        self.global_step, self.batch = int(sd["global_step"]), int(sd["batch"])
        for g, st in zip(self.generators, sd["generators"]):
            g.set_state(st)
        for i, ds in self.datasets.items():
            ds.load_state_dict(sd["datasets"][i])
        self.history = list(sd["history"])
        self._reusable = None  # the next batch forms its solver anew, as a fresh trainer would
        self.mpc.solver_stats.update(sd["solver_stats"])
        if "optim" in sd:
            self._load_optim_state(sd["optim"])

    @property
    def explorers(self) -> dict[tuple[str, float], Any]:
        """(explorer name, sigma) -> explorer object."""
        return {key: ex for key, (ex, _) in self.groups.items()}

