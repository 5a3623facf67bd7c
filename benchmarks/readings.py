"""Table I / II under each reading of the bound (30), with both ablations (issue 14).

    python benchmarks/readings.py --env lqr --seeds 20 --explore variance variance-randdir --saturation norm
    python benchmarks/readings.py --env lqr --seeds 20 --explore param action variance-nograd
    python benchmarks/readings.py --env lqr --learn-model --update gauss-newton --saturation componentwise norm
    python benchmarks/readings.py summarise docs/runs/lqr-readings-*   # markdown table of run folders

Drives :class:`torch_mpcrl.training.LockstepQLearning` directly (one process,
all agents in lockstep) and writes ``config.json`` and ``results.json`` (the
format of train.py's, with ``saturation`` in ``settings``) into a new folder
under ``--out``. Agents are independent of the agents beside them, so the
explorers whose perturbation does not involve the bound (30) (param, action,
variance-nograd) need one run, not one per reading.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from torch_mpcrl.envs import make  # noqa: E402
from torch_mpcrl.explore import make_explorer  # noqa: E402
from torch_mpcrl.training import AgentSpec, LockstepQLearning, TrainingError  # noqa: E402
from torch_mpcrl.training.results import format_table, write_json  # noqa: E402

BOUNDED = ("variance", "variance-randdir")
"""Explorers whose perturbation involves the bound (30)."""


def _split_by_reading(trainer: LockstepQLearning, reading_of: list[str]) -> None:
    """Give the rows of each bound-dependent explorer their own explorer object per reading of (30).

    The trainer keeps one explorer per (name, sigma); an agent does not depend on
    the agents beside it, so several readings can share one lockstep (one MPC call
    per step for all of them) with the same result as separate runs.
    """
    for key, (ex, rows) in list(trainer.groups.items()):
        if ex.name not in BOUNDED:
            continue
        del trainer.groups[key]
        for r in dict.fromkeys(reading_of[i] for i in rows.tolist()):
            sub = [i for i in rows.tolist() if reading_of[i] == r]
            new = make_explorer(
                ex.name,
                ex.sigma,
                scale=ex.scale,
                value=ex.value,
                datasets=[trainer.datasets[i] for i in sub],
                beta_a=ex.beta_a,
                omega=ex.omega,
                saturation=r,
            )
            trainer.groups[(*key, r)] = (new, torch.tensor(sub, dtype=torch.long, device=rows.device))


def summary_rows(run_dirs: list[str]) -> str:
    """Markdown rows over the agents of several run folders: exploration mean (std), median, min - max,
    exploitation mean (std), and theta_c where the task has one."""
    import statistics

    lines = [
        "| run | explorer | seeds | exploration mean (std) | median | min - max | exploitation | theta_c |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for d in run_dirs:
        if not (Path(d) / "results.json").exists():
            continue  # a run still going
        res = json.loads((Path(d) / "results.json").read_text())
        names, tag = res["theta_names"], res["settings"]
        by: dict[str, list[dict]] = {}
        for r in res["agents"]:
            sat = r.get("saturation", tag["saturation"]) if r["explore"] in BOUNDED else "-"
            by.setdefault(f"{r['explore']} ({sat})" if sat != "-" else r["explore"], []).append(r)
        for explore, rs in by.items():
            e = [r["exploration_cost"] for r in rs]
            x = [r["exploitation_cost"] for r in rs]
            sd = statistics.stdev(e) if len(e) > 1 else 0.0
            xsd = statistics.stdev(x) if len(x) > 1 else 0.0
            tc = "-"
            if "theta_c" in names:
                c = [r["theta"][names.index("theta_c")] for r in rs]
                tc = f"{min(c):.4f}-{max(c):.4f}"
            lines.append(
                f"| {Path(d).name} ({tag['update']}, alpha {tag['alpha']:g}) | {explore} | {len(rs)} | "
                f"{statistics.fmean(e):.2f} ({sd:.2f}) | {statistics.median(e):.2f} | "
                f"{min(e):.2f} - {max(e):.2f} | {statistics.fmean(x):.4f} ({xsd:.4f}) | {tc} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "summarise":  # python benchmarks/readings.py summarise RUN_DIR...
        print(summary_rows(argv[1:]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="lqr")
    ap.add_argument(
        "--explore", nargs="+", default=["variance", "param", "action", "variance-nograd", "variance-randdir"]
    )
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--saturation",
        nargs="+",
        default=["componentwise"],
        choices=["componentwise", "norm", "max"],
        help="several: the bound-dependent explorers run once per reading, in the same lockstep",
    )
    ap.add_argument("--stage-cost-scale", type=float, default=None)
    ap.add_argument(
        "--learn-model",
        action="store_true",
        help="LQR: theta also holds the prediction model A, B, c (Config.learn_model)",
    )
    ap.add_argument("--update", default=None, choices=["step", "batch", "gauss-newton"])
    ap.add_argument("--alpha", type=float, default=None)
    ap.add_argument("--batches", type=int, default=None, help="default: the task's full protocol")
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default="docs/runs")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--write-every",
        type=int,
        default=0,
        help="also write results.json (marked by settings.batches_done) every N batches",
    )
    opts = ap.parse_args(argv)
    torch.set_num_threads(opts.threads)
    options = {} if opts.stage_cost_scale is None else {"stage_cost_scale": opts.stage_cost_scale}
    task = make(opts.env, **options, **({"learn_model": True} if opts.learn_model else {}))
    cfg = task.config
    readings = list(dict.fromkeys(opts.saturation))
    agents, reading_of = [], []
    for name in opts.explore:
        for r in readings if name in BOUNDED else [None]:
            agents += [
                AgentSpec(
                    name, opts.seed + i, float(cfg.action_noise_std if name == "action" else cfg.parameter_noise_std)
                )
                for i in range(opts.seeds)
            ]
            reading_of += [r or readings[0]] * opts.seeds
    trainer = LockstepQLearning(
        task,
        agents,
        alpha=opts.alpha or task.alpha,
        batch_length=task.batch_length,
        p=task.p_step,
        max_samples=task.idw_max_points,
        update=opts.update or cfg.q_update,
        saturation=readings[0],
    )
    _split_by_reading(trainer, reading_of)
    total = opts.batches or task.total_batches
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    run_dir = Path(opts.out) / f"{opts.env}-readings-{opts.tag or '+'.join(readings)}-{stamp}"
    run_dir.mkdir(parents=True, exist_ok=False)
    config = dict(
        vars(opts), command="python benchmarks/readings.py " + " ".join(argv), full_protocol=total == task.total_batches
    )
    write_json(run_dir / "config.json", config)
    t0 = time.perf_counter()
    error = None

    def write_results() -> list[dict]:
        steps = task.exploitation_steps
        exploit_cost, _, _ = trainer.exploit(steps)
        records = [
            dict(
                name=a.name,
                explore=a.explore,
                seed=a.seed,
                sigma=a.sigma,
                saturation=reading_of[i],
                exploration_cost=trainer.exploration_cost[i].item(),
                exploitation_cost=exploit_cost[i].item(),
                steps=trainer.global_step,
                exploitation_steps=steps,
                theta=trainer.theta_tilde[i].tolist(),
            )
            for i, a in enumerate(trainer.agents)
        ]
        settings = dict(
            batch_length=trainer.b,
            p=trainer.p,
            alpha=trainer.alpha,
            update=trainer.update,
            saturation=readings,
            max_samples=task.idw_max_points,
            gamma=trainer.gamma,
            exploitation_steps=steps,
            batches=total,
            stage_cost_scale=opts.stage_cost_scale,
            wall_s=time.perf_counter() - t0,
            batches_done=trainer.batch,
            error=error,
        )
        write_json(
            run_dir / "results.json",
            {"env": opts.env, "theta_names": trainer.mpc.theta_names, "settings": settings, "agents": records},
        )
        return records

    for k in range(total):
        try:
            log = trainer.run_batch()
        except TrainingError as err:  # keep what was learned so far, say where it stopped
            error = str(err)
            print(f"stopped at batch {k}: {err}", flush=True)
            break
        if (k + 1) % max(1, total // 10) == 0:
            print(
                f"batch {k + 1}/{total}  mean cost {log.cost.mean().item():.4g}  {time.perf_counter() - t0:.0f} s",
                flush=True,
            )
        if opts.write_every and (k + 1) % opts.write_every == 0 and k + 1 < total:
            write_results()  # a partial results.json: settings.batches_done says how far it got
    records = write_results()
    for r in readings:
        print(
            f"saturation {r}:\n"
            + format_table([x for x in records if x["saturation"] == r or x["explore"] not in BOUNDED], opts.env)
        )
    print(f"run folder: {run_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
