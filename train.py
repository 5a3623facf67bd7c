"""Train MPC-based Q-learning agents with the paper's explorers (Algorithm 1).

    python train.py --env cartpole --explore variance
    python train.py --env lqr --explore all --seeds 5      # Table I
    tensorboard --logdir runs

Every (explorer, seed) agent runs in lockstep in this one process: one batched
MPC call per step for all of them. The run folder ``runs/<env>-<explore>-<time>/``
holds one TensorBoard sub-run per agent, ``results.json``, the figures and the
checkpoints (``--resume RUN_DIR`` continues a run).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import random
import signal
import sys
import time
import typing
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from torch_mpcrl.envs import make
from torch_mpcrl.qlearning import AgentSpec, LockstepQLearning, TrainingError
from torch_mpcrl.results import format_table, trajectory_figure, write_json

PAPER_EXPLORERS = ("variance", "param", "action")


def _arg(default, help: str):
    """A TrainArgs field with its help text (the CLI is generated from the fields)."""
    return dataclasses.field(default=default, metadata={"help": help})


@dataclasses.dataclass
class TrainArgs:
    """Command-line arguments; ``None`` means the task's paper default."""

    env: Literal["lqr", "cartpole"] = _arg("cartpole", "the task: LQR (eqs. 32-36) or cart pendulum (37-41)")
    explore: Literal["variance", "param", "action", "none", "variance-nograd", "all", "all+nograd"] = _arg("variance", "explorer; 'all' runs the paper's three (variance, param, action) in lockstep, 'all+nograd' adds the ablation variance-nograd")
    seeds: int = _arg(1, "number of seeds per explorer")
    seed: int = _arg(0, "first seed (agents use seed, seed+1, ...)")
    sigma: str | None = _arg(None, "noise level sigma_a or sigma_p, or a comma-separated list for a sweep (default: the paper's best for each explorer)")
    batches: int | None = _arg(None, "number of batches (LQR 25 x 200 steps; cartpole 1000 episodes x 300 steps)")
    alpha: float | None = _arg(None, "learning rate of (14) (LQR 0.1 as in the paper; cartpole 0.05, the paper's 0.5 diverges, see envs/cartpole.py)")
    p: int | None = _arg(None, "steps of the V-targets (26) (LQR 10, cartpole 110)")
    max_samples: int | None = _arg(None, "M_max, the size of the IDW data set (27) (5000)")
    update: Literal["step", "batch"] | None = _arg(None, "theta~ update of (14): every step (literal; LQR default), or the batch mean applied at the boundary (cartpole default)")
    stage_cost_scale: float | None = _arg(None, "LQR only: MPC stage weights of (36), 1.0 as printed or 0.5 to match L's 1/2")
    noise_scale: Literal["absolute", "normalised"] = _arg("absolute", "parameter noise on theta itself, or scaled by half the width of the parameter bounds")
    weighting: Literal["exp", "inverse"] = _arg("exp", "IDW weighting function: (21) exp(-d^2)/d^2, or (20) 1/d^2")
    variance_states: Literal["batch_start", "previous_batch"] = _arg("batch_start", "where the variance gradient (29) is evaluated: the state at the batch start (literal), or averaged over the previous batch's states")
    beta_a: float = _arg(1.0, "GLIE decay of the variance perturbation, beta = beta_a exp(-omega k) (section V-B)")
    omega: float = _arg(0.0, "GLIE decay rate omega")
    exploitation_steps: int | None = _arg(None, "steps of the final noise-free run (LQR 20, cartpole 100)")
    logdir: str = _arg("runs", "parent folder of the run folder")
    save_every: int = _arg(25, "write a checkpoint every this many batches (and at the end)")
    resume: str | None = _arg(None, "continue the run in this run folder from its latest checkpoint")
    progress: bool = _arg(True, "show a progress bar (--no-progress to hide it)")
    threads: int = _arg(1, "torch CPU threads; the MPC's small batched kernels run fastest on 1 (benchmarks/README.md)")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows '(default: ...)' except for the flags whose default is the task's (``None``)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        return action.help if action.default is None else super()._get_help_string(action)


def parse_args(argv: list[str] | None = None) -> TrainArgs:
    """Build the CLI from :class:`TrainArgs` (one flag per field); bad values exit with code 2."""
    hints = typing.get_type_hints(TrainArgs)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=_HelpFormatter)
    for f in dataclasses.fields(TrainArgs):
        flag, tp = "--" + f.name.replace("_", "-"), hints[f.name]
        kwargs: dict = {"default": f.default, "help": f.metadata["help"]}
        if tp is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kwargs)
            continue
        inner = next(a for a in (typing.get_args(tp) or (tp,)) if a is not type(None))
        if typing.get_origin(tp) is Literal or typing.get_origin(inner) is Literal:
            kwargs["choices"] = list(typing.get_args(tp if typing.get_origin(tp) is Literal else inner))
        else:
            kwargs["type"] = inner
        parser.add_argument(flag, **kwargs)
    args = TrainArgs(**vars(parser.parse_args(argv)))
    problems = _validate(args)
    if problems:
        parser.error(problems[0])
    return args


def _validate(args: TrainArgs) -> list[str]:
    out = []
    if args.seeds < 1:
        out.append(f"--seeds must be >= 1; got {args.seeds}")
    if args.sigma is not None:
        try:
            sigmas = parse_sigmas(args.sigma)
        except ValueError:
            sigmas = [-1.0]
        if not sigmas or min(sigmas) < 0:
            out.append(f"--sigma must be numbers >= 0 (comma-separated for a sweep); got {args.sigma}")
    if args.batches is not None and args.batches < 1:
        out.append(f"--batches must be >= 1; got {args.batches}")
    if args.alpha is not None and not args.alpha > 0:
        out.append(f"--alpha must be > 0; got {args.alpha}")
    if args.max_samples is not None and args.max_samples < 1:
        out.append(f"--max-samples must be >= 1; got {args.max_samples}")
    if args.exploitation_steps is not None and args.exploitation_steps < 1:
        out.append(f"--exploitation-steps must be >= 1; got {args.exploitation_steps}")
    if args.threads < 1:
        out.append(f"--threads must be >= 1; got {args.threads}")
    if args.save_every < 1:
        out.append(f"--save-every must be >= 1; got {args.save_every}")
    if args.omega < 0:
        out.append(f"--omega must be >= 0; got {args.omega}")
    if args.stage_cost_scale is not None and (args.env != "lqr" or not args.stage_cost_scale > 0):
        out.append("--stage-cost-scale applies to --env lqr only and must be > 0")
    task = make(args.env)
    b = task.batch_length
    p = args.p if args.p is not None else task.p_step
    if not 1 <= p < b:
        out.append(f"--p must satisfy 1 <= p < batch length {b}; got {p}")
    if args.resume is None:
        try:
            Path(args.logdir).mkdir(parents=True, exist_ok=True)
            if not os.access(args.logdir, os.W_OK):
                raise PermissionError
        except OSError:
            out.append(f"--logdir {args.logdir} is not a writable folder")
    return out


def parse_sigmas(text: str) -> list[float]:
    """``"0.1"`` -> [0.1]; ``"0.05,0.1,0.2"`` -> a sweep (ValueError for non-numbers)."""
    return [float(x) for x in text.split(",") if x.strip()]


def build(args: TrainArgs):
    """Task, agents and trainer from the arguments (used again on --resume)."""
    overrides = {} if args.stage_cost_scale is None else {"stage_cost_scale": args.stage_cost_scale}
    task = make(args.env, **overrides)
    names = {"all": PAPER_EXPLORERS, "all+nograd": PAPER_EXPLORERS + ("variance-nograd",)}.get(
        args.explore, (args.explore,))
    cfg = task.config
    sweep = parse_sigmas(args.sigma) if args.sigma is not None else None
    agents = []
    for name in names:
        default = cfg.action_noise_std if name == "action" else (0.0 if name == "none" else cfg.parameter_noise_std)
        for sigma in sweep or [default]:
            agents += [AgentSpec(name, args.seed + i, float(sigma), sweep=bool(sweep and len(sweep) > 1))
                       for i in range(args.seeds)]
    trainer = LockstepQLearning(
        task, agents, alpha=args.alpha or task.alpha, batch_length=task.batch_length, p=args.p or task.p_step,
        max_samples=args.max_samples or task.idw_max_points, update=args.update or task.config.q_update,
        weighting=args.weighting, noise_scale=args.noise_scale, beta_a=args.beta_a, omega=args.omega,
        variance_states=args.variance_states)
    return task, trainer


def run_config(args: TrainArgs) -> dict:
    """The configuration that defines a run (what --resume restores), as a dict."""
    return dataclasses.asdict(dataclasses.replace(args, resume=None, progress=True, threads=1))


def save_checkpoint(run_dir: Path, trainer: LockstepQLearning, args: TrainArgs, keep: int = 2) -> Path:
    """Write the trainer's whole state atomically: temporary file, fsync, rename."""
    path = run_dir / f"checkpoint_{trainer.global_step:08d}.pt"
    tmp = path.with_suffix(".pt.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save({"args": run_config(args), "trainer": trainer.state_dict(),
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


def open_run(run_dir: Path, args: TrainArgs) -> tuple[TrainArgs, dict | None]:
    """The configuration of a run folder and its newest checkpoint (None before the first).

    Raises ValueError with the reason when the folder is not a run, its
    checkpoint is unreadable or belongs to another configuration, or ``args``
    asks for settings other than the run's.
    """
    config = run_dir / "config.json"
    if not run_dir.is_dir() or not config.exists():
        raise ValueError(f"--resume {run_dir}: no config.json and checkpoint_*.pt in it (not a run folder)")
    given = [f.name for f in dataclasses.fields(TrainArgs)
             if f.name not in ("resume", "progress", "threads") and getattr(args, f.name) != f.default]
    if given:
        raise ValueError(f"--resume {run_dir} continues that run with its own configuration; "
                         f"do not pass --{given[0].replace('_', '-')}")
    saved = json.loads(config.read_text())
    ckpts = sorted(run_dir.glob("checkpoint_*.pt"))
    if not ckpts:  # killed before its first checkpoint: nothing was done yet
        return TrainArgs(**saved), None
    try:
        ckpt = torch.load(ckpts[-1], weights_only=False)
    except Exception as err:  # truncated or corrupted file
        hint = (f"; the previous checkpoint {ckpts[-2].name} is kept: delete {ckpts[-1].name} to resume from it"
                if len(ckpts) > 1 else "")
        raise ValueError(f"--resume {run_dir}: checkpoint {ckpts[-1].name} is unreadable "
                         f"({type(err).__name__}){hint}") from err
    if ckpt.get("args") != saved:
        raise ValueError(f"--resume {run_dir}: checkpoint {ckpts[-1].name} belongs to another configuration "
                         f"than {config}")
    return TrainArgs(**saved), ckpt


def log_batch(writers: dict, trainer: LockstepQLearning, log, sps: float) -> None:
    """TensorBoard scalars of one batch, one sub-run per agent (x-axis: global_step)."""
    step = log.global_step
    names = trainer.mpc.theta_names
    for i, agent in enumerate(trainer.agents):
        w = writers[agent.name]
        w.add_scalar("cost/batch", log.cost[i].item(), step)
        w.add_scalar("cost/stage_mean", log.cost[i].item() / trainer.b, step)
        w.add_scalar("params/update_norm", log.update_norm[i].item(), step)
        w.add_scalar("explore/perturbation_norm", log.perturbation_norm[i].item(), step)
        w.add_scalar("losses/td_error", log.td_mean[i].item(), step)
        w.add_scalar("losses/td_abs", log.td_abs[i].item(), step)
        if i in trainer.datasets:
            if not np.isnan(log.variance_mean[i].item()):
                w.add_scalar("idw/variance_mean", log.variance_mean[i].item(), step)
                w.add_scalar("idw/variance_std", log.variance_std[i].item(), step)
            w.add_scalar("idw/n_points", int(log.n_points[i]), step)
        for j, name in enumerate(names):
            w.add_scalar(f"theta/{name}", log.theta[i, j].item(), step)
        for j in range(log.state_mean.shape[1]):
            w.add_scalar(f"rollout/state_{j}_mean", log.state_mean[i, j].item(), step)
        for j in range(log.action_mean.shape[1]):
            w.add_scalar(f"rollout/action_{j}_mean", log.action_mean[i, j].item(), step)
        w.add_scalar("charts/SPS", sps, step)
        w.add_scalar("solver/retries", trainer.mpc.solver_stats["retries"], step)
        w.add_scalar("solver/failures", trainer.mpc.solver_stats["failures"], step)


def main(argv: list[str] | None = None) -> int:
    """Run (or resume) one training job; returns the process exit code."""
    args = parse_args(argv)
    ckpt = None
    if args.resume is not None:
        run_dir = Path(args.resume)
        try:
            saved, ckpt = open_run(run_dir, args)
        except ValueError as err:
            print(f"train.py: error: {err}", file=sys.stderr)
            return 2
        args = dataclasses.replace(saved, resume=args.resume, progress=args.progress, threads=args.threads)
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:  # pragma: no cover
        raise ImportError("TensorBoard logging needs tensorboard: pip install tensorboard") from err

    # seeding: every random draw of training comes from the agents' own generators
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(args.threads)

    task, trainer = build(args)
    total = args.batches or task.total_batches
    if ckpt is not None:
        try:
            trainer.load_state_dict(ckpt["trainer"])
        except (ValueError, KeyError, RuntimeError) as err:
            print(f"train.py: error: --resume {run_dir}: checkpoint does not match its run ({err})",
                  file=sys.stderr)
            return 2
    elif args.resume is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path(args.logdir) / f"{args.env}-{args.explore}-{stamp}"
        run_dir.mkdir(parents=True, exist_ok=False)
        write_json(run_dir / "config.json", run_config(args))
        save_checkpoint(run_dir, trainer, args)  # step 0: a run killed at once can still resume
    # events after the checkpoint (a killed run may have written some) are purged from TensorBoard
    writers = {a.name: SummaryWriter(str(run_dir / a.name), purge_step=trainer.global_step + 1 if ckpt else None)
               for a in trainer.agents}
    if trainer.global_step == 0:
        table = "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
        for w in writers.values():
            w.add_text("hyperparameters", table)

    interrupted = []
    previous = signal.signal(signal.SIGINT, lambda *_: interrupted.append(True))
    bar = None
    if args.progress:
        from tqdm import tqdm

        bar = tqdm(total=total * trainer.b, initial=trainer.batch * trainer.b, unit="step",
                   desc=f"{args.env}/{args.explore}", dynamic_ncols=True)
    try:
        while trainer.batch < total:
            t0 = time.perf_counter()
            try:
                log = trainer.run_batch()
            except TrainingError as err:  # the trainer is back at the start of the failed batch
                save_checkpoint(run_dir, trainer, args)
                print(f"\ntrain.py: error: {err}\ncheckpoint written at step {trainer.global_step}; "
                      f"after fixing the cause continue with: python train.py --resume {run_dir}",
                      file=sys.stderr)
                return 3
            sps = trainer.b * len(trainer.agents) / (time.perf_counter() - t0)
            log_batch(writers, trainer, log, sps)
            if bar is not None:
                bar.update(trainer.b)
                bar.set_postfix(batch_cost=f"{log.cost.mean().item():.4g}", agent_sps=f"{sps:.0f}")
            if trainer.batch % args.save_every == 0 or trainer.batch == total or interrupted:
                for w in writers.values():
                    w.flush()
                try:
                    save_checkpoint(run_dir, trainer, args)
                except OSError as err:  # e.g. a full disk: keep training, the last good checkpoint stays
                    print(f"\ntrain.py: warning: checkpoint at step {trainer.global_step} not written ({err}); "
                          "training goes on and tries again at the next interval", file=sys.stderr)
            if interrupted:
                print(f"\ninterrupted: checkpoint written at step {trainer.global_step}; "
                      f"continue with: python train.py --resume {run_dir}", file=sys.stderr)
                return 130
    finally:
        signal.signal(signal.SIGINT, previous)
        if bar is not None:
            bar.close()

    steps = args.exploitation_steps or task.exploitation_steps
    exploit_cost, ex_states, ex_actions = trainer.exploit(steps)
    records = []
    for i, agent in enumerate(trainer.agents):
        records.append(dict(name=agent.name, explore=agent.explore, seed=agent.seed, sigma=agent.sigma,
                            exploration_cost=trainer.exploration_cost[i].item(),
                            exploitation_cost=exploit_cost[i].item(), steps=trainer.global_step,
                            exploitation_steps=steps, theta=trainer.theta_tilde[i].tolist()))
        w = writers[agent.name]
        w.add_scalar("eval/exploration_cost", records[-1]["exploration_cost"], trainer.global_step)
        w.add_scalar("eval/exploitation_cost", records[-1]["exploitation_cost"], trainer.global_step)
        w.add_hparams({"explore": agent.explore, "sigma": agent.sigma, "seed": agent.seed, "env": args.env,
                       "update": trainer.update},
                      {"hparam/exploration_cost": records[-1]["exploration_cost"],
                       "hparam/exploitation_cost": records[-1]["exploitation_cost"]}, run_name=".")
    settings = dict(batch_length=trainer.b, p=trainer.p, alpha=trainer.alpha, update=trainer.update,
                    max_samples=next(iter(trainer.datasets.values())).max_samples if trainer.datasets else None,
                    gamma=trainer.gamma, exploitation_steps=steps)
    write_json(run_dir / "results.json", {"env": args.env, "theta_names": trainer.mpc.theta_names,
                                          "settings": settings, "agents": records})
    explo_s = torch.cat([h["states"] for h in trainer.history], 1)
    explo_a = torch.cat([h["actions"] for h in trainer.history], 1)
    np.savez_compressed(run_dir / "trajectories.npz", agents=np.array([a.name for a in trainer.agents]),
                        exploration_states=explo_s.numpy(), exploration_actions=explo_a.numpy(),
                        exploitation_states=ex_states.float().numpy(),
                        exploitation_actions=ex_actions.float().numpy())
    _figures(run_dir, writers, trainer, task, explo_s, explo_a, ex_states, ex_actions)
    for w in writers.values():
        w.close()
    print(format_table(records, args.env))
    print(f"run folder: {run_dir}")
    return 0


def _figures(run_dir, writers, trainer, task, explo_s, explo_a, ex_states, ex_actions) -> None:
    """Figs. 3/5: exploration and exploitation trajectories, mean +- 2 std over seeds."""
    n, m = trainer.mpc.n_state, trainer.mpc.n_action
    s_names = [f"s{i}" for i in range(n)] if task.name == "lqr" else ["z", "z_dot", "phi", "phi_dot"]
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


if __name__ == "__main__":
    sys.exit(main())
