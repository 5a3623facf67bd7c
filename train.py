"""Train MPC-based Q-learning agents with the paper's explorers (Algorithm 1).

    python train.py --env cartpole --explore variance
    python train.py --env lqr --explore all --seeds 5      # Table I
    python train.py --env mypackage.mymodule:make_task      # your own Task
    tensorboard --logdir runs

Every (explorer, seed) agent runs in lockstep in this one process: one batched
MPC call per step for all of them. The run folder ``runs/<env>-<explore>-<time>/``
holds one TensorBoard sub-run per agent, ``results.json``, the figures and the
checkpoints (``--resume RUN_DIR`` continues a run). This file is the command
line over ``torch_mpcrl.train`` (torch_mpcrl/training.py, which reads top to
bottom as one run does); every flag and config value is checked before
anything is written.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":  # Ctrl-C while the imports below load (seconds): one line, exit 130, nothing written
    import os
    import signal

    def _interrupted_at_start_up(signum, frame):
        os.write(2, b"train.py: interrupted during start-up; nothing was written\n")
        os._exit(130)  # at once: an import cut short can leave a module half-made and fail in another way

    signal.signal(signal.SIGINT, _interrupted_at_start_up)

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import signal  # noqa: E402
import types  # noqa: E402
import typing  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Literal  # noqa: E402

import torch  # noqa: E402

from torch_mpcrl.envs import ENVS, make  # noqa: E402
from torch_mpcrl.cluster import GroupFailed  # noqa: E402
from torch_mpcrl.qlearning import TrainingError  # noqa: E402
from torch_mpcrl.task import check_task  # noqa: E402
from torch_mpcrl.training import (PAPER_EXPLORERS, Interrupted, RunFolderError, agent_specs,  # noqa: E402,F401
                                  build_trainer, check_options, check_sweep, explore_choices, read_run_config,
                                  train)

ExploreName = Literal[tuple(explore_choices())]  # every explorer of torch_mpcrl.explore.EXPLORERS, and the groups


def _arg(default, help: str):
    """A TrainArgs field with its help text (the CLI is generated from the fields)."""
    return dataclasses.field(default=default, metadata={"help": help})


@dataclasses.dataclass
class TrainArgs:
    """Command-line arguments; ``None`` means the task's default (its ``defaults``)."""

    env: str = _arg("cartpole", "the task: 'lqr' (eqs. 32-36), 'cartpole' (37-41), or package.module:factory, "
                                "a function returning your torch_mpcrl.Task (given --task-option values)")
    explore: ExploreName = _arg("variance", "explorer; 'all' runs the paper's three (variance, param, action) in lockstep, 'all+nograd' adds the ablation variance-nograd, 'all+ablations' every ablation")
    seeds: int = _arg(1, "number of seeds per explorer")
    seed: int = _arg(0, "first seed (agents use seed, seed+1, ...), in [0, 2**32 - 1]")
    sigma: str | None = _arg(None, "noise level sigma_a or sigma_p, or a comma-separated list of distinct values for a sweep (default: the paper's best for each explorer)")
    batches: int | None = _arg(None, "number of batches (LQR 25 x 200 steps; cartpole 1000 episodes x 300 steps)")
    alpha: float | None = _arg(None, "learning rate of (14) (LQR 0.1 as in the paper; cartpole 0.05, the paper's 0.5 diverges, see envs/cartpole.py)")
    p: int | None = _arg(None, "steps of the V-targets (26) (LQR 10, cartpole 110)")
    max_samples: int | None = _arg(None, "M_max, the size of the IDW data set (27) (5000)")
    update: Literal["step", "batch", "gauss-newton"] | None = _arg(None, "theta~ update of (14): every step (literal; LQR default), the batch mean applied at the boundary (cartpole default), or a Gauss-Newton step")
    stage_cost_scale: float | None = _arg(None, "LQR only: MPC stage weights of (36), 1.0 as printed or 0.5 to match L's 1/2")
    noise_scale: Literal["absolute", "normalised"] = _arg("absolute", "parameter noise on theta itself, or scaled by half the width of the parameter bounds")
    weighting: Literal["exp", "inverse"] = _arg("exp", "IDW weighting function: (21) exp(-d^2)/d^2, or (20) 1/d^2")
    variance_states: Literal["batch_start", "previous_batch"] = _arg("batch_start", "where the variance gradient (29) is evaluated: the state at the batch start (literal), or averaged over the previous batch's states")
    beta_a: float = _arg(1.0, "GLIE decay of the variance perturbation, beta = beta_a exp(-omega k) (section V-B)")
    omega: float = _arg(0.0, "GLIE decay rate omega")
    saturation: Literal["componentwise", "norm", "max"] = _arg("componentwise", "saturation of the variance gradient in (29)-(30)")
    optimizer: Literal["sgd", "adam", "momentum"] = _arg("sgd", "optimiser of the theta~ update (sgd is (14) exactly)")
    project_bounds: bool = _arg(False, "project theta~ onto the parameter bounds after each update")
    gn_regularisation: float = _arg(1e-6, "relative regulariser of --update gauss-newton")
    exploitation_steps: int | None = _arg(None, "steps of the final noise-free run (LQR 20, cartpole 100)")
    sweep: dict = _arg(None, "OPTION=V1,V2,... sweeps an open choice in one run (repeatable: every combination), e.g. --sweep saturation=componentwise,norm,max; needs --ray (alone: a local Ray); agents are named variance_saturation-norm_seed0")
    task_options: dict = _arg(None, "KEY=VALUE passed to the task (a Config field of lqr/cartpole, a keyword of your factory); VALUE is read as JSON, else as a string; repeatable")
    config: str | None = _arg(None, "a .json or .toml file of settings: keys are these flags' names (with _ or -), and a 'task' table of task options; flags given on the command line win")
    logdir: str = _arg("runs", "parent folder of the run folder")
    save_every: int = _arg(25, "write a checkpoint every this many batches (and at the end)")
    resume: str | None = _arg(None, "continue the run in this run folder from its latest checkpoint")
    progress: bool = _arg(True, "show a progress bar (--no-progress to hide it)")
    threads: int = _arg(1, "torch CPU threads, at most the CPUs this process may use; the MPC's small batched kernels run fastest on 1 (benchmarks/README.md)")
    ray: str | None = dataclasses.field(default=None, metadata={
        "help": "spread the agents over Ray (pip install -e '.[ray]'): --ray alone starts a local Ray, --ray auto "
                "joins the cluster running here, --ray HOST:PORT another; one Ray Tune trial per group of "
                "--agents-per-worker agents", "nargs": "?", "const": "", "metavar": "ADDRESS"})
    agents_per_worker: int = _arg(1, "with --ray: agents trained in lockstep in one trial (one CPU)")

    def __post_init__(self) -> None:
        if self.task_options is None:
            self.task_options = {}
        if self.sweep is None:
            self.sweep = {}


#: fields not part of a run's configuration (what --resume may still set, or what was merged in)
_NOT_SAVED = ("resume", "progress", "threads", "config", "ray", "agents_per_worker")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, ``train.py: error: ...``, exit code 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"train.py: error: {message}\n")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows '(default: ...)' except for the flags whose default is the task's (``None``)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        return action.help if action.default in (None, {}) else super()._get_help_string(action)


def _parser() -> argparse.ArgumentParser:
    hints = typing.get_type_hints(TrainArgs)
    parser = _Parser(prog="train.py", description=__doc__.split("\n\n")[0], formatter_class=_HelpFormatter)
    for f in dataclasses.fields(TrainArgs):
        flag, tp = "--" + f.name.replace("_", "-"), hints[f.name]
        kwargs: dict = {"default": f.default, "help": f.metadata["help"],
                        **{k: f.metadata[k] for k in ("nargs", "const", "metavar") if k in f.metadata}}
        if f.name == "task_options":
            parser.add_argument("--task-option", dest="task_options", action="append", metavar="KEY=VALUE",
                                type=_key_value, default=None, help=f.metadata["help"])
            continue
        if f.name == "sweep":
            parser.add_argument("--sweep", dest="sweep", action="append", metavar="OPTION=V1,V2",
                                type=_key_values, default=None, help=f.metadata["help"])
            continue
        if tp is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kwargs)
            continue
        inner = next(a for a in (typing.get_args(tp) or (tp,)) if a is not type(None))
        if typing.get_origin(tp) is Literal or typing.get_origin(inner) is Literal:
            kwargs["choices"] = list(typing.get_args(tp if typing.get_origin(tp) is Literal else inner))
        else:
            kwargs["type"] = inner
        parser.add_argument(flag, **kwargs)
    return parser


def _key_value(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE; got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


def _key_values(text: str) -> tuple[str, list]:
    """``saturation=norm,max`` -> ("saturation", ["norm", "max"]); each value read as JSON, else a string."""
    key, sep, values = text.partition("=")
    if not sep or not key.strip() or not values.strip():
        raise argparse.ArgumentTypeError(f"expected OPTION=V1,V2,...; got {text!r}")
    return key.strip().replace("-", "_"), [_key_value(f"v={v.strip()}")[1] for v in values.split(",")]


def parse_args(argv: list[str] | None = None) -> TrainArgs:
    """Build the CLI from :class:`TrainArgs` (one flag per field); bad values exit with code 2.

    ``--config FILE`` sets defaults first, the flags given win. Every value is
    checked up front (:func:`validate`); nothing is written before.
    """
    parser = _parser()
    first = parser.parse_args(argv)
    if first.config is not None:
        try:
            from_file = load_config(Path(first.config))
        except ValueError as err:
            parser.error(str(err))
        parser.set_defaults(**{k: v for k, v in from_file.items() if k not in ("task_options", "sweep")})
        ns = parser.parse_args(argv)
        ns.task_options = {**from_file.get("task_options", {}), **dict(ns.task_options or [])}
        ns.sweep = {**from_file.get("sweep", {}), **dict(ns.sweep or [])}
    else:
        ns = first
        ns.task_options = dict(ns.task_options or [])
        ns.sweep = dict(ns.sweep or [])
    args = TrainArgs(**vars(ns))
    problems = validate(args)
    if problems:
        parser.error(problems[0])
    return args


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _accepts(t, value: Any) -> bool:
    if t is type(None):
        return value is None
    if typing.get_origin(t) is Literal:
        return isinstance(value, str) and value in typing.get_args(t)
    if t is bool:
        return isinstance(value, bool)
    if t is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if t is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if t in (str, dict):
        return isinstance(value, t)
    return False


def _parts(tp) -> tuple:
    return typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)


def _check_value(name: str, value: Any, where: str) -> Any:
    """One config value against the type of its TrainArgs field; ValueError naming it if it does not fit."""
    tp = typing.get_type_hints(TrainArgs)[name]
    if not any(_accepts(t, value) for t in _parts(tp)):
        raise ValueError(f"{where}: {name} = {value!r} is not valid (expected {_describe(tp)})")
    if float in _parts(tp) and isinstance(value, int):
        return float(value)
    return value


def _describe(tp) -> str:
    words = {int: "an integer", float: "a number", str: "a string", bool: "true or false", dict: "a table",
             type(None): "null"}
    return " or ".join("one of " + ", ".join(repr(a) for a in typing.get_args(t))
                       if typing.get_origin(t) is Literal else words.get(t, str(t)) for t in _parts(tp))


def load_config(path: Path) -> dict:
    """Settings from a ``--config`` file (.json or .toml): TrainArgs fields, and ``task`` options.

    Raises
    ------
    ValueError
        One line naming the file and what is wrong (unreadable, unknown key, bad value).
    """
    try:
        text = path.read_bytes()
    except OSError as err:
        raise ValueError(f"--config {path}: cannot be read ({err.strerror or err})") from err
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            raw = tomllib.loads(text.decode())
        else:
            raw = json.loads(text)
    except Exception as err:  # tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError
        raise ValueError(f"--config {path}: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'} "
                         f"({str(err).splitlines()[0]})") from err
    if not isinstance(raw, dict):
        raise ValueError(f"--config {path}: must hold a table/object of settings")
    names = {f.name for f in dataclasses.fields(TrainArgs)} - {"config", "task_options", "resume"}
    out: dict = {}
    for key, value in raw.items():
        name = str(key).replace("-", "_")
        if name in ("task", "task_options"):
            if not isinstance(value, dict):
                raise ValueError(f"--config {path}: '{key}' must be a table of task options")
            out["task_options"] = dict(value)
            continue
        if name == "sweep":  # a table OPTION = [values], option names with - or _
            if not isinstance(value, dict) or not all(isinstance(v, list) for v in value.values()):
                raise ValueError(f"--config {path}: 'sweep' must be a table of option = [values]")
            out["sweep"] = {str(k).replace("-", "_"): list(v) for k, v in value.items()}
            continue
        if name not in names:
            raise ValueError(f"--config {path}: unknown setting {key!r}; expected some of {sorted(names)} or 'task'")
        if name == "sigma" and isinstance(value, list) and all(_accepts(float, v) for v in value):
            value = ",".join(repr(float(v)) for v in value)  # a sweep as a list
        elif name == "sigma" and _accepts(float, value):
            value = repr(float(value))
        out[name] = _check_value(name, value, f"--config {path}")
    return out


def validate(args: TrainArgs) -> list[str]:
    """Every problem with the arguments (range, finiteness, duplicates, memory, threads, folders)."""
    out = []
    for name in ("alpha", "beta_a", "omega", "stage_cost_scale", "gn_regularisation"):
        v = getattr(args, name)
        if v is not None and not math.isfinite(v):
            out.append(f"{_flag(name)} must be a finite number; got {v}")
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if not 1 <= args.threads <= cpus:
        out.append(f"--threads must be between 1 and {cpus} (the CPUs this process may use); got {args.threads}")
    if args.stage_cost_scale is not None and (args.env != "lqr" or not args.stage_cost_scale > 0):
        out.append("--stage-cost-scale applies to --env lqr only and must be > 0")
    if args.resume is None:
        problem = _writable_folder(Path(args.logdir))
        if problem:
            out.append(f"--logdir {args.logdir} {problem}")
    if out:
        return out
    try:
        task = make_task(args)
    except ValueError as err:
        return [str(err)]
    options = {f: getattr(args, f) for f in ("explore", "seeds", "seed", "sigma", "batches", "alpha", "p",
                                             "max_samples", "update", "noise_scale", "weighting",
                                             "variance_states", "beta_a", "omega", "saturation", "optimizer",
                                             "project_bounds", "gn_regularisation", "exploitation_steps",
                                             "save_every")}
    from torch_mpcrl.cluster import check_cluster_options

    out = check_options(task, options, flag=_flag) + check_cluster_options(args.ray, args.agents_per_worker, _flag)
    if args.sweep:
        out += check_sweep(task, options, args.sweep, args.ray is not None or args.resume is not None, flag=_flag)
    return out


def _writable_folder(path: Path) -> str | None:
    """Why ``path`` cannot be (made) a writable folder, or None; creates nothing."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        return "is not a writable folder" + ("" if probe == path else f" ({probe} is a file)")
    if not os.access(probe, os.W_OK | os.X_OK):
        return "is not a writable folder (permission denied)"
    return None


_TASKS: dict[str, Any] = {}  # tasks built while checking the arguments, reused by the run


def make_task(args: TrainArgs):
    """The task of ``--env``: a built-in (its Config fields as task options) or ``module:factory``.

    Raises
    ------
    ValueError
        One line: unknown env, a module or factory that cannot be loaded, bad task options, or a result
        that is not a ``torch_mpcrl.Task``.
    """
    options = dict(args.task_options)
    if args.stage_cost_scale is not None:
        options["stage_cost_scale"] = args.stage_cost_scale
    key = json.dumps([args.env, options], sort_keys=True, default=repr)
    if key not in _TASKS:
        _TASKS[key] = _make_task(args.env, options)
    return _TASKS[key]


def _make_task(env: str, options: dict):
    if ":" not in env:
        if env not in ENVS:
            raise ValueError(f"--env {env!r}: expected one of {sorted(ENVS)} or package.module:factory")
        try:
            return make(env, **options)
        except (TypeError, ValueError) as err:
            raise ValueError(f"--env {env}: {err}") from err
    module_name, _, attr = env.partition(":")
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())  # a user's module next to where they run train.py
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"--env {env}: cannot import {module_name!r} ({err})") from err
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ValueError(f"--env {env}: {module_name} has no function {attr!r}")
    try:
        task = factory(**options)
    except (TypeError, ValueError) as err:
        raise ValueError(f"--env {env}: the factory refused its options {options}: {err}") from err
    try:
        check_task(task)
    except (TypeError, ValueError) as err:
        raise ValueError(f"--env {env}: {err}") from err
    return task


def parse_sigmas(text: str) -> list[float]:
    """``"0.1"`` -> [0.1]; ``"0.05,0.1,0.2"`` -> a sweep (ValueError for non-numbers)."""
    return [float(x) for x in text.split(",") if x.strip()]


def run_config(args: TrainArgs) -> dict:
    """The configuration that defines a run (what --resume restores), as a dict."""
    d = dataclasses.asdict(args)
    return {k: v for k, v in d.items() if k not in _NOT_SAVED}


def _train_kwargs(args: TrainArgs) -> dict:
    return dict(explore=args.explore, seeds=args.seeds, seed=args.seed,
                sigma=parse_sigmas(args.sigma) if args.sigma is not None else None, batches=args.batches,
                alpha=args.alpha, p=args.p, max_samples=args.max_samples, update=args.update,
                noise_scale=args.noise_scale, weighting=args.weighting, variance_states=args.variance_states,
                beta_a=args.beta_a, omega=args.omega, saturation=args.saturation, optimizer=args.optimizer,
                project_bounds=args.project_bounds, gn_regularisation=args.gn_regularisation,
                exploitation_steps=args.exploitation_steps,
                save_every=args.save_every, **({"sweep": args.sweep} if args.sweep else {}))


def build(args: TrainArgs):
    """Task and trainer from the arguments, as a run builds them (benchmarks use it)."""
    task = make_task(args)
    kw = _train_kwargs(args)
    agents = agent_specs(task, args.explore, args.seeds, args.seed, kw["sigma"])
    trainer = build_trainer(task, agents, **{k: kw[k] for k in (
        "alpha", "p", "max_samples", "update", "weighting", "noise_scale", "beta_a", "omega", "variance_states",
        "saturation", "optimizer", "project_bounds", "gn_regularisation")})
    return task, trainer


def resume_args(args: TrainArgs, given: list[str]) -> tuple[TrainArgs, dict]:
    """The arguments of the run in ``args.resume`` (its config.json checked like flags), and that dict.

    Raises
    ------
    ValueError
        One line: not a run folder, another flag than --progress/--threads given, an unknown key
        or bad value in config.json.
    """
    run_dir = Path(args.resume)
    saved = read_run_config(run_dir)
    if given:
        raise ValueError(f"--resume {run_dir} continues that run with its own configuration; "
                         f"do not pass --{given[0].replace('_', '-')}")
    names = {f.name for f in dataclasses.fields(TrainArgs)} - set(_NOT_SAVED)
    unknown = sorted(set(saved) - names)
    if unknown:
        raise ValueError(f"--resume {run_dir}: config.json has unknown key(s) {unknown}")
    where = f"--resume {run_dir}: config.json"
    values = {k: _check_value(k, v, where) for k, v in saved.items()}
    if "env" not in values:
        raise ValueError(f"{where} has no 'env'")
    restored = TrainArgs(**values, resume=args.resume, progress=args.progress, threads=args.threads, ray=args.ray,
                         agents_per_worker=args.agents_per_worker)
    problems = validate(restored)
    if problems:
        raise ValueError(f"{where}: {problems[0]}")
    return restored, saved


def main(argv: list[str] | None = None) -> int:
    """Run (or resume) one training job; returns the process exit code.

    0: done (or a finished run resumed: nothing changed); 2: bad arguments or run folder;
    3: a batch failed (checkpoint written); 130: interrupted (what finished is kept).
    """
    previous_dtype = torch.get_default_dtype()
    _TASKS.clear()
    try:
        return _main(argv)
    except Interrupted as err:
        hint = (f"; continue with: python train.py --resume {err.run_dir}"
                if err.run_dir is not None and err.phase != "start-up" else "")
        print(f"\ntrain.py: {err}{hint}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("\ntrain.py: interrupted during start-up; nothing was written", file=sys.stderr)
        return 130
    except OSError as err:  # e.g. a folder that became unwritable during the run
        print(f"\ntrain.py: error: {err}", file=sys.stderr)
        return 1
    finally:
        torch.set_default_dtype(previous_dtype)


def _main(argv: list[str] | None) -> int:
    torch.set_default_dtype(torch.float64)  # before any task (and its MPC) is built, as train() runs
    args = parse_args(argv)
    saved = None
    if args.resume is not None:
        defaults = TrainArgs()
        given = [f.name for f in dataclasses.fields(TrainArgs)
                 if f.name not in _NOT_SAVED and getattr(args, f.name) != getattr(defaults, f.name)]
        try:
            args, saved = resume_args(args, given)
        except ValueError as err:
            print(f"train.py: error: {err}", file=sys.stderr)
            return 2
    torch.set_num_threads(args.threads)
    task = make_task(args)
    with warnings.catch_warnings():
        warnings.simplefilter("always", RuntimeWarning)
        warnings.showwarning = lambda message, *_a, **_k: print(f"\ntrain.py: warning: {message}", file=sys.stderr)
        try:
            result = train(task, **_train_kwargs(args), logdir=args.logdir, resume=args.resume,
                           progress=args.progress, run_config=saved if saved is not None else run_config(args),
                           ray=args.ray, agents_per_worker=args.agents_per_worker)
        except (RunFolderError, TypeError, ValueError) as err:  # what the checks up front could not see
            print(f"train.py: error: {err}", file=sys.stderr)
            return 2
        except GroupFailed as err:  # a group of a --ray run: its message says which and how to continue
            print(f"\ntrain.py: error: {err}", file=sys.stderr)
            return 3
        except TrainingError as err:
            step = getattr(err, "run_dir", None) and sorted(err.run_dir.glob("checkpoint_*.pt"))[-1].stem
            where = f"checkpoint {step}.pt written at the start of the failed batch"
            if getattr(err, "repeats", False):
                advice = ("resuming would repeat the same non-finite update: start a new run with other settings "
                          "(e.g. a smaller --alpha)")
            else:
                advice = (f"once the cause is fixed (a resume with the same code and settings repeats the failure) "
                          f"continue with: python train.py --resume {err.run_dir}")
            print(f"\ntrain.py: error: {err}\n{where}; {advice}", file=sys.stderr)
            return 3
    if result.already_finished:
        print(f"train.py: {result.run_dir} has already finished; nothing was changed "
              f"(results in {result.run_dir / 'results.json'})", file=sys.stderr)
        print(result.table())
        return 0
    print(result.table())
    print(f"run folder: {result.run_dir}")
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.default_int_handler)  # from here on Ctrl-C is a KeyboardInterrupt
    sys.exit(main())
