"""The LQR task of section VI-A, eqs. (32)-(36).

True system (32)-(33), a discrete linear system::

    s_{k+1} = A s_k + B a_k,
    A = kappa [[cos b, sin b], [sin b, cos b]],  B = diag(1.1, 0.9),

with kappa = 0.95 and b = 22 deg. Baseline (RL) stage cost (34)::

    L(s, a) = 1/2 ||s - s_ref||^2 + 1/2 ||a - a_ref||^2,   s_ref = [0.1, 0.1].

Prediction model (35): the same form with b_hat = 20 deg and B0 = I. The
parameterised MPC scheme (36)::

    V_theta(s) = min V0 + gamma^N ||x_N - x_ref||_P^2
                 + sum_{k<N} gamma^k ||[x_k - x_ref; u_k - u_ref]||^2
    s.t. x_{k+1} = A0 x_k + B0 u_k,  x_0 = s,

with theta = {x_ref, u_ref, V0}, N = 10, gamma = 0.99, alpha = 0.1, batches
of 200 steps, 5000 steps in all (25 batches), one continuing task.

Choices the paper leaves open, and what this module does
--------------------------------------------------------
* **Form of A.** The printed symmetric form kappa*[[cos, sin], [sin, cos]]
  (eigenvalues 1.237 and 0.525, open-loop unstable), not the rotation
  [[c, s], [-s, c]]: only the printed form reproduces Table I (with it,
  Gaussian action noise sigma = 0.1 costs about 130 over 5000 steps, paper
  132.66; the rotation form does not reproduce it).
* **a_ref** ("found accordingly"): the input that makes s_ref an equilibrium
  of the *true* system, a_ref = B^{-1} (I - A) s_ref = [-0.02152, -0.02630].
* **Initial state.** s0 = 0 (``Config.initial_state``), one continuing run;
  optional Gaussian noise of std ``Config.initial_state_noise`` (default 0).
* **theta0.** x_ref = s_ref, u_ref = B0^{-1} (I - A0) s_ref (the equilibrium
  input of the *model*, [-0.02176, -0.02176]), V0 = 0. From s0 = 0 this gives
  the 20-step exploitation cost 0.0208 (paper 0.020-0.021).
* **Terminal weight P.** The DARE solution of (A0, B0, Q = I, R = I), the
  weights of (36), not re-solved when theta changes.
* **Scale of the MPC cost.** ``Config.stage_cost_scale`` multiplies both the
  stage weight I_4 and P. 1.0 is (36) as printed (unit weights); 0.5 puts the
  MPC cost on the scale of L (whose weights are 1/2): with 1.0, Q_theta has
  twice the true curvature (and V0 drifts).
* **Input bounds.** None in the paper: ``action_low``/``action_high`` are
  tensors of -inf/+inf (so ``torch.clamp`` is a no-op) and the MPC is built
  with ``u_min = u_max = None``.
* **IDW scaling (18).** States: s_ref +- ``Config.state_radius`` (0.5), i.e.
  [-0.4, 0.6]^2. Under Gaussian action noise (sigma 0.1) with theta0 a
  2000-step run visits s in about [-0.34, 0.46] x [-0.21, 0.43] (std about
  0.1), so the box holds the trajectories with a margin. Parameters:
  theta0 +- max(0.5, |theta0|) elementwise.
* **Learnable model** (``Config.learn_model``, not in the paper): theta =
  [x_ref, u_ref, V0, A (4, row-major), B (4), c (2)] started from A0, B0 and
  c = 0, the model entering (36b) as ``MPC(..., model=...)``; P stays the DARE
  solution of (A0, B0). The IDW box of the model entries is theta0 +-
  max(0.5, |theta0|) as for the others.
* **Episode attributes.** The task is continuing: ``episode_length`` is the
  batch length (200) and the state is not reset at batch boundaries.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
import torch

from torch_mpcrl.envs._common import (
    _check_batch,
    _check_pair,
    _check_types,
    _initial_state,
    _task_defaults,
    _theta_bounds,
)
from torch_mpcrl.mpc import MPC, LinearModel, QuadraticCost
from torch_mpcrl.task import TaskDefaults

__all__ = ["Config", "LQR", "symmetric_matrix"]


@dataclass
class Config:
    """Settings of the LQR task; defaults are the paper's (section VI-A)."""

    kappa: float = 0.95
    """Scale kappa of A in (33) and of A0 in (35)."""
    beta_deg: float = 22.0
    """Angle beta of the true A in (33), degrees."""
    beta_hat_deg: float = 20.0
    """Angle beta_hat of the model A0 in (35), degrees."""
    b_diag: tuple[float, float] = (1.1, 0.9)
    """Diagonal of the true input matrix B in (33)."""
    b0_diag: tuple[float, float] = (1.0, 1.0)
    """Diagonal of the model input matrix B0 in (35)."""
    state_ref: tuple[float, float] = (0.1, 0.1)
    """s_ref of the stage cost (34)."""
    gamma: float = 0.99
    """Discount factor gamma."""
    horizon: int = 10
    """MPC prediction horizon N of (36)."""
    stage_cost_scale: float = 1.0
    """Multiplies the MPC stage weight I_4 and P; 1.0 = (36) as printed, 0.5 = the scale of L."""
    initial_state: tuple[float, float] = (0.0, 0.0)
    """s0 of the continuing run."""
    initial_state_noise: float = 0.0
    """Std of Gaussian noise added to s0 by ``initial_state`` (0 = deterministic)."""
    batch_length: int = 200
    """Steps per Q-learning batch (the task is continuing)."""
    total_batches: int = 25
    """Number of batches (25 x 200 = 5000 steps)."""
    exploitation_steps: int = 20
    """Steps of the exploitation run of Table I."""
    q_update: str = "step"
    """theta~ update of (14): "step" (literal, every step) or "batch" (mean increment per batch)."""
    alpha: float = 0.1
    """Q-learning rate alpha."""
    p_step: int = 10
    """p of the p-step V targets (26) of the IDW data set."""
    idw_max_points: int = 5000
    """M_max, the most points kept in the IDW data set (27)."""
    action_noise_std: float = 0.1
    """Best sigma of Gaussian action noise in Table I."""
    parameter_noise_std: float = 0.1
    """Best sigma of Gaussian parameter noise (and variance-based) in Table I."""
    state_radius: float = 0.5
    """Half-width of the IDW state box (18) around s_ref."""
    learn_model: bool = False
    """theta also holds the prediction model (35): the entries of A0 and B0 (row-major) and
    an affine term c (started at 0), x+ = A(theta) x + B(theta) u + c(theta); p = 15."""

    def __post_init__(self) -> None:
        _check_types(self)
        for name in ("b_diag", "b0_diag", "state_ref", "initial_state"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 2:
                raise ValueError(f"{name} must have 2 entries; got {len(value)}")
            setattr(self, name, value)
        if any(b == 0.0 for b in self.b_diag + self.b0_diag):
            raise ValueError(f"b_diag and b0_diag must be nonzero; got {self.b_diag}, {self.b0_diag}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1]; got {self.gamma}")
        for name in ("horizon", "batch_length", "total_batches", "exploitation_steps", "p_step", "idw_max_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer; got {getattr(self, name)}")
        if not (math.isfinite(self.stage_cost_scale) and self.stage_cost_scale > 0.0):
            raise ValueError(f"stage_cost_scale must be a finite number > 0; got {self.stage_cost_scale}")
        if self.initial_state_noise < 0.0 or self.state_radius <= 0.0:
            raise ValueError(
                "initial_state_noise must be >= 0 and state_radius > 0; "
                f"got {self.initial_state_noise}, {self.state_radius}"
            )


def symmetric_matrix(kappa: float, beta_deg: float) -> np.ndarray:
    """The matrix kappa * [[cos b, sin b], [sin b, cos b]] of (33) and (35).

    Parameters
    ----------
    kappa : float
        Scale.
    beta_deg : float
        Angle b in degrees.

    Returns
    -------
    numpy.ndarray, shape (2, 2)
        Symmetric, eigenvalues kappa (cos b + sin b) and kappa (cos b - sin b).
    """
    b = math.radians(beta_deg)
    c, s = math.cos(b), math.sin(b)
    return kappa * np.array([[c, s], [s, c]])


class LQR:
    """The LQR task (32)-(36), batched in torch.

    Parameters
    ----------
    config : Config, optional
        Task settings; ``Config()`` (the paper's) if omitted.

    Attributes
    ----------
    name : str
        ``"lqr"``.
    n_state, n_action : int
        2 and 2.
    gamma, horizon, alpha, p_step : float, int, float, int
        From ``config``.
    dt : None
        The system is discrete-time.
    episode_length : int
        The batch length (200); the task is continuing (``continuing = True``).
    exploitation_steps, total_batches : int
        20 and 25.
    action_low, action_high : torch.Tensor, shape (2,)
        -inf and +inf: the paper bounds no input.
    theta0 : torch.Tensor, shape (p,)
        [x_ref (2), u_ref (2), V0] (p = 5), then A0, B0 and c = 0 with
        ``config.learn_model`` (p = 15); see the module docstring.
    theta_names : list of str
        ``["x_ref_0", "x_ref_1", "u_ref_0", "u_ref_1", "V0"]`` (and ``A_ij``, ``B_ij``, ``c_i``).

    Examples
    --------
    >>> task = LQR()
    >>> s = task.initial_state(4)                       # (4, 2), zeros
    >>> s1 = task.step(s, torch.zeros(4, 2))            # (4, 2)
    >>> task.stage_cost(s, torch.zeros(4, 2)).shape
    torch.Size([4])
    """

    name = "lqr"
    n_state = 2
    n_action = 2
    continuing = True
    dt = None
    config_class = Config

    def __init__(self, config: Config | None = None) -> None:
        self.config = Config() if config is None else config
        cfg = self.config
        self.gamma = float(cfg.gamma)
        self.horizon = int(cfg.horizon)
        self.batch_length = int(cfg.batch_length)
        self.episode_length = self.batch_length
        self.exploitation_steps = int(cfg.exploitation_steps)
        self.total_batches = int(cfg.total_batches)
        self.alpha = float(cfg.alpha)
        self.p_step = int(cfg.p_step)
        self.idw_max_points = int(cfg.idw_max_points)
        self.action_low = torch.full((2,), -math.inf, dtype=torch.float64)
        self.action_high = torch.full((2,), math.inf, dtype=torch.float64)

        self._A = symmetric_matrix(cfg.kappa, cfg.beta_deg)
        self._B = np.diag(cfg.b_diag)
        self._A0 = symmetric_matrix(cfg.kappa, cfg.beta_hat_deg)
        self._B0 = np.diag(cfg.b0_diag)
        s_ref = np.array(cfg.state_ref)
        self._s_ref = s_ref
        self._a_ref = np.linalg.solve(self._B, (np.eye(2) - self._A) @ s_ref)
        u_ref0 = np.linalg.solve(self._B0, (np.eye(2) - self._A0) @ s_ref)
        self._P = cfg.stage_cost_scale * scipy.linalg.solve_discrete_are(self._A0, self._B0, np.eye(2), np.eye(2))

        theta0: list[Any] = [s_ref, u_ref0, [0.0]]
        self.theta_names = ["x_ref_0", "x_ref_1", "u_ref_0", "u_ref_1", "V0"]
        if cfg.learn_model:
            theta0 += [self._A0.reshape(-1), self._B0.reshape(-1), np.zeros(2)]
            self.theta_names += (
                [f"A_{i}{j}" for i in range(2) for j in range(2)]
                + [f"B_{i}{j}" for i in range(2) for j in range(2)]
                + ["c_0", "c_1"]
            )
        self.theta0 = torch.tensor(np.concatenate(theta0), dtype=torch.float64)

    state_names = ["s0", "s1"]
    """Labels of the state entries (figures)."""

    @property
    def defaults(self) -> TaskDefaults:
        """The training defaults of ``config`` (the paper's), as a :class:`~torch_mpcrl.TaskDefaults`."""
        return _task_defaults(self.config)

    # ------------------------------------------------------------------ true system
    def true_model(self) -> tuple[np.ndarray, np.ndarray]:
        """The true (A, B) of (33).

        Returns
        -------
        A : numpy.ndarray, shape (2, 2)
        B : numpy.ndarray, shape (2, 2)
        """
        return self._A.copy(), self._B.copy()

    @property
    def state_ref(self) -> torch.Tensor:
        """s_ref of (34), shape (2,), float64."""
        return torch.tensor(self._s_ref, dtype=torch.float64)

    @property
    def action_ref(self) -> torch.Tensor:
        """a_ref = B^{-1} (I - A) s_ref of (34), shape (2,), float64."""
        return torch.tensor(self._a_ref, dtype=torch.float64)

    def initial_state(
        self, batch_size: int, generator: torch.Generator | None = None, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """Initial states s0 (``Config.initial_state``, default 0), plus optional noise.

        Parameters
        ----------
        batch_size : int
            Number of rows B.
        generator : torch.Generator, optional
            Source of the Gaussian noise of std ``config.initial_state_noise``.
        device : torch.device or str, optional
            Device of the result; the generator's device if omitted, else CPU.

        Returns
        -------
        torch.Tensor, shape (B, 2), float64

        Raises
        ------
        ValueError
            If ``batch_size`` is not a positive integer.
        """
        cfg = self.config
        return _initial_state(cfg.initial_state, cfg.initial_state_noise, batch_size, generator, device)

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """One step of the true system (32): s' = A s + B a.

        Parameters
        ----------
        state : torch.Tensor, shape (B, 2)
        action : torch.Tensor, shape (B, 2)
            Not clipped (the task has no input bounds).

        Returns
        -------
        torch.Tensor, shape (B, 2)

        Raises
        ------
        ValueError
            If a shape is not (B, 2) or the batch sizes differ.
        """
        _check_pair(state, action, 2, 2)
        _, At, Bt, *_ = self._tensors(state)
        return torch.addmm(state @ At, action.to(state.dtype), Bt)

    def stage_cost(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Baseline stage cost L of (34).

        L(s, a) = 1/2 ||s - s_ref||^2 + 1/2 ||a - a_ref||^2.

        Parameters
        ----------
        state : torch.Tensor, shape (B, 2)
        action : torch.Tensor, shape (B, 2)

        Returns
        -------
        torch.Tensor, shape (B,)

        Raises
        ------
        ValueError
            If a shape is not (B, 2) or the batch sizes differ.
        """
        _check_pair(state, action, 2, 2)
        _, _, _, s_ref, a_ref, refs = self._tensors(state)
        if state.device.type == "cpu" and not (state.requires_grad or action.requires_grad):
            # numpy: the same arithmetic (equal to the bit), without torch's per-operation overhead
            x, u, (xr, ur) = state.numpy(), action.numpy(), refs
            return torch.from_numpy(0.5 * ((x - xr) ** 2).sum(-1) + 0.5 * ((u - ur) ** 2).sum(-1))
        return 0.5 * ((state - s_ref) ** 2).sum(-1) + 0.5 * ((action - a_ref) ** 2).sum(-1)

    def _tensors(self, like: torch.Tensor) -> tuple:
        """A', B', s_ref, a_ref as tensors on ``like``'s dtype and device (made once), and (s_ref, a_ref)
        as NumPy arrays on the CPU (else None)."""
        key = (like.dtype, like.device)
        cached = getattr(self, "_tensor_cache", None)
        if cached is None or cached[0] != key:
            t = lambda a: torch.as_tensor(a, dtype=like.dtype, device=like.device)  # noqa: E731
            s_ref, a_ref = t(self._s_ref), t(self._a_ref)
            cpu = like.device.type == "cpu"  # and their NumPy views there, for stage_cost
            self._tensor_cache = (
                key,
                t(self._A).T.contiguous(),
                t(self._B).T.contiguous(),
                s_ref,
                a_ref,
                (s_ref.numpy(), a_ref.numpy()) if cpu else None,
            )
        return self._tensor_cache

    # ------------------------------------------------------------------ MPC ingredients
    def prediction_model(self) -> tuple[np.ndarray, np.ndarray]:
        """The MPC prediction model (A0, B0) of (35).

        Returns
        -------
        A0 : numpy.ndarray, shape (2, 2)
            kappa [[cos b_hat, sin b_hat], [sin b_hat, cos b_hat]], b_hat = 20 deg.
        B0 : numpy.ndarray, shape (2, 2)
            The identity.
        """
        return self._A0.copy(), self._B0.copy()

    def terminal_weight(self) -> np.ndarray:
        """Terminal weight P of (36a).

        Returns
        -------
        numpy.ndarray, shape (2, 2)
            ``stage_cost_scale`` times the solution of the DARE of (A0, B0, Q = I, R = I).
        """
        return self._P.copy()

    def theta_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Parameter box of the IDW scaling (18): theta0 +- max(0.5, |theta0|).

        Returns
        -------
        low, high : torch.Tensor, shape (p,), float64
        """
        return _theta_bounds(self.theta0)

    def state_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """State box of the IDW scaling (18): s_ref +- ``config.state_radius``.

        Returns
        -------
        low, high : torch.Tensor, shape (2,), float64
        """
        s_ref = self.state_ref
        r = self.config.state_radius
        return s_ref - r, s_ref + r

    def cost(self, theta: torch.Tensor):
        """The MPC cost (36a) for a batch of parameter rows.

        Parameters
        ----------
        theta : torch.Tensor, shape (B, p)
            Rows [x_ref_0, x_ref_1, u_ref_0, u_ref_1, V0] (p = 5), followed by the
            model entries with ``config.learn_model`` (p = 15).

        Returns
        -------
        QuadraticCost
            ``stage_weight`` (B, 4, 4) = ``stage_cost_scale`` I_4,
            ``stage_ref`` (B, 4) = [x_ref; u_ref], ``terminal_weight`` (B, 2, 2) = P,
            ``terminal_ref`` (B, 2) = x_ref, ``constant`` (B,) = V0.
            Differentiable in ``theta``; on its device and dtype.

        Raises
        ------
        ValueError
            If ``theta`` is not (B, p).
        """
        _check_batch(theta, self.theta0.numel(), "theta")
        b = theta.shape[0]
        key = (theta.dtype, theta.device)
        if getattr(self, "_weights", (None,))[0] != key:  # made once per dtype and device
            kw: dict[str, Any] = dict(dtype=theta.dtype, device=theta.device)
            self._weights = (
                key,
                self.config.stage_cost_scale * torch.eye(4, **kw),
                torch.tensor(self._P, **kw),
            )  # a copy: Ray may unpickle _P read-only
        _, W, P = self._weights
        return QuadraticCost(
            stage_weight=W.expand(b, 4, 4),
            stage_ref=theta[:, :4],
            terminal_weight=P.expand(b, 2, 2),
            terminal_ref=theta[:, :2],
            constant=theta[:, 4],
        )

    @functools.cached_property
    def mpc(self):
        """The parametric MPC (36) as a ``torch_mpcrl.mpc.MPC`` (built once, cached)."""
        A0, B0 = self.prediction_model()
        return MPC(
            A0,
            B0,
            horizon=self.horizon,
            cost=self.cost,
            theta0=self.theta0,
            theta_names=self.theta_names,
            gamma=self.gamma,
            u_min=None,
            u_max=None,
            c=None,
            model=self.model if self.config.learn_model else None,
            cost_affine=True,
        )  # (36a): theta enters as x_ref, u_ref and V0

    def model(self, theta: torch.Tensor):
        """The learnable prediction model of ``config.learn_model``: A, B, c from theta[:, 5:15].

        Returns
        -------
        LinearModel
            ``A`` (B, 2, 2), ``B`` (B, 2, 2), ``c`` (B, 2), differentiable in ``theta``.
        """
        _check_batch(theta, 15, "theta")
        b = theta.shape[0]
        return LinearModel(theta[:, 5:9].reshape(b, 2, 2), theta[:, 9:13].reshape(b, 2, 2), theta[:, 13:15])

    def __repr__(self) -> str:
        return f"LQR({self.config!r})"
