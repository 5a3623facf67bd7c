"""The cart-pendulum task of section VI-B, eqs. (37)-(41) and Table III.

State s = [z, z_dot, phi, phi_dot] (cart position and velocity, pendulum angle
from the upright vertical and its rate), action a = u, the force on the cart
(N). True dynamics, friction neglected, with the sign of (37b) corrected
(see below)::

    (M + m) z_dd + 1/2 m l phi_dd cos(phi) = 1/2 m l phi_d^2 sin(phi) + u      (37a)
    1/3 m l^2 phi_dd + 1/2 m l z_dd cos(phi) = +1/2 m g l sin(phi)            (37b)

with M = 2.4 kg, m = 0.23 kg, g = 9.81 m/s^2, l = 0.36 m (Table III),
integrated by one classical RK4 step of dt = 0.1 s per time step, the input
held constant over the step. RL stage cost (39)::

    L(s, a) = (s - s_ref)' I_4 (s - s_ref) + 0.01 a^2,   s_ref = [0.5, 0, 0, 0],

input bound -7 <= a <= 7 (38), gamma = 0.99. The MPC (40)-(41) predicts with
the linearisation (A_bar, B_bar) at the upright equilibrium, N = 30::

    V_theta(s) = min V0 + gamma^N ||s_N - s_hat_ref||_P^2
                 + sum_{k<N} gamma^k [s_k - s_hat_ref; u_k]' M(theta) [s_k - s_hat_ref; u_k]
    s.t. s_{k+1} = A_bar s_k + B_bar u_k,  s_0 = s,  -7 <= u_k <= 7,

with s_hat_ref = [theta_c, 0, 0, 0] and theta = {V0, M(theta), theta_c}.
Episodes of 300 steps, one episode per batch, 1000 batches, alpha = 0.5,
p = 110, M_max = 5000.

Choices the paper leaves open, and what this module does
--------------------------------------------------------
* **Sign of (37b).** As printed, -1/2 m g l sin(phi) makes phi = 0 the
  *hanging* position (linearisation eigenvalues 0, 0, +-6.6i), while the text
  says phi = 0 is upright and the system open-loop unstable. We use
  +1/2 m g l sin(phi), which is what the Lagrangian of a uniform rod of length
  l on a cart gives (energy ``1/2 (M+m) z_d^2 + 1/2 m l cos(phi) z_d phi_d
  + 1/6 m l^2 phi_d^2 + 1/2 m g l cos(phi)`` is conserved for u = 0).
  Continuous linearisation: A[1,2] = -0.688596, A[3,2] = +43.744151,
  B = [0, 0.406918, 0, -1.69549]; eigenvalues 0, 0, +-6.614.
* **Discretisation.** True system: RK4, one step per dt (the paper); its
  one-step error against an exact integration is about 1e-3 (h * 6.6/s = 0.66),
  and shrinks 16-fold when dt is halved (checked in the tests). Model:
  the continuous linearisation discretised by zero-order hold at dt
  (``scipy.linalg.expm`` of the augmented matrix), which is exact for a linear
  model with piecewise-constant input; discrete eigenvalues 1, 1, 1.9375,
  0.5161. (The paper does not say how the model was discretised.)
* **Input bound inside step.** ``step`` does not clip: callers clip to
  [``action_low``, ``action_high``] (the MPC already respects (40c); explorers
  that add action noise must clip).
* **Terminal weight P.** The DARE solution of (A_bar, B_bar, Q = diag(1,1,1,1),
  R = 0.01), i.e. the weights of M at theta0 (= those of L); fixed, not learned.
* **Positive-definite M(theta).** M = L L' + eps I with L lower-triangular 5x5
  built from 15 entries of theta in row-major lower-triangle order
  (L00, L10, L11, L20, L21, L22, ...); eps = ``Config.m_eps`` = 1e-4, so the
  smallest eigenvalue of M is at least eps for every theta.
* **theta and theta0.** Order [V0, L entries (15), theta_c] (p = 17).
  V0 = 0, M0 = diag(1, 1, 1, 1, 0.01) (the weights of L), so
  L0 = cholesky(M0 - eps I); theta_c0 = ``Config.theta_c0`` = 0.0, so the
  cart reference has to be learned (the true one is 0.5).
* **Initial state s0** (not given by the paper): ``Config.initial_state`` =
  [-1.15, 0, 0, 0], a cart offset of 1.65 m from the reference, pendulum
  upright at rest. Evidence: the ideal closed loop (this module's linear MPC
  with theta_c = 0.5, M0, P; plain cvxpy + Clarabel; true RK4 plant; 100 steps)
  costs sum L = 46.15 from z0 = -1.15 (38.15 from -1.0, 48.98 from -1.2; 4.24
  from z0 = 0), against the paper's exploitation column 47.46-48.86. From the
  same s0 the MPC at theta_c = 0 costs 67.50, at theta_c = 0.3 49.76, at 0.45
  46.44. Initial angles are kept small: with |u| <= 7 an ideal MPC does not
  recover from phi0 = 0.3 rad.
* **IDW state box (18)** (``Config.state_low``/``state_high``):
  z in [-2, 2], z_dot in [-2, 2], phi in [-0.3, 0.3], phi_dot in [-2, 2]. The
  ideal closed loop from s0 visits z in [-1.17, 0.50], |z_dot| <= 0.91,
  |phi| <= 0.148, |phi_dot| <= 0.84; the box is about twice that, centred on
  the upright equilibrium. Parameters: theta0 +- max(0.5, |theta0|).
* **Learning rate and update of (14)** (``Config.alpha`` = 0.05,
  ``Config.q_update`` = "batch"). The paper's alpha = 0.5 with the literal
  per-step update of theta~ diverges in the first episode with this
  parameterisation (theta~ reaches 1e10; the TD errors are O(1) and dQ/dtheta
  has norm ~58 at s0, so one episode adds ~300 increments of norm ~1).
  Measured from theta0 (3 agents, variance/param/action): per-step alpha =
  0.005 drives theta_c to -0.9 in the first episode and the MPC then fails;
  the batch mean of the increments applied once per episode with alpha = 0.5
  sends theta_c to -29 after two episodes; the batch mean with alpha = 0.05
  learns steadily (theta_c = 0.41 / 0.35 / 0.25 after 12 episodes, episode cost
  93 -> 55). ``train.py --alpha 0.5 --update step`` runs the literal setting.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
import torch

from torch_mpcrl.envs._cartpole_dynamics import continuous_linearisation, ode, rk4_step, stage_cost
from torch_mpcrl.envs._common import (
    _check_batch,
    _check_pair,
    _check_types,
    _initial_state,
    _task_defaults,
    _theta_bounds,
)
from torch_mpcrl.envs.cartpole_nonlinear import PHYSICS_NAMES, nonlinear_mpc
from torch_mpcrl.mpc import MPC, QuadraticCost
from torch_mpcrl.task import TaskDefaults

__all__ = ["Config", "CartPole"]


@dataclass
class Config:
    """Settings of the cart-pendulum task; defaults are the paper's (section VI-B, Table III)."""

    cart_mass: float = 2.4
    """M, cart mass (kg), Table III."""
    pole_mass: float = 0.23
    """m, pendulum mass (kg), Table III."""
    gravity: float = 9.81
    """g, acceleration of gravity (m/s^2), Table III."""
    pole_length: float = 0.36
    """l, pendulum length (m), Table III."""
    dt: float = 0.1
    """Time step (s): one RK4 step of the true system, ZOH step of the model."""
    gamma: float = 0.99
    """Discount factor gamma."""
    horizon: int = 30
    """MPC prediction horizon N of (40)."""
    action_max: float = 7.0
    """Input bound |u| <= action_max of (38) and (40c), newtons."""
    state_ref: tuple[float, float, float, float] = (0.5, 0.0, 0.0, 0.0)
    """s_ref of the RL cost (39)."""
    state_weight: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Diagonal state weight of (39) (and of M0 and the DARE)."""
    action_weight: float = 0.01
    """Input weight of (39) (and of M0 and the DARE)."""
    initial_state: tuple[float, float, float, float] = (-1.15, 0.0, 0.0, 0.0)
    """s0 of every episode: cart 1.65 m from the reference, pendulum upright at rest."""
    initial_state_noise: float = 0.0
    """Std of Gaussian noise added to s0 by ``initial_state`` (0 = deterministic)."""
    theta_c0: float = 0.0
    """Initial cart-position reference theta_c of (40) (the true one is 0.5)."""
    m_eps: float = 1e-4
    """eps of M(theta) = L L' + eps I, the least eigenvalue of M."""
    episode_length: int = 300
    """Steps per episode; one episode is one Q-learning batch."""
    total_batches: int = 1000
    """Number of batches (episodes)."""
    exploitation_steps: int = 100
    """Steps of the exploitation run of Table II."""
    alpha: float = 0.05
    """Q-learning rate alpha (paper: 0.5, which diverges here; see the module docstring)."""
    q_update: str = "batch"
    """theta~ update of (14): "batch" (mean increment per episode) or "step" (literal)."""
    p_step: int = 110
    """p of the p-step V targets (26) of the IDW data set."""
    idw_max_points: int = 5000
    """M_max, the most points kept in the IDW data set (27)."""
    action_noise_std: float = 1e-4
    """Best sigma of Gaussian action noise in Table II."""
    parameter_noise_std: float = 0.1
    """Best sigma of Gaussian parameter noise (and variance-based) in Table II."""
    state_low: tuple[float, float, float, float] = (-2.0, -2.0, -0.3, -2.0)
    """Lower corner of the IDW state box (18)."""
    state_high: tuple[float, float, float, float] = (2.0, 2.0, 0.3, 2.0)
    """Upper corner of the IDW state box (18)."""
    prediction: Literal["linear", "nonlinear"] = "linear"
    """The MPC's model: the paper's linearisation (40b), or (37) itself by RK4 (a NonlinearMPC, SQP)."""
    learn_physics: bool = False
    """With ``prediction="nonlinear"``: the model's M, m, l are three more entries of theta (p = 20)."""
    model_physics_scale: float = 1.0
    """With ``prediction="nonlinear"``: the model's M, m, l (initial values if learnt) are the true ones times this."""

    def __post_init__(self) -> None:
        _check_types(self)
        for name in ("state_ref", "state_weight", "initial_state", "state_low", "state_high"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 4:
                raise ValueError(f"{name} must have 4 entries; got {len(value)}")
            setattr(self, name, value)
        for name in ("cart_mass", "pole_mass", "gravity", "pole_length", "dt", "action_max"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive; got {getattr(self, name)}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1]; got {self.gamma}")
        for name in ("horizon", "episode_length", "total_batches", "exploitation_steps", "p_step", "idw_max_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer; got {getattr(self, name)}")
        weights = self.state_weight + (self.action_weight,)
        if not 0.0 < self.m_eps < min(weights):
            raise ValueError(f"m_eps must lie in (0, {min(weights)}) (the least cost weight); got {self.m_eps}")
        if any(lo >= hi for lo, hi in zip(self.state_low, self.state_high)):
            raise ValueError(f"state_low must be below state_high; got {self.state_low}, {self.state_high}")
        if self.prediction not in ("linear", "nonlinear"):
            raise ValueError(f"prediction must be 'linear' or 'nonlinear'; got {self.prediction!r}")
        if self.learn_physics and self.prediction != "nonlinear":
            raise ValueError("learn_physics needs prediction='nonlinear' (the linear model has no physical parameters)")
        if not self.model_physics_scale > 0.0:
            raise ValueError(f"model_physics_scale must be positive; got {self.model_physics_scale}")
        if self.initial_state_noise < 0.0:
            raise ValueError(f"initial_state_noise must be >= 0; got {self.initial_state_noise}")


class CartPole:
    """The cart-pendulum task (37)-(41), batched in torch.

    Parameters
    ----------
    config : Config, optional
        Task settings; ``Config()`` (the paper's, with s0 and theta_c0 as
        documented in the module docstring) if omitted.

    Attributes
    ----------
    name : str
        ``"cartpole"``.
    n_state, n_action : int
        4 and 1.
    gamma, horizon, dt, alpha, p_step : float, int, float, float, int
        From ``config``.
    episode_length : int
        300; ``continuing = False`` (every episode restarts from s0).
    exploitation_steps, total_batches : int
        100 and 1000.
    action_low, action_high : torch.Tensor, shape (1,)
        -7 and 7.
    theta0 : torch.Tensor, shape (17,)
        [V0, L entries (15), theta_c], see the module docstring.
    theta_names : list of str
        ``["V0", "L_0_0", "L_1_0", "L_1_1", ..., "L_4_4", "theta_c"]``.

    Examples
    --------
    >>> task = CartPole()
    >>> s = task.initial_state(3)                        # (3, 4)
    >>> a = torch.zeros(3, 1)
    >>> task.step(s, a).shape, task.stage_cost(s, a).shape
    (torch.Size([3, 4]), torch.Size([3]))
    >>> task.cost(task.theta0[None]).stage_weight[0].diagonal()
    tensor([1.0000, 1.0000, 1.0000, 1.0000, 0.0100], dtype=torch.float64)
    """

    name = "cartpole"
    n_state = 4
    n_action = 1
    continuing = False
    config_class = Config

    def __init__(self, config: Config | None = None) -> None:
        self.config = Config() if config is None else config
        cfg = self.config
        self.gamma = float(cfg.gamma)
        self.horizon = int(cfg.horizon)
        self.dt = float(cfg.dt)
        self.episode_length = int(cfg.episode_length)
        self.batch_length = self.episode_length
        self.exploitation_steps = int(cfg.exploitation_steps)
        self.total_batches = int(cfg.total_batches)
        self.alpha = float(cfg.alpha)
        self.p_step = int(cfg.p_step)
        self.idw_max_points = int(cfg.idw_max_points)
        self.action_low = torch.tensor([-cfg.action_max], dtype=torch.float64)
        self.action_high = torch.tensor([cfg.action_max], dtype=torch.float64)

        # coefficients of the 2x2 mass matrix [[a, b cos], [b cos, d]] of (37)
        self._a = cfg.cart_mass + cfg.pole_mass
        self._b = 0.5 * cfg.pole_mass * cfg.pole_length
        self._d = cfg.pole_mass * cfg.pole_length**2 / 3.0
        self._g = cfg.gravity

        self._Ac, self._Bc = continuous_linearisation(self._a, self._b, self._d, self._g)
        aug = np.zeros((5, 5))
        aug[:4, :4] = self._Ac
        aug[:4, 4:] = self._Bc
        F = scipy.linalg.expm(aug * self.dt)
        self._Ad, self._Bd = F[:4, :4], F[:4, 4:]
        self._Q = np.diag(cfg.state_weight)
        self._R = np.array([[cfg.action_weight]])
        self._P = scipy.linalg.solve_discrete_are(self._Ad, self._Bd, self._Q, self._R)

        self._tril = torch.tril_indices(5, 5)
        M0 = np.diag(cfg.state_weight + (cfg.action_weight,))
        L0 = np.linalg.cholesky(M0 - cfg.m_eps * np.eye(5))
        rows, cols = self._tril.numpy()
        self.theta0 = torch.tensor(np.concatenate([[0.0], L0[rows, cols], [cfg.theta_c0]]), dtype=torch.float64)
        self.theta_names = ["V0"] + [f"L_{i}_{j}" for i, j in zip(rows, cols)] + ["theta_c"]
        if cfg.learn_physics:  # the nonlinear model's M, m, l (cartpole_nonlinear)
            physics = [cfg.model_physics_scale * v for v in (cfg.cart_mass, cfg.pole_mass, cfg.pole_length)]
            self.theta0 = torch.cat([self.theta0, torch.tensor(physics, dtype=torch.float64)])
            self.theta_names = self.theta_names + PHYSICS_NAMES

    state_names = ["z", "z_dot", "phi", "phi_dot"]
    """Labels of the state entries (figures)."""

    @property
    def defaults(self) -> TaskDefaults:
        """The training defaults of ``config`` (the paper's), as a :class:`~torch_mpcrl.TaskDefaults`."""
        return _task_defaults(self.config)

    # ------------------------------------------------------------------ true system
    def continuous_linearisation(self) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians (A_c (4, 4), B_c (4, 1)) of the (corrected) dynamics (37) at the upright equilibrium:
        A_c[1, 2] = -0.688596, A_c[3, 2] = 43.744151 and B_c = [0, 0.406918, 0, -1.69549] at Table III."""
        return self._Ac.copy(), self._Bc.copy()

    def ode(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Continuous-time right-hand side ds/dt of (37), sign of (37b) corrected: (B, 4) states and (B, 1)
        actions give (B, 4) [z_dot, z_dd, phi_dot, phi_dd] (closed form:
        :func:`torch_mpcrl.envs._cartpole_dynamics.ode`)."""
        _check_pair(state, action, 4, 1)
        return ode(state, action[:, 0].to(state.dtype), self._a, self._b, self._d, self._g)

    def initial_state(
        self, batch_size: int, generator: torch.Generator | None = None, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """Initial states s0 = ``config.initial_state`` ([-1.15, 0, 0, 0]), plus optional noise.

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
        torch.Tensor, shape (B, 4), float64

        Raises
        ------
        ValueError
            If ``batch_size`` is not a positive integer.
        """
        cfg = self.config
        return _initial_state(cfg.initial_state, cfg.initial_state_noise, batch_size, generator, device)

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """One step of the true system: RK4 on (37) over dt, input held constant.

        The input is *not* clipped here; clip to [``action_low``, ``action_high``]
        before calling when the action may leave (38).

        Parameters
        ----------
        state : torch.Tensor, shape (B, 4)
        action : torch.Tensor, shape (B, 1)

        Returns
        -------
        torch.Tensor, shape (B, 4)

        Raises
        ------
        ValueError
            If a shape is wrong or the batch sizes differ.
        """
        _check_pair(state, action, 4, 1)
        return rk4_step(state, action[:, 0].to(state.dtype), self.dt, self._a, self._b, self._d, self._g)

    def stage_cost(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """RL stage cost L of (39).

        L(s, a) = (s - s_ref)' diag(1, 1, 1, 1) (s - s_ref) + 0.01 a^2.

        Parameters
        ----------
        state : torch.Tensor, shape (B, 4)
        action : torch.Tensor, shape (B, 1)

        Returns
        -------
        torch.Tensor, shape (B,)

        Raises
        ------
        ValueError
            If a shape is wrong or the batch sizes differ.
        """
        _check_pair(state, action, 4, 1)
        key = (state.dtype, state.device)
        if getattr(self, "_cost_data", (None,))[0] != key:
            self._cost_data = (
                key,
                torch.tensor(self.config.state_ref, dtype=state.dtype, device=state.device),
                torch.tensor(self.config.state_weight, dtype=state.dtype, device=state.device),
            )
        _, s_ref, q = self._cost_data
        return stage_cost(state, action, s_ref, q, self.config.action_weight)

    @property
    def state_ref(self) -> torch.Tensor:
        """s_ref of (39), shape (4,), float64."""
        return torch.tensor(self.config.state_ref, dtype=torch.float64)

    # ------------------------------------------------------------------ MPC ingredients
    def prediction_model(self) -> tuple[np.ndarray, np.ndarray]:
        """The MPC prediction model (A_bar, B_bar) of (40b).

        The continuous linearisation at the upright equilibrium, discretised by
        zero-order hold at dt (exact for the linear model).

        Returns
        -------
        A_bar : numpy.ndarray, shape (4, 4)
            Eigenvalues 1, 1, 1.9375, 0.5161 at Table III and dt = 0.1.
        B_bar : numpy.ndarray, shape (4, 1)
        """
        return self._Ad.copy(), self._Bd.copy()

    def terminal_weight(self) -> np.ndarray:
        """Terminal weight P of (40a).

        Returns
        -------
        numpy.ndarray, shape (4, 4)
            Solution of the DARE of (A_bar, B_bar, Q = diag(1, 1, 1, 1), R = 0.01).
        """
        return self._P.copy()

    def stage_matrix(self, theta: torch.Tensor) -> torch.Tensor:
        """M(theta) = L L' + eps I of (41), positive definite for every theta.

        Parameters
        ----------
        theta : torch.Tensor, shape (B, 17)

        Returns
        -------
        torch.Tensor, shape (B, 5, 5)
            Symmetric, least eigenvalue >= ``config.m_eps``.
        """
        _check_batch(theta, self.theta0.numel(), "theta")
        rows, cols = self._tril.to(theta.device)
        L = theta.new_zeros(theta.shape[0], 5, 5)
        L[:, rows, cols] = theta[:, 1:16]
        eye = torch.eye(5, dtype=theta.dtype, device=theta.device)
        LLt = L @ L.transpose(-1, -2)
        return 0.5 * (LLt + LLt.transpose(-1, -2)) + self.config.m_eps * eye  # exactly symmetric

    def theta_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Parameter box of the IDW scaling (18): theta0 +- max(0.5, |theta0|).

        With ``learn_physics``, the physical entries get [0.5, 1.5] times their initial values.

        Returns
        -------
        low, high : torch.Tensor, shape (p,), float64
        """
        if not self.config.learn_physics:
            return _theta_bounds(self.theta0)
        low, high = _theta_bounds(self.theta0[:17])
        phys = self.theta0[17:]
        return torch.cat([low, 0.5 * phys]), torch.cat([high, 1.5 * phys])

    def state_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """State box of the IDW scaling (18): ``config.state_low``, ``config.state_high``.

        Returns
        -------
        low, high : torch.Tensor, shape (4,), float64
            Default [-2, -2, -0.3, -2] and [2, 2, 0.3, 2].
        """
        return (
            torch.tensor(self.config.state_low, dtype=torch.float64),
            torch.tensor(self.config.state_high, dtype=torch.float64),
        )

    def cost(self, theta: torch.Tensor):
        """The MPC cost (40a)-(41) for a batch of parameter rows.

        Parameters
        ----------
        theta : torch.Tensor, shape (B, 17)
            Rows [V0, L entries (15, row-major lower triangle), theta_c].

        Returns
        -------
        QuadraticCost
            ``stage_weight`` (B, 5, 5) = M(theta), ``stage_ref`` (B, 5) =
            [theta_c, 0, 0, 0, 0], ``terminal_weight`` (B, 4, 4) = P (fixed),
            ``terminal_ref`` (B, 4) = [theta_c, 0, 0, 0], ``constant`` (B,) = V0.
            Differentiable in ``theta``; on its device and dtype.

        Raises
        ------
        ValueError
            If ``theta`` is not (B, 17).
        """
        W = self.stage_matrix(theta)
        b = theta.shape[0]
        theta_c = theta[:, 16:17]
        z_ref = torch.cat([theta_c, theta.new_zeros(b, 4)], dim=1)
        P = torch.tensor(self._P, dtype=theta.dtype, device=theta.device).expand(
            b, 4, 4
        )  # a copy: Ray may unpickle _P read-only
        return QuadraticCost(
            stage_weight=W, stage_ref=z_ref, terminal_weight=P, terminal_ref=z_ref[:, :4], constant=theta[:, 0]
        )

    @functools.cached_property
    def mpc(self):
        """The parametric MPC (40) as a ``torch_mpcrl.mpc.MPC`` (built once, cached); with
        ``prediction="nonlinear"`` a :class:`~torch_mpcrl.mpc.NonlinearMPC` on (37) itself
        (:mod:`~torch_mpcrl.envs.cartpole_nonlinear`)."""
        if self.config.prediction == "nonlinear":
            return nonlinear_mpc(self)
        A, B = self.prediction_model()
        u_max = [self.config.action_max]
        return MPC(
            A,
            B,
            horizon=self.horizon,
            cost=self.cost,
            theta0=self.theta0,
            theta_names=self.theta_names,
            gamma=self.gamma,
            u_min=[-u for u in u_max],
            u_max=u_max,
            c=None,
        )

    def __repr__(self) -> str:
        return f"CartPole({self.config!r})"
