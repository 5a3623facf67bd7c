"""The one list of training options: :class:`TrainOptions`.

Every option of a run is a field of :class:`TrainOptions`, named, typed,
defaulted, documented and checked here and nowhere else. What is derived from
it:

* :func:`torch_mpcrl.train`'s keywords (``train(task, alpha=0.05)`` is
  ``train(task, TrainOptions(alpha=0.05))``);
* the flags of ``train.py`` and the keys of its ``--config`` files
  (:mod:`torch_mpcrl.training.cli`);
* a run's ``config.json`` (:meth:`TrainOptions.saved`), which ``--resume`` reads back;
* the options a sweep may vary (:data:`SWEEPABLE`: the fields marked ``sweep``);
* the options a Ray trial gets (the same dataclass, pickled).

This module imports no torch: the command line parses and checks its flags
before the heavy imports.

Checks run once. A :class:`TrainOptions` that exists is valid on its own
(``__post_init__``: types, ranges, choices, finiteness); what needs the task
(``p`` below its batch length, the memory a run needs, a task over a fixed number
of envs, every combination of a sweep) is :meth:`TrainOptions.check`, which
:func:`torch_mpcrl.train` calls before it writes anything. A problem is an
:class:`OptionsError` listing every problem found; its messages name the options
as Python does (``alpha``) or, through :meth:`OptionsError.render`, as the
command line does (``--alpha``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import numbers
import os
import re
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

__all__ = [
    "TrainOptions",
    "OptionsError",
    "EXPLORER_NAMES",
    "EXPLORE_GROUPS",
    "PAPER_EXPLORERS",
    "SEED_MAX",
    "SWEEPABLE",
    "explore_choices",
    "explorer_names",
    "estimate_memory",
    "available_memory",
    "device_problem",
]

#: the explorers of :data:`torch_mpcrl.explore.EXPLORERS` (a test checks the two agree)
EXPLORER_NAMES = ("none", "action", "param", "variance", "variance-nograd", "variance-randdir")
PAPER_EXPLORERS = ("variance", "param", "action")
#: names for several explorers at once: the paper's three, plus the ablations
EXPLORE_GROUPS: dict[str, tuple[str, ...]] = {
    "all": PAPER_EXPLORERS,
    "all+nograd": PAPER_EXPLORERS + ("variance-nograd",),
    "all+ablations": PAPER_EXPLORERS + ("variance-nograd", "variance-randdir"),
}
SEED_MAX = 2**32 - 1  #: the largest seed numpy and the agents' generators take

ExploreName = Literal[
    "none", "action", "param", "variance", "variance-nograd", "variance-randdir", "all", "all+nograd", "all+ablations"
]


def explore_choices() -> list[str]:
    """Every value ``explore`` takes: an explorer of :data:`EXPLORER_NAMES` or a group of :data:`EXPLORE_GROUPS`."""
    return list(typing.get_args(ExploreName))


def explorer_names(explore: str) -> tuple[str, ...]:
    """The explorers that ``explore`` names (a group's members, or itself)."""
    return EXPLORE_GROUPS.get(explore, (explore,))


def _option(
    default: Any, help: str, *, saved: bool = True, sweep: bool = False, quiet: bool = False, **cli: Any
) -> Any:
    """A :class:`TrainOptions` field: its default, its one-line help (also the CLI's), whether it defines the
    run (``saved`` in config.json; the others say how to run it), whether a sweep may vary it, and whether
    config.json leaves it out at its default (``quiet``: the options added with the DPG learner, so that a
    Q-learning run's config.json, and the resume of an older run folder, stay as they were)."""
    return dataclasses.field(
        default=default, metadata={"help": help, "saved": saved, "sweep": sweep, "quiet": quiet, "cli": cli}
    )


class OptionsError(ValueError):
    """Options that cannot run; ``problems`` lists every one, each a message about the options it names.

    Attributes
    ----------
    problems : list of str
        Messages in which an option's name stands in braces, e.g. ``"{alpha} must be > 0; got 0"``.
    """

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__(self.render())

    def render(self, flag: Callable[[str], str] = lambda name: name, sep: str = "; ") -> str:
        """The messages with each option's name spelled by ``flag`` (the CLI passes ``--max-samples`` style)."""
        names = _Names(flag)
        return sep.join(p.format_map(names) for p in self.problems)


class _Names(dict):
    def __init__(self, flag: Callable[[str], str]) -> None:
        super().__init__()
        self.flag = flag

    def __missing__(self, key: str) -> str:
        return self.flag(key)


def _v(x: Any) -> str:
    """``repr(x)`` safe inside a message template."""
    return repr(x).replace("{", "{{").replace("}", "}}")


@dataclasses.dataclass(frozen=True)
class TrainOptions:
    """The options of a training run (Algorithm 1); ``None`` means the task's default (``task.defaults``).

    Every field is documented in its ``help`` metadata, which is also the help of
    its ``train.py`` flag. Fields marked ``saved`` define the run and go into its
    ``config.json``; the others (``logdir``, ``progress``, ``ray``,
    ``agents_per_worker``) say where and how to run it.

    Raises
    ------
    OptionsError
        At construction, for every option that is out of range, not finite, of the
        wrong type or not one of its choices (all of them in one message).

    Examples
    --------
    >>> TrainOptions(explore="all", seeds=5).agents_per_explorer
    5
    >>> TrainOptions(alpha=0.0)
    Traceback (most recent call last):
    ...
    torch_mpcrl.training.options.OptionsError: alpha must be a finite number > 0; got 0.0
    """

    learner: Literal["qlearning", "dpg"] = _option(
        "qlearning",
        "learning rule: Q-learning (14) as in the paper, or LSTD deterministic policy gradient with the MPC as "
        "actor (Gros and Zanon 2019; one update per batch, docs/how-to/dpg.md)",
        quiet=True,
    )
    explore: ExploreName = _option(
        "variance",
        "explorer; 'all' runs the paper's three (variance, param, action) in lockstep, 'all+nograd' "
        "adds the ablation variance-nograd, 'all+ablations' every ablation; 'none' acts greedily (no exploration, "
        "a control)",
    )
    seeds: int = _option(1, "number of seeds per explorer")
    seed: int = _option(0, "first seed (agents use seed, seed+1, ...), in [0, 2**32 - 1]")
    sigma: tuple[float, ...] | None = _option(
        None,
        "noise level sigma_a or sigma_p, or several distinct values for a sweep (the CLI takes them "
        "comma-separated); default: the task's for each explorer",
    )
    batches: int | None = _option(None, "number of batches (LQR 25 x 200 steps; cartpole 1000 episodes x 300 steps)")
    alpha: float | None = _option(None, "learning rate of (14) (LQR 0.1 as in the paper; cartpole 0.05)", sweep=True)
    p: int | None = _option(None, "steps of the V-targets (26) (LQR 10, cartpole 110)", sweep=True)
    max_samples: int | None = _option(None, "M_max, the size of the IDW data set (27) (5000)", sweep=True)
    update: Literal["step", "batch", "gauss-newton"] | None = _option(
        None,
        "theta~ update of (14): every step (literal; LQR default), the batch mean applied at the boundary "
        "(cartpole default), or a Gauss-Newton step",
        sweep=True,
    )
    noise_scale: Literal["absolute", "normalised"] = _option(
        "absolute", "parameter noise on theta itself, or scaled by half the width of the parameter bounds", sweep=True
    )
    weighting: Literal["exp", "inverse"] = _option(
        "exp", "IDW weighting function: (21) exp(-d^2)/d^2, or (20) 1/d^2", sweep=True
    )
    variance_states: Literal["batch_start", "previous_batch"] = _option(
        "batch_start",
        "where the variance gradient (29) is evaluated: the state at the batch start (literal), or "
        "averaged over the previous batch's states",
        sweep=True,
    )
    beta_a: float = _option(
        1.0, "GLIE decay of the variance perturbation, beta = beta_a exp(-omega k) (V-B)", sweep=True
    )
    omega: float = _option(0.0, "GLIE decay rate omega per step: k is the global step at the batch start", sweep=True)
    saturation: Literal["componentwise", "norm", "max"] = _option(
        "componentwise", "reading of the saturation of the variance gradient in (29)-(30)", sweep=True
    )
    optimizer: Literal["sgd", "momentum", "adam"] = _option(
        "sgd", "optimiser of the theta~ update (sgd is (14) exactly)", sweep=True
    )
    project_bounds: bool = _option(False, "project theta~ onto the parameter bounds after each update", sweep=True)
    gn_regularisation: float = _option(1e-6, "relative regulariser of --update gauss-newton", sweep=True)
    dpg_ridge: float = _option(
        1e-6, "with --learner dpg: ridge regulariser of the LSTD solves for v and w", sweep=True, quiet=True
    )
    dpg_degree: int = _option(
        2, "with --learner dpg: largest degree of the monomials of the state that are the critic's features", quiet=True
    )
    dpg_natural: bool = _option(
        False,
        "with --learner dpg: step along the natural policy gradient, the advantage weights w (the Fisher matrix "
        "mean J J' maps w to the gradient)",
        sweep=True,
        quiet=True,
    )
    exploitation_steps: int | None = _option(None, "steps of the final noise-free run (LQR 20, cartpole 100)")
    save_every: int = _option(25, "write a checkpoint every this many batches (and at the end)")
    sweep: Mapping[str, tuple] | None = _option(
        None,
        "OPTION=V1,V2,... sweeps an open choice in one run (repeatable: every combination), e.g. "
        "saturation=componentwise,norm,max; needs ray; agents are named variance_saturation-norm_seed0",
    )
    logdir: str | os.PathLike = _option("runs", "parent folder of the run folder", saved=False)
    progress: bool = _option(True, "show a progress bar", saved=False)
    ray: str | None = _option(
        None,
        "spread the agents over Ray (pip install -e '.[ray]'): '' starts a local Ray, 'auto' joins the "
        "cluster running here, HOST:PORT another; one Ray Tune trial per group of agents_per_worker agents",
        saved=False,
        nargs="?",
        const="",
        metavar="ADDRESS",
    )
    agents_per_worker: int = _option(1, "with ray: agents trained in lockstep in one trial (one CPU)", saved=False)
    device: str | None = _option(
        None,
        "torch device of the MPC solves and the trainer's tensors (cpu, cuda, cuda:1, mps, ...); default: the "
        "device of the task's MPC, the CPU for the built-in tasks. The task's step() and stage_cost() get and "
        "return tensors on the task's own device (that of task.action_low)",
        saved=False,
    )

    def __post_init__(self) -> None:
        set_ = object.__setattr__.__get__(self)  # frozen: normalise once, here
        hints = _hints()
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if _is_real(v) and float in _parts(hints[f.name]) and not isinstance(v, float):
                set_(f.name, float(v))  # 1 -> 1.0 where a number is expected
        if isinstance(self.logdir, os.PathLike):
            set_("logdir", os.fspath(self.logdir))
        if self.sigma is not None:
            set_("sigma", _sigmas(self.sigma))
        if self.sweep is not None and isinstance(self.sweep, Mapping):
            set_("sweep", {str(k).replace("-", "_"): (tuple(v) if _is_list(v) else v) for k, v in self.sweep.items()})
        problems = self._problems()
        if problems:
            raise OptionsError(problems)

    # ------------------------------------------------------------------ derived
    @property
    def agents_per_explorer(self) -> int:
        """Agents of each explorer: ``seeds`` times the number of sigmas."""
        return self.seeds * len(self.sigma or (None,))

    def agent_count(self) -> int:
        """Agents of the run: explorers x sigmas x seeds x sweep combinations."""
        return len(explorer_names(self.explore)) * self.agents_per_explorer * len(self.combinations())

    def combinations(self) -> list[tuple[tuple[str, Any], ...]]:
        """The sweep's combinations as ``((option, value), ...)`` tuples, in order; ``[()]`` without a sweep."""
        if not self.sweep:
            return [()]
        return [tuple(zip(self.sweep, combo)) for combo in itertools.product(*self.sweep.values())]

    def saved(self) -> dict[str, Any]:
        """The options that define the run, as JSON values (what ``config.json`` records)."""
        out = {}
        for f in dataclasses.fields(self):
            if f.metadata["saved"]:
                v = getattr(self, f.name)
                if f.metadata["quiet"] and v == f.default:
                    continue
                out[f.name] = (
                    list(v)
                    if isinstance(v, tuple)
                    else ({k: list(x) for k, x in v.items()} if isinstance(v, Mapping) else v)
                )
        return out

    @classmethod
    def from_saved(cls, saved: Mapping[str, Any], **how: Any) -> TrainOptions:
        """The options of a ``config.json`` (:meth:`saved`), with the non-saved fields ``how``.

        Raises
        ------
        OptionsError
            For a key that is no saved option, or a value that does not check.
        """
        names = {f.name for f in dataclasses.fields(cls) if f.metadata["saved"]}
        unknown = sorted(set(saved) - names)
        if unknown:
            raise OptionsError([f"unknown option(s) {_v(unknown)}"])
        return cls(**dict(saved), **how)

    # ------------------------------------------------------------------ checks
    def _problems(self) -> list[str]:
        """Everything that is wrong without a task, one message each."""
        out: list[str] = []
        hints = _hints()
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("sigma", "sweep"):
                continue
            if not any(_accepts(t, v) for t in _parts(hints[f.name])):
                out.append(f"{{{f.name}}} must be {_describe(hints[f.name])}; got {_v(v)}")
        if out:
            return out
        if self.seeds < 1:
            out.append(f"{{seeds}} must be an integer >= 1; got {self.seeds!r}")
        if not 0 <= self.seed <= SEED_MAX:
            out.append(f"{{seed}} must be an integer in [0, 2**32 - 1]; got {self.seed!r}")
        elif self.seeds >= 1 and self.seed + self.seeds - 1 > SEED_MAX:
            out.append(f"{{seed}} + {{seeds}} - 1 = {self.seed + self.seeds - 1} exceeds 2**32 - 1, the largest seed")
        sig = self.sigma
        if sig is not None:
            if not isinstance(sig, tuple) or not sig or not all(math.isfinite(s) and s >= 0 for s in sig):
                out.append(f"{{sigma}} must be finite numbers >= 0 (several for a sweep); got {_v(_raw(sig))}")
            elif len(set(sig)) < len(sig):
                twice = next(s for s in sig if sig.count(s) > 1)
                out.append(f"{{sigma}} lists {twice:g} more than once (each sigma is one group of agents)")
        for name in ("batches", "p", "max_samples", "exploitation_steps", "save_every", "agents_per_worker"):
            v = getattr(self, name)
            if v is not None and v < 1:
                out.append(f"{{{name}}} must be an integer >= 1; got {v!r}")
        if self.alpha is not None and not (math.isfinite(self.alpha) and self.alpha > 0):
            out.append(f"{{alpha}} must be a finite number > 0; got {self.alpha!r}")
        if self.device is not None and not _DEVICE.fullmatch(self.device):
            out.append(f"{{device}} must name a torch device such as cpu, cuda or cuda:1; got {_v(self.device)}")
        if self.dpg_degree < 0:
            out.append(f"{{dpg_degree}} must be an integer >= 0; got {self.dpg_degree!r}")
        if self.learner == "qlearning":
            dpg = [f for f in dataclasses.fields(self) if f.name.startswith("dpg_")]
            changed = [f.name for f in dpg if getattr(self, f.name) != f.default]
            out += [f"{{{name}}} is an option of {{learner}} dpg (the learner is qlearning)" for name in changed]
        if self.learner == "dpg" and self.update is not None:
            out.append(
                f"{{update}} is an option of Q-learning; --learner dpg updates once per batch (got {self.update!r})"
            )
        for name in ("beta_a", "omega", "gn_regularisation", "dpg_ridge"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                out.append(f"{{{name}}} must be a finite number >= 0; got {v!r}")
        return out + self._sweep_problems()

    def _sweep_problems(self) -> list[str]:
        sweep = self.sweep
        if sweep is None:
            return []
        if not isinstance(sweep, Mapping) or not sweep:
            return [
                f"{{sweep}} must map options to lists of values, e.g. {{{{'saturation': ['norm', 'max']}}}}; "
                f"got {_v(sweep)}"
            ]
        out = (
            []
            if self.ray is not None
            else [
                "{sweep} runs its combinations as Ray groups: add {ray} (without an address it starts a local Ray on "
                "this machine), or run one process per combination"
            ]
        )
        for key, values in sweep.items():
            if key not in SWEEPABLE:
                out.append(f"{{sweep}}: {_v(key)} cannot be swept; choose from {_v(list(SWEEPABLE))}")
            elif not isinstance(values, tuple) or not values:
                out.append(f"{{sweep}}: {key} needs a non-empty list of values; got {_v(values)}")
            elif any(values.count(v) > 1 for v in values):
                out.append(f"{{sweep}}: {key} lists a value more than once ({_v(list(values))})")
        if out:
            return out
        seen: list[str] = []
        for combo in self.combinations():
            try:
                dataclasses.replace(self, sweep=None, ray=self.ray, **dict(combo))
            except OptionsError as err:
                where = ", ".join(f"{k}={v}" for k, v in combo).replace("{", "{{").replace("}", "}}")
                seen += [f"{{sweep}} ({where}): {p}" for p in err.problems if p not in seen]
        return seen

    def check(self, task: Any) -> None:
        """Check what depends on the task; :func:`torch_mpcrl.train` calls it before writing anything.

        Raises
        ------
        OptionsError
            ``p`` not below the task's batch length, a run that does not fit in the
            memory available, or a task over a fixed number of envs that does not
            match the number of agents (every combination of a sweep is checked).
        """
        out: list[str] = []
        for combo in self.combinations():
            opts = dataclasses.replace(self, sweep=None, **dict(combo)) if combo else self
            where = ("{sweep} (" + ", ".join(f"{k}={v}" for k, v in combo) + "): ") if combo else ""
            out += [where + p for p in opts._task_problems(task) if where + p not in out]
        if out:
            raise OptionsError(out)

    def _task_problems(self, task: Any) -> list[str]:
        out = []
        b = int(task.batch_length)
        fixed = getattr(task, "num_envs", None)  # a task over a fixed number of envs, one per agent
        agents = len(explorer_names(self.explore)) * self.agents_per_explorer
        if fixed is not None and agents != fixed:
            out.append(
                f"the task has {fixed} env(s), one per agent, but this run has {agents} agents (explorers x "
                "sigmas x {seeds}); give from_gymnasium an env factory to match any run"
            )
        device = device_problem(self.device) if self.device is not None else None
        if device is not None:
            out.append(device)
        p = self.p or task.defaults.p_step
        if not 1 <= p < b:
            out.append(f"{{p}} must satisfy 1 <= p < batch length {b}; got {p}")
        need, have = estimate_memory(task, self), available_memory()
        if have is not None and need > have:
            out.append(
                f"this run needs about {need / 2**30:.3g} GiB of memory (agents x steps kept for the "
                f"figures, IDW data sets of {{max_samples}} points), more than the {have / 2**30:.3g} GiB "
                "available: lower {seeds}, {batches} or {max_samples}"
            )
        return out


SWEEPABLE: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(TrainOptions) if f.metadata["sweep"])
"""The options a sweep (``train(..., sweep=...)``, ``train.py --sweep``) may vary across the agents of one run."""


def device_problem(device: str) -> str | None:
    """Why torch cannot compute on ``device`` here (a message naming {device}), or None if it can."""
    import torch  # not at the top: the CLI parses and checks its flags before torch is imported

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as err:
        return f"{{device}} {device!r} is no torch device ({err})"
    build = f"torch {torch.__version__}"
    if dev.type == "cuda" and not torch.cuda.is_available():
        return (
            f"{{device}} {device!r}: CUDA is not available to this torch ({build}); install a CUDA build of torch, "
            "or leave {device} unset to train on the CPU"
        )
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        return f"{{device}} {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
    if dev.type == "meta":
        return "{device} 'meta' holds no data; name a device that computes (cpu, cuda, ...)"
    try:
        torch.empty(1, device=dev)
    except (RuntimeError, AssertionError) as err:
        reason = str(err).splitlines()[0].split(". ")[0]  # torch's first sentence; the rest lists its backends
        return f"{{device}} {device!r} is not usable with {build}: {reason}"
    return None


def estimate_memory(task: Any, options: TrainOptions) -> int:
    """A lower bound on the bytes a run holds at once (what it certainly allocates).

    Counts the per-agent exploration history kept for the figures (float32
    states and actions of every step, twice at the end), the IDW buffers of the
    variance agents (M_max x (p + n), eight arrays' worth), the batch tensors and
    a per-agent overhead (its random generator, about 5 kB).
    """
    names = explorer_names(options.explore)
    per = options.agents_per_explorer
    agents = len(names) * per
    variance_agents = sum(n.startswith("variance") for n in names) * per
    mpc = task.mpc
    n, m, p = mpc.n_state, mpc.n_action, mpc.theta.numel()
    b = int(task.batch_length)
    batches = options.batches or task.defaults.total_batches
    max_samples = options.max_samples or task.defaults.idw_max_points
    steps = options.exploitation_steps or task.defaults.exploitation_steps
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


# ----------------------------------------------------------------------------- types of the fields
_DEVICE = re.compile(r"[a-z][a-z_0-9]*(:[0-9]+)?")  # torch.device's spelling: type[:index]
_HINTS: dict[str, Any] = {}


def _hints() -> dict[str, Any]:
    if not _HINTS:
        _HINTS.update(typing.get_type_hints(TrainOptions))
    return _HINTS


def _parts(tp: Any) -> tuple:
    return (
        typing.get_args(tp)
        if typing.get_origin(tp) in (typing.Union, getattr(__import__("types"), "UnionType"))
        else (tp,)
    )


def _is_real(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _is_list(x: Any) -> bool:
    return isinstance(x, (list, tuple))


def _accepts(t: Any, value: Any) -> bool:
    if t is type(None):
        return value is None
    if typing.get_origin(t) is Literal:
        return isinstance(value, str) and value in typing.get_args(t)
    if t is bool:
        return isinstance(value, bool)
    if t is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if t is float:
        return _is_real(value)
    if t is str:
        return isinstance(value, str)
    return True  # sigma, sweep: checked on their own


def _describe(tp: Any) -> str:
    words = {int: "an integer", float: "a number", str: "a string", bool: "true or false", type(None): "null"}
    return " or ".join(
        "one of " + ", ".join(repr(a) for a in typing.get_args(t))
        if typing.get_origin(t) is Literal
        else words.get(t, str(t))
        for t in _parts(tp)
    )


def _raw(sig: Any) -> Any:
    return list(sig) if isinstance(sig, tuple) else sig


def _sigmas(sigma: Any) -> Any:
    """``0.1`` -> (0.1,); ``[0.05, 0.1]`` -> (0.05, 0.1); ``"0.05,0.1"`` -> (0.05, 0.1); anything else as it is
    (and refused by the check)."""
    try:
        if isinstance(sigma, str):
            return tuple(float(x) for x in sigma.split(",") if x.strip())
        if _is_real(sigma):
            return (float(sigma),)
        if _is_list(sigma) and all(_is_real(x) for x in sigma):
            return tuple(float(x) for x in sigma)
    except ValueError:
        pass
    return sigma
