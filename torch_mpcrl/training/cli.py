"""``train.py``'s command line, derived from :class:`~torch_mpcrl.training.TrainOptions`.

    python train.py --env cartpole --explore variance
    python train.py --env lqr --explore all --seeds 5      # Table I
    python train.py --env mypackage.mymodule:make_task      # your own Task
    tensorboard --logdir runs

Each field of :class:`TrainOptions` is one flag (``max_samples`` is
``--max-samples``; a bool is ``--x/--no-x``), and so is each field of
:class:`CommandLine`, what only the command line has: the task (``--env``,
``--task-option``), a settings file (``--config``), ``--resume`` and
``--threads``. A ``--config`` file (TOML or JSON) holds the same names as keys.

Flags are parsed and checked before torch is imported (``--help`` and a wrong
flag answer at once); a problem is one line ``train.py: error: ...`` and exit
code 2, and nothing is written. With ``--resume RUN`` the run's own
``config.json`` is the configuration: a flag given beside it must equal the
run's value (one clear error otherwise); ``--progress``, ``--threads``,
``--ray`` and ``--agents-per-worker`` say how to continue and may differ.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import sys
import tempfile
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch_mpcrl.training.options import OptionsError, TrainOptions, _option, _parts

__all__ = ["CommandLine", "parse_args", "load_config", "make_task", "build", "main"]

BUILTIN_ENVS = ("lqr", "cartpole")  #: the tasks of torch_mpcrl.envs.ENVS (a test checks the two agree)


@dataclasses.dataclass(frozen=True)
class CommandLine:
    """What only the command line sets: which task, a settings file, resume, threads."""

    env: str = _option(
        "cartpole",
        "the task: 'lqr' (eqs. 32-36), 'cartpole' (37-41), or package.module:factory, "
        "a function returning your torch_mpcrl.Task (given --task-option values)",
    )
    task_options: Mapping[str, Any] = _option(
        None,
        "KEY=VALUE passed to the task (a Config field of lqr/cartpole, e.g. stage_cost_scale=0.5, or a "
        "keyword of your factory); VALUE is read as JSON, else as a string; repeatable",
        metavar="KEY=VALUE",
    )
    config: str | None = _option(
        None,
        "a .toml or .json file of settings: keys are these flags' names (with _ or "
        "-), a [task] table of task options and a [sweep] table; flags given win",
        saved=False,
    )
    resume: str | None = _option(None, "continue the run in this run folder from its latest checkpoint", saved=False)
    threads: int = _option(
        1,
        "torch CPU threads, at most the CPUs this process may use; the MPC's small batched kernels run fastest on 1",
        saved=False,
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "task_options", dict(self.task_options or {}))


_FIELDS = {f.name: f for cls in (TrainOptions, CommandLine) for f in dataclasses.fields(cls)}
_HOW = {f.name for f in _FIELDS.values() if not f.metadata["saved"]} - {"config", "resume", "logdir"}
"""Options that say how to run, not what: a resume may change them."""


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, ``train.py: error: ...``, exit code 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"train.py: error: {message}\n")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows each flag's default after its help, except where the default is the task's (None)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        default = _FIELDS[action.dest].default if action.dest in _FIELDS else None
        text = action.help or ""
        return text if default in (None, {}) else f"{text} (default: {default})"


def _parser() -> argparse.ArgumentParser:
    hints = {**typing.get_type_hints(TrainOptions), **typing.get_type_hints(CommandLine)}
    parser = _Parser(
        prog="train.py",
        description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[1],
        formatter_class=_HelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    for name, f in _FIELDS.items():
        tp, kw = hints[name], dict(f.metadata["cli"])
        if name in ("task_options", "sweep"):
            single = "--task-option" if name == "task_options" else "--sweep"
            parser.add_argument(
                single,
                dest=name,
                action="append",
                help=f.metadata["help"],
                type=_key_value if name == "task_options" else _key_values,
                metavar=kw.get("metavar", "OPTION=V1,V2"),
            )
            continue
        if tp is bool:
            parser.add_argument(_flag(name), action=argparse.BooleanOptionalAction, help=f.metadata["help"])
            continue
        inner = next(a for a in _parts(tp) if a is not type(None))
        if typing.get_origin(inner) is typing.Literal:
            kw["choices"] = list(typing.get_args(inner))
        elif name == "sigma":
            kw["metavar"] = "SIGMA[,SIGMA...]"
        else:
            kw["type"] = inner
        parser.add_argument(_flag(name), help=f.metadata["help"], **kw)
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


def load_config(path: Path) -> dict[str, Any]:
    """Settings from a ``--config`` file (.toml, or else JSON): option names as keys, a ``task`` and a ``sweep`` table.

    Raises
    ------
    ValueError
        One line naming the file and what is wrong (unreadable, not TOML/JSON, unknown key).
    """
    try:
        text = path.read_bytes()
    except OSError as err:
        raise ValueError(f"--config {path}: cannot be read ({err.strerror or err})") from err
    toml = path.suffix.lower() == ".toml"
    try:
        if toml:
            import tomllib

            raw = tomllib.loads(text.decode())
        else:
            raw = json.loads(text)
    except Exception as err:  # tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError
        raise ValueError(
            f"--config {path}: not valid {'TOML' if toml else 'JSON'} "
            f"({str(err).splitlines()[0]}); settings files are TOML (.toml) or JSON (any other "
            "suffix)"
        ) from err
    if not isinstance(raw, dict):
        raise ValueError(f"--config {path}: must hold a table/object of settings")
    names = set(_FIELDS) - {"config", "resume", "task_options"}
    out: dict[str, Any] = {}
    for key, value in raw.items():
        name = str(key).replace("-", "_")
        if name in ("task", "task_options"):
            if not isinstance(value, dict):
                raise ValueError(f"--config {path}: '{key}' must be a table of task options")
            out["task_options"] = dict(value)
        elif name == "sweep":  # a table OPTION = [values], option names with - or _
            if not isinstance(value, dict) or not all(isinstance(v, list) for v in value.values()):
                raise ValueError(f"--config {path}: 'sweep' must be a table of option = [values]")
            out["sweep"] = {str(k).replace("-", "_"): list(v) for k, v in value.items()}
        elif name not in names:
            raise ValueError(f"--config {path}: unknown setting {key!r}; expected some of {sorted(names)} or 'task'")
        else:
            out[name] = value
    return out


def _given(argv: list[str] | None) -> dict[str, Any]:
    """The settings the user gave: ``--config`` file values, then the flags typed (which win)."""
    parser = _parser()
    ns = vars(parser.parse_args(argv))
    given: dict[str, Any] = {}
    if "config" in ns:
        try:
            given = load_config(Path(ns["config"]))
        except ValueError as err:
            parser.error(str(err))
    for key in ("task_options", "sweep"):
        if key in ns:
            ns[key] = {**given.get(key, {}), **dict(ns[key])}
    given.update(ns)
    return given


def parse_args(argv: list[str] | None = None, where: str = "") -> tuple[CommandLine, TrainOptions]:
    """The command line and the training options of ``argv`` (``--config`` merged; not ``--resume``'s).

    Raises
    ------
    SystemExit
        Code 2 with one line for a bad flag, file or value (argparse's, or :class:`OptionsError`'s).
    """
    return _build(_given(argv), where)


def _build(values: Mapping[str, Any], where: str = "") -> tuple[CommandLine, TrainOptions]:
    train_keys = {f.name for f in dataclasses.fields(TrainOptions)}
    try:
        cli = CommandLine(**{k: v for k, v in values.items() if k not in train_keys})
        options = TrainOptions(**{k: v for k, v in values.items() if k in train_keys})
    except OptionsError as err:
        _exit(where + err.render(_flag))
    except TypeError as err:  # a wrong type of a CommandLine field from a file
        _exit(f"{where}{err}")
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if not (isinstance(cli.threads, int) and 1 <= cli.threads <= cpus):
        _exit(f"--threads must be between 1 and {cpus} (the CPUs this process may use); got {cli.threads}")
    if cli.resume is None:
        problem = _writable_folder(Path(options.logdir))
        if problem:
            _exit(f"--logdir {options.logdir} {problem}")
    return cli, options


def _exit(message: str) -> typing.NoReturn:
    sys.stderr.write(f"train.py: error: {message}\n")
    raise SystemExit(2)


def _writable_folder(path: Path) -> str | None:
    """Why ``path`` cannot be (made) a writable folder, or None; leaves nothing behind."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        return "is not a writable folder" + ("" if probe == path else f" ({probe} is a file)")
    if not os.access(probe, os.W_OK | os.X_OK):
        return "is not a writable folder (permission denied)"
    try:  # root passes os.access even where the folder is read-only or immutable: try it (and leave nothing)
        fd, name = tempfile.mkstemp(prefix=".torch_mpcrl-probe-", dir=probe)
        os.close(fd)
        os.unlink(name)
    except OSError as err:
        return f"is not a writable folder ({err.strerror or err})"
    return None


def _resume(run_dir: Path, given: Mapping[str, Any]) -> tuple[CommandLine, TrainOptions, dict]:
    """The run's own command line and options (its config.json), with what was given checked against them."""
    from torch_mpcrl.training.run_folder import RunFolderError, read_run_config

    try:
        saved = read_run_config(run_dir)
    except RunFolderError as err:
        _exit(str(err))
    where = f"--resume {run_dir}: config.json"
    values = _from_config_json(saved, where)
    for key, value in given.items():
        if key in _HOW or key in ("resume", "config"):
            continue
        if key == "logdir":
            if Path(value).resolve() != run_dir.resolve().parent:
                _exit(f"--resume {run_dir} continues that run in its folder; --logdir {value} does not apply")
            continue
        mine = _normalised(key, value)
        theirs = _normalised(key, values.get(key, _FIELDS[key].default))
        if key == "task_options" and all(theirs.get(k) == v for k, v in mine.items()):
            continue
        if mine != theirs:
            shown = ",".join(f"{k}={v}" for k, v in value.items()) if isinstance(value, Mapping) else value
            _exit(
                f"--resume {run_dir} continues that run with its own configuration: {_flag(key)} {shown} "
                f"differs from the run's {values.get(key, _FIELDS[key].default)!r} (leave it out)"
            )
    values.update({k: v for k, v in given.items() if k in _HOW})
    values["resume"] = str(run_dir)
    cli, options = _build(values, where + ": ")
    return cli, options, saved


def _from_config_json(saved: Mapping[str, Any], where: str) -> dict[str, Any]:
    """config.json's settings as option values; the files of earlier versions are read too."""
    values = {k: v for k, v in saved.items() if k != "trainer_options"}
    values.pop("logdir", None)  # earlier versions stored it; the run folder is where it is
    scale = values.pop("stage_cost_scale", None)  # earlier versions: the LQR task option as a flag
    if scale is not None:
        values["task_options"] = {**(values.get("task_options") or {}), "stage_cost_scale": scale}
    unknown = sorted(set(values) - set(_FIELDS))
    if unknown:
        _exit(f"{where} has unknown key(s) {unknown}")
    if "env" not in values:
        _exit(f"{where} has no 'env'")
    return values


def _normalised(key: str, value: Any) -> Any:
    if key == "sigma" and value is not None:
        from torch_mpcrl.training.options import _sigmas

        value = _sigmas(value)
        return list(value) if isinstance(value, tuple) else value
    if isinstance(value, Mapping):
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in value.items()}
    if isinstance(value, int) and not isinstance(value, bool) and isinstance(_FIELDS[key].default, float):
        return float(value)
    return value


def make_task(cli: CommandLine) -> Any:
    """The task of ``--env``: a built-in (its Config fields as task options) or ``module:factory``.

    Raises
    ------
    ValueError
        One line: unknown env, a module or factory that cannot be loaded, bad task options, or a result
        that is not a ``torch_mpcrl.Task``.
    """
    from torch_mpcrl.envs import ENVS, make
    from torch_mpcrl.task import check_task

    env, options = cli.env, dict(cli.task_options)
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


def _task_options_source(cli: CommandLine) -> str:
    """Where task options came from when a ``--config`` file gave some: ``; --config FILE [task] sets [...]``."""
    if cli.config is None:
        return ""
    try:
        keys = sorted(load_config(Path(cli.config)).get("task_options", {}))
    except ValueError:
        return ""
    return f" (--config {cli.config} [task] sets {keys})" if keys else ""


def build(cli: CommandLine, options: TrainOptions) -> tuple[Any, Any]:
    """Task and trainer as a run builds them (benchmarks use it)."""
    from torch_mpcrl.training.agents import agent_specs
    from torch_mpcrl.training.loop import build_trainer

    task = make_task(cli)
    return task, build_trainer(task, agent_specs(task, options), options)


def main(argv: list[str] | None = None, on_imported: Any = None) -> int:
    """Run (or resume) one training job; returns the process exit code.

    0: done (or a finished run resumed: nothing changed); 2: bad arguments or run folder;
    3: a batch failed (checkpoint written); 130: interrupted (what finished is kept).
    ``on_imported()``, if given, is called once the heavy imports are done (``train.py``
    restores Python's Ctrl-C handling there).
    """
    try:
        return _main(argv, on_imported)
    except SystemExit as exit_:  # a bad flag or value: the one line is written
        return exit_.code if isinstance(exit_.code, int) else 2


def _main(argv: list[str] | None, on_imported: Any) -> int:
    given = _given(argv)
    saved = None
    if "resume" in given:
        cli, options, saved = _resume(Path(given["resume"]), given)
    else:
        cli, options = _build(given)
    # the flags are fine: now the heavy imports (torch, cvxpy, numba), seconds on a loaded machine
    import torch

    import torch_mpcrl.training  # noqa: F401  (the trainer, the MPC, cvxpy, numba)

    if on_imported is not None:
        on_imported()
    previous_dtype, previous_threads = torch.get_default_dtype(), torch.get_num_threads()
    try:
        torch.set_default_dtype(torch.float64)  # before any task (and its MPC) is built, as train() runs
        torch.set_num_threads(cli.threads)
        return _run(cli, options, saved)
    finally:
        torch.set_default_dtype(previous_dtype)
        torch.set_num_threads(previous_threads)


def _run(cli: CommandLine, options: TrainOptions, saved: dict | None) -> int:
    import warnings

    from torch_mpcrl.training import GroupFailed, Interrupted, RunFolderError, TrainingError, train
    from torch_mpcrl.training.api import run_config_of

    try:
        task = make_task(cli)
    except ValueError as err:
        _exit(str(err) + _task_options_source(cli))
    run_config = (
        saved
        if saved is not None
        else {
            "env": cli.env,
            "task_options": dict(cli.task_options),
            **{k: v for k, v in run_config_of(task, options).items() if k != "env"},
        }
    )
    with warnings.catch_warnings():
        warnings.simplefilter("always", RuntimeWarning)
        warnings.showwarning = lambda message, *_a, **_k: print(f"\ntrain.py: warning: {message}", file=sys.stderr)
        try:
            result = train(task, options, resume=cli.resume, run_config=run_config)
        except OptionsError as err:
            _exit(err.render(_flag))
        except (RunFolderError, TypeError, ValueError) as err:  # what the checks up front could not see
            _exit(str(err))
        except Interrupted as err:
            hint = (
                f"; continue with: python train.py --resume {err.run_dir}"
                if err.run_dir is not None and err.phase != "start-up"
                else ""
            )
            print(f"\ntrain.py: {err}{hint}", file=sys.stderr)
            return 130
        except KeyboardInterrupt:
            print("\ntrain.py: interrupted during start-up; nothing was written", file=sys.stderr)
            return 130
        except GroupFailed as err:  # a group of a --ray run: its message says which and how to continue
            print(f"\ntrain.py: error: {err}", file=sys.stderr)
            return 3
        except TrainingError as err:
            return _failed(err)
        except OSError as err:  # e.g. a folder that became unwritable during the run
            print(f"\ntrain.py: error: {err}", file=sys.stderr)
            return 1
    if result.already_finished:
        print(
            f"train.py: {result.run_dir} has already finished; nothing was changed "
            f"(results in {result.run_dir / 'results.json'})",
            file=sys.stderr,
        )
    print(result.table())
    if not result.already_finished:
        print(f"run folder: {result.run_dir}")
    return 0


def _failed(err: Any) -> int:
    step = getattr(err, "run_dir", None) and sorted(err.run_dir.glob("checkpoint_*.pt"))[-1].stem
    where = f"checkpoint {step}.pt written at the start of the failed batch"
    if getattr(err, "repeats", False):
        advice = (
            "resuming would repeat the same non-finite update: start a new run with other settings "
            "(e.g. a smaller --alpha)"
        )
    else:
        advice = (
            f"once the cause is fixed (a resume with the same code and settings repeats the failure) "
            f"continue with: python train.py --resume {err.run_dir}"
        )
    print(f"\ntrain.py: error: {err}\n{where}; {advice}", file=sys.stderr)
    return 3
