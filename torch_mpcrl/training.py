"""Algorithm 1 as one library call: :func:`train` with TensorBoard logs, checkpoints and results.json.

``train(task, explore="variance", seeds=1, ...)`` runs every (explorer, sigma,
seed) agent in lockstep (:class:`~torch_mpcrl.qlearning.LockstepQLearning`, one
batched MPC call per step for all of them) on any :class:`~torch_mpcrl.Task`
and writes the run folder ``<logdir>/<task.name>-<explore>-<time>/``:

====================  =====================================================================
``<agent>/``           one TensorBoard run per agent (tags below)
``config.json``        the run's configuration (what ``resume`` continues)
``checkpoint_*.pt``    the whole trainer state, written atomically; the two newest are kept
``results.json``       one record per agent (costs, learned theta) and the resolved settings
``trajectories.npz``   states and actions in exploration and exploitation, per agent
``*.png``              exploration and exploitation trajectories, mean +- 2 std over seeds
====================  =====================================================================

The module reads top to bottom as one run does: the options are checked,
the agents and the trainer are built, the run folder is opened (or resumed),
then each batch is ``trainer.run_batch()`` (Algorithm 1, lines 4-17), its
TensorBoard scalars and, every ``save_every`` batches, a checkpoint. After the
last batch the training's results are written (``results.json`` with
``"complete": false``) before the noise-free exploitation run, whose costs
complete the file.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import itertools
import json
import math
import numbers
import os
import random
import shutil
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torch_mpcrl.explore import EXPLORERS
from torch_mpcrl.qlearning import AgentSpec, BatchLog, LockstepQLearning, TrainingError
from torch_mpcrl.results import finished_results, format_table, trajectory_figure, write_json
from torch_mpcrl.task import check_task

__all__ = ["train", "TrainResult", "RunFolderError", "Interrupted", "EXPLORE_GROUPS", "PAPER_EXPLORERS",
           "explore_choices", "agent_specs", "build_trainer", "check_options", "estimate_memory",
           "available_memory"]

PAPER_EXPLORERS = ("variance", "param", "action")
#: names for several explorers at once: the paper's three, plus the ablations
EXPLORE_GROUPS: dict[str, tuple[str, ...]] = {
    "all": PAPER_EXPLORERS,
    "all+nograd": PAPER_EXPLORERS + ("variance-nograd",),
    "all+ablations": PAPER_EXPLORERS + tuple(e for e in ("variance-nograd", "variance-randdir") if e in EXPLORERS),
}
#: options of LockstepQLearning that are forwarded only when they differ from these defaults
_TRAINER_DEFAULTS = {"saturation": "componentwise", "optimizer": "sgd", "project_bounds": False,
                     "gn_regularisation": 1e-6}
_CHOICES = {
    "noise_scale": ("absolute", "normalised"), "weighting": ("exp", "inverse"),
    "variance_states": ("batch_start", "previous_batch"), "update": ("step", "batch", "gauss-newton"),
    "saturation": ("componentwise", "norm", "max"), "optimizer": ("sgd", "adam", "momentum"),
}
SEED_MAX = 2**32 - 1  #: the largest seed numpy and the agents' generators take
#: the options a sweep (``train(..., sweep=...)``, ``train.py --sweep``) may vary across the agents of one run
SWEEPABLE = ("saturation", "noise_scale", "weighting", "variance_states", "update", "optimizer", "alpha", "p",
             "max_samples", "beta_a", "omega", "project_bounds", "gn_regularisation")


def explore_choices() -> list[str]:
    """Every value ``explore`` takes: the names of :data:`~torch_mpcrl.explore.EXPLORERS` and of :data:`EXPLORE_GROUPS`."""
    return list(EXPLORERS) + list(EXPLORE_GROUPS)


class RunFolderError(ValueError):
    """``resume`` names a folder that cannot be continued (the message says why)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C stopped :func:`train`; what finished is kept.

    Attributes
    ----------
    run_dir : pathlib.Path or None
        The run folder (None when it was not created yet: nothing was written).
    step : int
        Global step of the newest checkpoint.
    phase : str
        ``"start-up"``, ``"training"`` or ``"exploitation"``.
    """

    def __init__(self, message: str, run_dir: Path | None, step: int, phase: str) -> None:
        super().__init__(message)
        self.run_dir, self.step, self.phase = run_dir, step, phase

    def __str__(self) -> str:
        return str(self.args[0])


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes
    ----------
    records : list of dict
        One per agent, as in ``results.json``: ``name``, ``explore``, ``seed``,
        ``sigma``, ``exploration_cost``, ``exploitation_cost``, ``steps``,
        ``exploitation_steps``, ``theta``.
    run_dir : pathlib.Path
        The run folder.
    env : str
        The task's name.
    theta_names : list of str
        Names of the entries of ``theta``.
    settings : dict
        The resolved settings (batch length, p, alpha, update, ...).
    trainer : LockstepQLearning or None
        The trainer after the run; None when ``resume`` named a run that had
        already finished (nothing was run or written then).
    already_finished : bool
        ``resume`` named a finished run.
    """

    records: list[dict]
    run_dir: Path
    env: str
    theta_names: list[str]
    settings: dict
    trainer: LockstepQLearning | None = None
    already_finished: bool = False

    def table(self) -> str:
        """The Table I/II-style summary of :func:`torch_mpcrl.results.format_table`."""
        return format_table(self.records, self.env)


# ----------------------------------------------------------------------------- options
def _sigmas(sigma: float | str | Sequence[float] | None) -> list[float] | None:
    if sigma is None:
        return None
    if isinstance(sigma, str):
        return [float(x) for x in sigma.split(",") if x.strip()]
    if isinstance(sigma, numbers.Real):
        return [float(sigma)]
    return [float(x) for x in sigma]


def _is_int(x: Any) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _finite(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def check_options(task: Any, options: Mapping[str, Any], flag=lambda name: name) -> list[str]:
    """Every problem with the training options, one message each (empty when all is well).

    Parameters
    ----------
    task : Task
        The task the options are for (its batch length bounds ``p``, its sizes enter the memory estimate).
    options : mapping
        Keyword arguments of :func:`train` (``explore``, ``seeds``, ``seed``, ``sigma``, ...).
    flag : callable
        Spells an option's name in the messages (the CLI passes ``--max-samples`` style).
    """
    o = dict(options)
    out: list[str] = []
    explore = o.get("explore", "variance")
    if explore not in explore_choices():
        out.append(f"{flag('explore')} must be one of {explore_choices()}; got {explore!r}")
    seeds, seed = o.get("seeds", 1), o.get("seed", 0)
    if not _is_int(seeds) or seeds < 1:
        out.append(f"{flag('seeds')} must be an integer >= 1; got {seeds!r}")
    if not _is_int(seed) or not 0 <= seed <= SEED_MAX:
        out.append(f"{flag('seed')} must be an integer in [0, 2**32 - 1]; got {seed!r}")
    elif _is_int(seeds) and seeds >= 1 and seed + seeds - 1 > SEED_MAX:
        out.append(f"{flag('seed')} + {flag('seeds')} - 1 = {seed + seeds - 1} exceeds 2**32 - 1, the largest seed")
    try:
        sigmas = _sigmas(o.get("sigma"))
    except (TypeError, ValueError):
        sigmas = [math.nan]
    if sigmas is not None:
        if not sigmas or not all(math.isfinite(s) and s >= 0 for s in sigmas):
            out.append(f"{flag('sigma')} must be finite numbers >= 0 (comma-separated for a sweep); "
                       f"got {o.get('sigma')!r}")
        elif len(set(sigmas)) < len(sigmas):
            twice = next(s for s in sigmas if sigmas.count(s) > 1)
            out.append(f"{flag('sigma')} lists {twice:g} more than once (each sigma is one group of agents)")
    for name in ("batches", "p", "max_samples", "exploitation_steps"):
        v = o.get(name)
        if v is not None and (not _is_int(v) or v < 1):
            out.append(f"{flag(name)} must be an integer >= 1; got {v!r}")
    v = o.get("save_every", 25)
    if not _is_int(v) or v < 1:
        out.append(f"{flag('save_every')} must be an integer >= 1; got {v!r}")
    alpha = o.get("alpha")
    if alpha is not None and not (_finite(alpha) and alpha > 0):
        out.append(f"{flag('alpha')} must be a finite number > 0; got {alpha!r}")
    for name, default in (("beta_a", 1.0), ("omega", 0.0), ("gn_regularisation", 1e-6)):
        v = o.get(name, default)
        if not (_finite(v) and v >= 0):
            out.append(f"{flag(name)} must be a finite number >= 0; got {v!r}")
    for name, choices in _CHOICES.items():
        v = o.get(name)
        if v is not None and not (name == "optimizer" and callable(v)) and v not in choices:
            out.append(f"{flag(name)} must be one of {list(choices)}; got {v!r}")
    if not isinstance(o.get("project_bounds", False), bool):
        out.append(f"{flag('project_bounds')} must be true or false; got {o.get('project_bounds')!r}")
    if out:
        return out
    b = int(task.batch_length)
    fixed = getattr(task, "num_envs", None)  # a task over a fixed number of envs, one per agent
    if fixed is not None:
        agents = len(_explorer_names(explore)) * len(sigmas or [None]) * seeds
        if agents != fixed:
            out.append(f"the task has {fixed} env(s), one per agent, but this run has {agents} agents (explorers x "
                       f"sigmas x {flag('seeds')}); give from_gymnasium an env factory to match any run")
    p = o.get("p") or task.defaults.p_step
    if not 1 <= p < b:
        out.append(f"{flag('p')} must satisfy 1 <= p < batch length {b}; got {p}")
    need = estimate_memory(task, o)
    have = available_memory()
    if have is not None and need > have:
        out.append(f"this run needs about {need / 2**30:.3g} GiB of memory (agents x steps kept for the figures, "
                   f"IDW data sets of {flag('max_samples')} points), more than the {have / 2**30:.3g} GiB "
                   f"available: lower {flag('seeds')}, {flag('batches')} or {flag('max_samples')}")
    return out


def check_sweep(task: Any, options: Mapping[str, Any], sweep: Any, on_ray: bool = True,
                flag=lambda name: name) -> list[str]:
    """Problems with a sweep of open choices (``{option: [values]}``), one message each.

    Every combination of the values, with the other options, must pass :func:`check_options`;
    ``on_ray`` says whether the run goes to Ray (a sweep runs its combinations as Ray groups).
    """
    if sweep is None:
        return []
    if not isinstance(sweep, Mapping) or not sweep:
        return [f"{flag('sweep')} must map options to lists of values, e.g. {{'saturation': ['norm', 'max']}}; "
                f"got {sweep!r}"]
    out = [] if on_ray else [
        f"{flag('sweep')} runs its combinations as Ray groups: add {flag('ray')} (without an address it starts a "
        "local Ray on this machine), or run one process per combination"]
    for key, values in sweep.items():
        if key not in SWEEPABLE:
            out.append(f"{flag('sweep')}: {key!r} cannot be swept; choose from {list(SWEEPABLE)}")
        elif isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
            out.append(f"{flag('sweep')}: {key} needs a non-empty list of values; got {values!r}")
        elif any(values.count(v) > 1 for v in values):
            out.append(f"{flag('sweep')}: {key} lists a value more than once ({list(values)})")
    if out:
        return out
    seen = []
    for combo in itertools.product(*sweep.values()):
        where = ", ".join(f"{k}={v}" for k, v in zip(sweep, combo))
        for msg in check_options(task, {**options, **dict(zip(sweep, combo))}, flag):
            if msg not in seen:
                seen.append(f"{flag('sweep')} ({where}): {msg}")
    return seen


def _combinations(sweep: Mapping[str, Sequence] | None) -> list[tuple]:
    """The sweep's combinations as ``((option, value), ...)`` tuples, in order; [()] without a sweep."""
    if not sweep:
        return [()]
    return [tuple(zip(sweep, combo)) for combo in itertools.product(*sweep.values())]


def _explorer_names(explore: str) -> tuple[str, ...]:
    return EXPLORE_GROUPS.get(explore, (explore,))


def estimate_memory(task: Any, options: Mapping[str, Any]) -> int:
    """A lower bound on the bytes a run holds at once (what it certainly allocates).

    Counts the per-agent exploration history kept for the figures (float32
    states and actions of every step, twice at the end), the IDW buffers of the
    variance agents (M_max x (p + n), eight arrays' worth), the batch tensors and
    a per-agent overhead (its random generator, about 5 kB).
    """
    names = _explorer_names(options.get("explore", "variance"))
    sigmas = _sigmas(options.get("sigma")) or [None]
    seeds = int(options.get("seeds", 1))
    agents = len(names) * len(sigmas) * seeds
    variance_agents = sum(n.startswith("variance") for n in names) * len(sigmas) * seeds
    mpc = task.mpc
    n, m, p = mpc.n_state, mpc.n_action, mpc.theta.numel()
    b = int(task.batch_length)
    batches = options.get("batches") or task.defaults.total_batches
    max_samples = options.get("max_samples") or task.defaults.idw_max_points
    steps = options.get("exploitation_steps") or task.defaults.exploitation_steps
    history = 2 * 4 * agents * batches * b * (n + m)
    idw = 8 * variance_agents * max_samples * (2 * (p + n) + 7)
    batch = 8 * agents * b * (n + m + 4) + 8 * agents * (steps + 1) * (n + m)
    return int(history + idw + batch + 5000 * agents)


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (``MemAvailable`` on Linux), or None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def agent_specs(task: Any, explore: str, seeds: int, seed: int, sigma=None,
                sweep: Mapping[str, Sequence] | None = None) -> list[AgentSpec]:
    """The agents of a run: for each combination of a ``sweep`` of open choices (if any), each
    explorer, each sigma (the task's default if None), ``seeds`` seeds."""
    sigmas = _sigmas(sigma)
    d = task.defaults
    agents = []
    for choices in _combinations(sweep):
        for name in _explorer_names(explore):
            default = d.action_noise_std if name == "action" else (0.0 if name == "none" else d.parameter_noise_std)
            for s in sigmas or [default]:
                agents += [AgentSpec(name, seed + i, float(s), sweep=bool(sigmas and len(sigmas) > 1),
                                     choices=choices) for i in range(seeds)]
    return agents


def build_trainer(task: Any, agents: Sequence[AgentSpec], *, alpha=None, p=None, max_samples=None, update=None,
                  weighting="exp", noise_scale="absolute", beta_a=1.0, omega=0.0, variance_states="batch_start",
                  saturation="componentwise", optimizer="sgd", project_bounds=False, gn_regularisation=1e-6,
                  trainer_options: Mapping[str, Any] | None = None) -> LockstepQLearning:
    """The :class:`LockstepQLearning` of a run; ``None`` options take the task's defaults.

    ``saturation``, ``optimizer``, ``project_bounds`` and ``gn_regularisation`` are
    passed on only when they differ from their defaults; ``trainer_options`` (e.g.
    ``lr_scheduler``) are passed on as they are.
    """
    d = task.defaults
    extra = {k: v for k, v in dict(saturation=saturation, optimizer=optimizer, project_bounds=project_bounds,
                                   gn_regularisation=gn_regularisation).items() if v != _TRAINER_DEFAULTS[k]}
    extra.update(trainer_options or {})
    try:
        return LockstepQLearning(
            task, agents, alpha=alpha or d.alpha, batch_length=task.batch_length, p=p or d.p_step,
            max_samples=max_samples or d.idw_max_points, update=update or d.q_update, weighting=weighting,
            noise_scale=noise_scale, beta_a=beta_a, omega=omega, variance_states=variance_states, **extra)
    except TypeError as err:
        if extra and "unexpected keyword" in str(err):
            raise ValueError(f"this version of LockstepQLearning does not take {sorted(extra)} ({err})") from err
        raise


# ----------------------------------------------------------------------------- the run
def train(task: Any, explore: str = "variance", seeds: int = 1, seed: int = 0,
          sigma: float | Sequence[float] | None = None, batches: int | None = None, *,
          alpha: float | None = None, p: int | None = None, max_samples: int | None = None,
          update: str | None = None, noise_scale: str = "absolute", weighting: str = "exp",
          variance_states: str = "batch_start", beta_a: float = 1.0, omega: float = 0.0,
          saturation: str = "componentwise", optimizer: str = "sgd", project_bounds: bool = False,
          gn_regularisation: float = 1e-6, trainer_options: Mapping[str, Any] | None = None, exploitation_steps: int | None = None,
          logdir: str | os.PathLike = "runs", save_every: int = 25, resume: str | os.PathLike | None = None,
          progress: bool = True, run_config: Mapping[str, Any] | None = None,
          on_batch: Callable[[LockstepQLearning, BatchLog, Path], None] | None = None,
          agents: Sequence[AgentSpec] | None = None, ray: str | None = None,
          agents_per_worker: int = 1, sweep: Mapping[str, Sequence] | None = None) -> TrainResult:
    """Train MPC-based Q-learning agents on a task with the paper's explorers (Algorithm 1).

    Parameters
    ----------
    task : Task
        The system, its stage cost and its MPC (checked with :func:`~torch_mpcrl.check_task`).
    explore : str
        An explorer of :data:`torch_mpcrl.explore.EXPLORERS` (``"variance"``:
        (29)-(31); ``"param"``: (16); ``"action"``: (15); ``"none"``;
        ablations), or ``"all"`` (the paper's three), ``"all+nograd"``,
        ``"all+ablations"``.
    seeds : int
        Agents per explorer and sigma, with seeds ``seed, seed + 1, ...``.
    seed : int
        First seed, in [0, 2**32 - 1].
    sigma : float or sequence of float, optional
        Noise level sigma_a / sigma_p, or several for a sweep (distinct values);
        default: ``task.defaults``' noise level for each explorer.
    batches : int, optional
        Number of batches (default ``task.defaults.total_batches``).
    alpha, p, max_samples, update : optional
        Step size of (14), p of (26), M_max of (27), and the theta~ update
        (``"step"``, ``"batch"`` or ``"gauss-newton"``); default: ``task.defaults``.
    noise_scale, weighting, variance_states, beta_a, omega
        Options of :class:`~torch_mpcrl.qlearning.LockstepQLearning`.
    saturation, optimizer, project_bounds, gn_regularisation
        Options of the trainer's update (the saturation of (30); ``"sgd"``,
        ``"momentum"`` or ``"adam"`` for the theta~ step, ``"sgd"`` being (14);
        projection onto ``task.theta_bounds()``; the regulariser of
        ``update="gauss-newton"``), passed on when not the default.
    trainer_options : mapping, optional
        Further keyword arguments of ``LockstepQLearning`` passed as they are,
        e.g. ``{"lr_scheduler": lambda opt: torch.optim.lr_scheduler.StepLR(opt, 5)}``
        (``config.json`` records a callable by its name).
    exploitation_steps : int, optional
        Steps of the final noise-free run (default ``task.defaults.exploitation_steps``).
    logdir : path
        Parent of the run folder ``<task.name>-<explore>-<time>``.
    save_every : int
        A checkpoint every this many batches, and at the end.
    resume : path, optional
        Continue this run folder from its newest checkpoint; the task and the
        options must be the run's own (checked against its ``config.json``). A run
        that had finished is left as it is (``already_finished``).
    progress : bool
        Show a progress bar (tqdm, on stderr).
    run_config : mapping, optional
        What ``config.json`` records (default: ``{"env": task.name}`` and the
        options above); the CLI stores its arguments so that ``--resume`` can
        rebuild the task. Must be JSON-serialisable.
    on_batch : callable, optional
        ``on_batch(trainer, log, run_dir)`` after every batch, once its scalars
        and (on a checkpoint batch) its checkpoint are written: for reporting
        elsewhere (e.g. Ray Tune). ``log`` is the batch's
        :class:`~torch_mpcrl.qlearning.BatchLog`.
    agents : sequence of AgentSpec, optional
        Train exactly these agents (e.g. one lockstep group of a Ray run)
        instead of every explorer x sigma x seed; ``explore``, ``seeds``,
        ``seed`` and ``sigma`` still name the run and its checks.
    ray : str, optional
        Spread the agents over Ray (:func:`torch_mpcrl.cluster.train_on_ray`):
        ``""`` a local Ray, ``"auto"`` the running cluster, else its address.
        Resuming a Ray run folder uses Ray whatever this is (the local Ray if None).
    agents_per_worker : int
        With ``ray``: agents per lockstep group, each one Ray Tune trial on one CPU.
    sweep : mapping, optional
        A sweep of open choices in one run, ``{option: [values, ...]}`` over
        :data:`SWEEPABLE` (e.g. ``{"saturation": ["componentwise", "norm", "max"]}``):
        every combination trains every explorer x sigma x seed, named e.g.
        ``variance_saturation-norm_seed0``, with ``choices`` in its record. Needs
        ``ray`` (each combination's agents form their own lockstep groups). An
        agent's seed does not depend on its choices, so the agents of a seed share
        their random draws across combinations (common random numbers).

    Returns
    -------
    TrainResult
        The per-agent records of ``results.json``, the run folder and the trainer.

    Raises
    ------
    TypeError, ValueError
        For a task that is not a :class:`~torch_mpcrl.Task` or a bad option
        (every problem in one message), or a run that does not fit in memory.
    RunFolderError
        When ``resume`` names no run, an unreadable or foreign checkpoint, or a
        folder this process cannot write.
    torch_mpcrl.qlearning.TrainingError
        When a batch fails (an MPC solve or a non-finite update); the trainer is
        back at the batch start and a checkpoint of that state is written.
        ``err.run_dir`` is the run folder; ``err.repeats`` is True when resuming
        would repeat the same failure (a non-finite update).
    Interrupted
        On Ctrl-C (SIGINT): during training the batch under way is finished and a
        checkpoint written; during the exploitation run the training's results
        are already in ``results.json`` and ``resume`` finishes the run.

    Notes
    -----
    Python's, numpy's and torch's global generators are seeded with ``seed``
    and torch's default dtype is float64 during the call (restored after);
    every random draw of training comes from the agents' own generators, so an
    agent's result does not depend on the agents beside it.
    """
    check_task(task)
    options = dict(explore=explore, seeds=seeds, seed=seed, sigma=sigma, batches=batches, alpha=alpha, p=p,
                   max_samples=max_samples, update=update, noise_scale=noise_scale, weighting=weighting,
                   variance_states=variance_states, beta_a=beta_a, omega=omega, saturation=saturation,
                   optimizer=optimizer, project_bounds=project_bounds, gn_regularisation=gn_regularisation,
                   exploitation_steps=exploitation_steps,
                   save_every=save_every)
    on_ray = ray is not None or (resume is not None and (Path(resume) / "cluster.json").is_file())
    problems = check_options(task, options) + check_sweep(task, options, sweep, on_ray)
    if problems:
        raise ValueError("; ".join(problems))
    if sweep is not None:
        options["sweep"] = {k: list(v) for k, v in sweep.items()}
    if run_config is None:
        run_config = {"env": task.name, **options, "sigma": _sigmas(sigma),
                      "trainer_options": dict(trainer_options or {})}
    # what config.json holds, compared as such on resume (a callable by its name)
    run_config = json.loads(json.dumps(run_config, default=lambda x: getattr(x, "__qualname__", None) or repr(x)))

    previous_dtype = torch.get_default_dtype()
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_default_dtype(torch.float64)
    try:
        if ray is not None or (resume is not None and (Path(resume) / "cluster.json").is_file()):
            from torch_mpcrl.cluster import train_on_ray  # imports Ray; only when asked for

            return train_on_ray(task, options, run_config, trainer_options=trainer_options, address=ray,
                                agents_per_worker=agents_per_worker, logdir=logdir, resume=resume,
                                progress=progress, on_batch=on_batch, agents=agents)
        return _run(task, options, run_config, trainer_options, Path(logdir), resume, progress, on_batch, agents)
    finally:
        torch.set_default_dtype(previous_dtype)


def _run(task, options, run_config, trainer_options, logdir: Path, resume, progress: bool,
         on_batch, agents=None) -> TrainResult:
    from torch.utils.tensorboard import SummaryWriter

    # --- the agents and the trainer
    agents = list(agents) if agents is not None else agent_specs(task, options["explore"], options["seeds"],
                                                                 options["seed"], options["sigma"])
    trainer = build_trainer(task, agents, trainer_options=trainer_options, **{
        k: options[k] for k in ("alpha", "p", "max_samples", "update", "weighting", "noise_scale", "beta_a",
                                "omega", "variance_states", "saturation", "optimizer", "project_bounds",
                                "gn_regularisation")})
    total = options["batches"] or task.defaults.total_batches
    steps = options["exploitation_steps"] or task.defaults.exploitation_steps
    save_every = options["save_every"]

    # --- the run folder: a new one, or the one to resume
    if resume is not None:
        run_dir = Path(resume)
        saved = _check_config(run_dir, run_config)
        done = finished_results(run_dir)
        if done is not None:  # nothing to do: leave results and TensorBoard events as they are
            return TrainResult(done["agents"], run_dir, done.get("env", task.name), done.get("theta_names", []),
                               done.get("settings", {}), None, already_finished=True)
        ckpt = _load_checkpoint(run_dir, saved)
        if ckpt is not None:
            try:
                trainer.load_state_dict(ckpt["trainer"])
                if ckpt.get("task") is not None and callable(getattr(task, "load_state_dict", None)):
                    task.load_state_dict(ckpt["task"])  # e.g. a gymnasium task's reset count
            except (ValueError, KeyError, RuntimeError, IndexError) as err:
                raise RunFolderError(f"resume {run_dir}: checkpoint does not match its run ({err})") from err
    else:
        ckpt = None
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = _new_run_dir(logdir, f"{task.name}-{options['explore']}-{stamp}")
        try:
            write_json(run_dir / "config.json", run_config)
            _save_checkpoint(run_dir, trainer, run_config)  # step 0: a run killed at once can still resume
        except KeyboardInterrupt:
            shutil.rmtree(run_dir, ignore_errors=True)  # nothing was trained: leave no half-made folder
            raise Interrupted("interrupted during start-up; no run folder was kept", None, 0, "start-up") from None
        except BaseException:
            shutil.rmtree(run_dir, ignore_errors=True)
            raise
    writers: dict = {}
    stop = _StopOnSigint()
    bar = None
    try:
        # events after the checkpoint (a killed run may have written some) are purged from TensorBoard
        writers.update({a.name: SummaryWriter(str(run_dir / a.name),
                                              purge_step=trainer.global_step + 1 if ckpt else None)
                        for a in trainer.agents})
        if trainer.global_step == 0:
            table = "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in run_config.items())
            for w in writers.values():
                w.add_text("hyperparameters", table)
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total * trainer.b, initial=trainer.batch * trainer.b, unit="step",
                       desc=f"{task.name}/{options['explore']}", dynamic_ncols=True)

        # --- the batches (Algorithm 1): one run_batch, its scalars, sometimes a checkpoint
        with stop:
            while trainer.batch < total:
                t0 = time.perf_counter()
                try:
                    log = trainer.run_batch()
                except TrainingError as err:  # the trainer is back at the start of the failed batch
                    _save_checkpoint(run_dir, trainer, run_config)
                    err.run_dir = run_dir
                    err.repeats = err.__cause__ is None  # a non-finite update comes back on resume
                    raise
                sps = trainer.b * len(trainer.agents) / (time.perf_counter() - t0)
                _log_batch(writers, trainer, log, sps)
                if bar is not None:
                    bar.update(trainer.b)
                    bar.set_postfix(batch_cost=f"{log.cost.mean().item():.4g}", agent_sps=f"{sps:.0f}")
                if trainer.batch % save_every == 0 or trainer.batch == total or stop.requested:
                    for w in writers.values():
                        w.flush()
                    try:
                        _save_checkpoint(run_dir, trainer, run_config)
                    except OSError as err:  # e.g. a full disk: keep training, the last good checkpoint stays
                        import warnings

                        warnings.warn(f"checkpoint at step {trainer.global_step} not written ({err}); training "
                                      "goes on and tries again at the next interval", RuntimeWarning, stacklevel=2)
                if on_batch is not None:
                    on_batch(trainer, log, run_dir)
                if stop.requested:
                    raise Interrupted(f"interrupted: checkpoint written at step {trainer.global_step}",
                                      run_dir, trainer.global_step, "training")
    except BaseException as err:
        for w in writers.values():
            w.close()
        if isinstance(err, KeyboardInterrupt) and not isinstance(err, Interrupted):
            # a second Ctrl-C, or one outside a batch: the newest checkpoint stays
            raise Interrupted(f"interrupted: checkpoint at step {_newest_step(run_dir)} kept", run_dir,
                              _newest_step(run_dir), "training") from None
        raise
    finally:
        if bar is not None:
            bar.close()

    # --- results of the training, written before the exploitation run
    settings = dict(batch_length=trainer.b, p=trainer.p, alpha=trainer.alpha, update=trainer.update,
                    max_samples=next(iter(trainer.datasets.values())).max_samples if trainer.datasets else None,
                    gamma=trainer.gamma, exploitation_steps=steps)
    records = [dict(name=a.name, explore=a.explore, seed=a.seed, sigma=a.sigma,
                    **({"choices": dict(a.choices)} if a.choices else {}),
                    exploration_cost=trainer.exploration_cost[i].item(), exploitation_cost=None,
                    steps=trainer.global_step, exploitation_steps=steps, theta=trainer.theta_tilde[i].tolist())
               for i, a in enumerate(trainer.agents)]
    results = {"env": task.name, "theta_names": trainer.mpc.theta_names, "settings": settings,
               "agents": records, "complete": False}
    try:
        write_json(run_dir / "results.json", results)

        # --- the exploitation run: each agent's learned theta, greedily, from the initial state
        exploit_cost, ex_states, ex_actions = trainer.exploit(steps)
        for i, r in enumerate(records):
            r["exploitation_cost"] = exploit_cost[i].item()
        explo_s = torch.cat([h["states"] for h in trainer.history], 1)
        explo_a = torch.cat([h["actions"] for h in trainer.history], 1)
        np.savez_compressed(run_dir / "trajectories.npz", agents=np.array([a.name for a in trainer.agents]),
                            exploration_states=explo_s.numpy(), exploration_actions=explo_a.numpy(),
                            exploitation_states=ex_states.float().numpy(),
                            exploitation_actions=ex_actions.float().numpy())
        _figures(run_dir, writers, trainer, task, explo_s, explo_a, ex_states, ex_actions)
        for i, (agent, r) in enumerate(zip(trainer.agents, records)):
            w = writers[agent.name]
            w.add_scalar("eval/exploration_cost", r["exploration_cost"], trainer.global_step)
            w.add_scalar("eval/exploitation_cost", r["exploitation_cost"], trainer.global_step)
            w.add_hparams({"explore": agent.explore, "sigma": agent.sigma, "seed": agent.seed, "env": task.name,
                           "update": trainer.update},
                          {"hparam/exploration_cost": r["exploration_cost"],
                           "hparam/exploitation_cost": r["exploitation_cost"]}, run_name=".")
        results["complete"] = True
        write_json(run_dir / "results.json", results)
    except KeyboardInterrupt:
        raise Interrupted("interrupted during the final exploitation run: the training's results are in "
                          f"{run_dir / 'results.json'}", run_dir, trainer.global_step, "exploitation") from None
    finally:
        for w in writers.values():
            w.close()
    return TrainResult(records, run_dir, task.name, list(trainer.mpc.theta_names), settings, trainer)


# ----------------------------------------------------------------------------- helpers
class _StopOnSigint:
    """While active, the first Ctrl-C asks the loop to stop after the batch under way; a second one raises."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def _new_run_dir(logdir: Path, name: str) -> Path:
    logdir.mkdir(parents=True, exist_ok=True)
    run_dir, k = logdir / name, 1
    while True:
        try:
            run_dir.mkdir(exist_ok=False)
            return run_dir
        except FileExistsError:  # two runs started in the same second
            k += 1
            run_dir = logdir / f"{name}-{k}"


def _save_checkpoint(run_dir: Path, trainer: LockstepQLearning, run_config: Mapping, keep: int = 2) -> Path:
    """Write the trainer's whole state atomically: temporary file, fsync, rename."""
    path = run_dir / f"checkpoint_{trainer.global_step:08d}.pt"
    tmp = path.with_suffix(".pt.tmp")
    try:
        with open(tmp, "wb") as f:
            task_state = trainer.task.state_dict() if callable(getattr(trainer.task, "state_dict", None)) else None
            torch.save({"args": dict(run_config), "trainer": trainer.state_dict(), "task": task_state,
                        "python_random": random.getstate(), "numpy_random": np.random.get_state(),
                        "torch_random": torch.get_rng_state()}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk or a kill: the previous checkpoint stays the newest
        raise
    for old in sorted(run_dir.glob("checkpoint_*.pt"))[:-keep]:
        old.unlink()
    return path


def _newest_step(run_dir: Path) -> int:
    ckpts = sorted(run_dir.glob("checkpoint_*.pt"))
    return int(ckpts[-1].stem.split("_")[1]) if ckpts else 0


def read_run_config(run_dir: str | os.PathLike) -> dict:
    """The ``config.json`` of a run folder.

    Raises
    ------
    RunFolderError
        If the folder is not a run folder or its config.json is not a JSON object.
    """
    run_dir = Path(run_dir)
    config = run_dir / "config.json"
    if not run_dir.is_dir() or not config.is_file():
        raise RunFolderError(f"--resume {run_dir}: no config.json and checkpoint_*.pt in it (not a run folder)")
    try:
        saved = json.loads(config.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RunFolderError(f"--resume {run_dir}: config.json is not readable JSON ({err})") from err
    if not isinstance(saved, dict):
        raise RunFolderError(f"--resume {run_dir}: config.json must hold a JSON object")
    return saved


def _check_config(run_dir: Path, run_config: Mapping) -> dict:
    """The run folder's config.json, checked against ``run_config``."""
    saved = read_run_config(run_dir)
    if saved != dict(run_config):
        raise RunFolderError(f"--resume {run_dir}: its config.json belongs to another configuration than the "
                             "one given (resume with the run's own options)")
    return saved


def _load_checkpoint(run_dir: Path, saved: dict) -> dict | None:
    """The newest checkpoint of a run folder that is to be continued (None before the first)."""
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise RunFolderError(f"--resume {run_dir}: the folder is not writable (permission denied)")
    ckpts = sorted(run_dir.glob("checkpoint_*.pt"))
    if not ckpts:  # killed before its first checkpoint: nothing was done yet
        return None
    try:
        ckpt = torch.load(ckpts[-1], weights_only=False)
    except PermissionError as err:
        raise RunFolderError(f"--resume {run_dir}: checkpoint {ckpts[-1].name} is not readable "
                             "(permission denied)") from err
    except Exception as err:  # truncated or corrupted file
        hint = (f"; the previous checkpoint {ckpts[-2].name} is kept: delete {ckpts[-1].name} to resume from it"
                if len(ckpts) > 1 else "")
        raise RunFolderError(f"--resume {run_dir}: checkpoint {ckpts[-1].name} is unreadable "
                             f"({type(err).__name__}){hint}") from err
    if not isinstance(ckpt, dict) or ckpt.get("args") != saved:
        raise RunFolderError(f"--resume {run_dir}: checkpoint {ckpts[-1].name} belongs to another configuration "
                             f"than {run_dir / 'config.json'}")
    return ckpt


def _log_batch(writers: dict, trainer: LockstepQLearning, log, sps: float) -> None:
    """TensorBoard scalars of one batch, one sub-run per agent (x-axis: global_step).

    Each agent's scalars go into one event (one Summary with a value per tag, what
    ``add_scalar`` writes one at a time): 80 agents x 33 scalars cost ~0.3 s per batch
    through ``add_scalar``, which was 15 % of a batch of the 80-agent protocol.
    """
    from tensorboard.compat.proto.summary_pb2 import Summary

    step, b = log.global_step, trainer.b
    names = trainer.mpc.theta_names
    cols = {k: getattr(log, k).tolist() for k in ("cost", "update_norm", "perturbation_norm", "td_mean", "td_abs",
                                                  "variance_mean", "variance_std", "n_points", "theta",
                                                  "state_mean", "action_mean")}
    stats = trainer.mpc.solver_stats
    for i, agent in enumerate(trainer.agents):
        c = {k: v[i] for k, v in cols.items()}
        values = [("cost/batch", c["cost"]), ("cost/stage_mean", c["cost"] / b),
                  ("params/update_norm", c["update_norm"]), ("explore/perturbation_norm", c["perturbation_norm"]),
                  ("losses/td_error", c["td_mean"]), ("losses/td_abs", c["td_abs"])]
        if i in trainer.datasets:
            if not math.isnan(c["variance_mean"]):
                values += [("idw/variance_mean", c["variance_mean"]), ("idw/variance_std", c["variance_std"])]
            values.append(("idw/n_points", int(c["n_points"])))
        values += [(f"theta/{name}", c["theta"][j]) for j, name in enumerate(names)]
        values += [(f"rollout/state_{j}_mean", x) for j, x in enumerate(c["state_mean"])]
        values += [(f"rollout/action_{j}_mean", x) for j, x in enumerate(c["action_mean"])]
        values += [("charts/SPS", sps), ("solver/retries", stats["retries"]), ("solver/failures", stats["failures"])]
        summary = Summary(value=[Summary.Value(tag=tag, simple_value=float(x)) for tag, x in values])
        writers[agent.name]._get_file_writer().add_summary(summary, step)


def _figures(run_dir, writers, trainer, task, explo_s, explo_a, ex_states, ex_actions) -> None:
    """Figs. 3/5: exploration and exploitation trajectories, mean +- 2 std over seeds."""
    n, m = trainer.mpc.n_state, trainer.mpc.n_action
    s_names = list(getattr(task, "state_names", None) or [f"s{i}" for i in range(n)])
    a_names = [f"a{i}" for i in range(m)]
    stride = max(1, explo_s.shape[1] // 20000)
    groups_explo, groups_exploit = {}, {}
    sweep = len({sigma for _, sigma in trainer.groups}) > len({name for name, _ in trainer.groups})
    for (name, sigma), (_, rows) in trainer.groups.items():
        r = rows.cpu()
        label = f"{name} sigma={sigma:g}" if sweep else name
        groups_explo[label] = (explo_s[r, ::stride].numpy(), explo_a[r, ::stride].numpy())
        groups_exploit[label] = (ex_states[r].numpy(), ex_actions[r].numpy())
    first = writers[trainer.agents[0].name]
    for tag, groups in (("exploration", groups_explo), ("exploitation", groups_exploit)):
        fig = trajectory_figure(groups, f"{task.name}: {tag} (mean +- 2 std over seeds)", s_names, a_names)
        fig.savefig(run_dir / f"{tag}.png", dpi=90)
        first.add_figure(f"figures/{tag}", fig, trainer.global_step)
