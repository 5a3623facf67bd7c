"""Write notebooks/analysis.ipynb (without outputs) from the cell sources below.

    python notebooks/make_analysis.py

The notebook is generated so that its source can be reviewed here, as plain
Python; edit this file, not the .ipynb, and rerun it.  The notebook reads run
folders written by ``train.py`` and draws the paper's figures (Figs. 1, 2, 3/5),
its tables and the per-seed cost distributions.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent
NOTEBOOK = HERE / "analysis.ipynb"


def md(text: str):
    return new_markdown_cell(textwrap.dedent(text).strip())


def code(text: str, **metadata):
    cell = new_code_cell(textwrap.dedent(text).strip())
    cell.metadata.update(metadata)
    return cell


CELLS = [
    # ------------------------------------------------------------------ parameters
    code(
        '''
        # Parameters (tagged "parameters" for papermill): the run folders to analyse.
        # Default: the newest finished run folder of each <env>-<explore> under runs/ of
        # the working directory Jupyter was started in (or the repository's runs/).
        # Override with the environment variable TORCH_MPCRL_RUNS=dir1:dir2
        # (colon-separated); an entry that is a parent folder of run folders stands for
        # its newest runs.  A relative entry is taken from that working directory (the
        # kernel itself starts in notebooks/).
        import os
        from pathlib import Path

        # where Jupyter (or jupyter execute) was started: $PWD; the kernel's own cwd is notebooks/
        WORKDIRS = list(dict.fromkeys(Path(p).resolve() for p in (os.environ.get("PWD") or ".", ".", "..")))


        def newest_runs(parent):
            """Newest run folder with a results.json per <env>-<explore> name under parent."""
            newest = {}
            for d in sorted(Path(parent).glob("*-*-*")):  # <env>-<explore>-YYYYmmdd-HHMMSS: sorted = by time
                if (d / "results.json").is_file():
                    newest[d.name.rsplit("-", 2)[0]] = d
            return sorted(newest.values())


        def resolve(entry):
            """A path of TORCH_MPCRL_RUNS: absolute as it is, relative from the first working directory holding it."""
            entry = Path(entry).expanduser()
            if entry.is_absolute():
                return entry
            return next((w / entry for w in WORKDIRS if (w / entry).exists()), WORKDIRS[0] / entry)


        def expand(entry):
            entry = resolve(entry)
            if not entry.is_dir():
                print(f"warning: TORCH_MPCRL_RUNS entry {entry}: no such folder")
                return []
            found = [entry] if (entry / "config.json").is_file() else newest_runs(entry)
            if not found:
                print(f"warning: TORCH_MPCRL_RUNS entry {entry}: no finished run folder in it")
            return found


        if os.environ.get("TORCH_MPCRL_RUNS"):
            RUN_DIRS = [d for e in os.environ["TORCH_MPCRL_RUNS"].split(":") if e for d in expand(e)]
        else:
            _parent = next((w / "runs" for w in WORKDIRS if (w / "runs").is_dir()), None)
            RUN_DIRS = newest_runs(_parent) if _parent is not None else []
            if not RUN_DIRS:
                print(f"warning: no finished run folder under {' or '.join(str(w / 'runs') for w in WORKDIRS)}")
        RUN_DIRS
    ''',
        tags=["parameters"],
    ),
    md("""
        # torch_mpcrl: analysis of training runs

        Figures and tables of *Variance-driven exploration for learning-based MPC*
        from run folders of `train.py` or `torch_mpcrl.train`,
        e.g. `python train.py --env lqr --explore all --seeds 5` (Table I, Figs. 2-3)
        or `python train.py --env cartpole --explore all --seeds 3` (Table II, Fig. 5).

        Sections:
        1. Fig. 1: a 1-D IDW example (needs no run)
        2. The runs: what each folder holds
        3. Fig. 2: IDW variance over batches
        4. Figs. 3/5: states and actions in exploration and exploitation, parameter-update norms
        5. Tables I/II: exploration and exploitation costs
        6. Per-seed distribution of the costs

        The first cell sets `RUN_DIRS`; the notebook runs top to bottom on a fresh kernel.
        A run of your own task is drawn too; what needs the task itself (recomputing the
        exploitation run) is done where the task can be rebuilt (the paper's tasks, or a
        `--env package.module:factory` importable here) and skipped with a note otherwise.
    """),
    code('''
        %matplotlib inline
        import json
        import sys

        import matplotlib.pyplot as plt
        from matplotlib.ticker import MaxNLocator
        import numpy as np
        import torch
        from IPython.display import Markdown, display
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        from torch_mpcrl.envs import ENVS, make
        from torch_mpcrl.idw import IDWVariance
        from torch_mpcrl.training.results import PAPER_TABLES, format_table, summarise

        torch.set_default_dtype(torch.float64)  # as train.py
        plt.rcParams.update({"figure.dpi": 80, "axes.grid": True, "grid.alpha": 0.3})
        print("python:", sys.executable)
        print("runs:", *(list(map(str, RUN_DIRS)) or ["(none)"]), sep="\\n  ")


        def show(fig):
            """Display a figure inline and close it (independent of the matplotlib backend)."""
            display(fig)
            plt.close(fig)
    '''),
    # ------------------------------------------------------------------ Fig. 1
    md("""
        ## 1. Fig. 1: IDW interpolation and variance in 1-D

        A scalar function $y$ (green), samples $(\\eta_k, y_k)$ (blue dots), the IDW
        interpolation $\\bar y$ of eq. (23) with the weighting (21), and a predictor $\\hat y$
        (here a least-squares cubic through the samples) with the band
        $\\hat y(\\eta) \\pm 3\\sqrt{r^2(\\eta)}$ of the IDW variance (24).  The band closes at the
        samples where $\\hat y$ meets them and widens where $\\hat y$ misses the nearby samples.
    """),
    code("""
        def y_true(eta):
            return np.sin(2.0 * eta) + 0.3 * eta


        eta_k = np.array([-1.8, -1.3, -0.5, 0.1, 0.6, 1.5, 1.9])
        y_k = y_true(eta_k)
        idw = IDWVariance([-2.0], [2.0], weighting="exp")
        idw.add(eta_k[:, None], y_k)

        grid = np.linspace(-2.0, 2.0, 400)
        y_hat = np.polyval(np.polyfit(eta_k, y_k, 3), grid)
        with torch.no_grad():
            y_bar = idw.interpolate(grid[:, None]).numpy()
            r2 = idw(grid[:, None], y_hat).numpy()

        fig, ax = plt.subplots(figsize=(7, 3.2))
        ax.plot(grid, y_true(grid), color="tab:green", label="function $y$")
        ax.plot(grid, y_bar, "k--", lw=1, label=r"IDW interpolation $\\bar y$ (23)")
        ax.plot(grid, y_hat, color="tab:blue", lw=1, label=r"predictor $\\hat y$")
        ax.fill_between(grid, y_hat - 3 * np.sqrt(r2), y_hat + 3 * np.sqrt(r2), color="tab:blue", alpha=0.2,
                        lw=0, label=r"$\\hat y \\pm 3\\sqrt{r^2}$ (24)")
        ax.plot(eta_k, y_k, "o", color="tab:blue", label=r"samples $(\\eta_k, y_k)$")
        ax.set(xlabel=r"$\\eta$", ylabel="$y$", title="Fig. 1: IDW variance as an error band")
        ax.legend(fontsize=7, loc="lower right")
        show(fig)
    """),
    # ------------------------------------------------------------------ loading
    md("""
        ## 2. The runs

        Per run folder: `config.json` (the run's options), `results.json` (per agent:
        explorer, seed, sigma, costs, learned $\\theta$), one TensorBoard sub-run per agent
        (`<explore>_seed<k>`), `trajectories.npz` and the newest `checkpoint_<step>.pt`, whose
        trainer state holds the states and actions of every exploration batch.  The task is
        rebuilt from the config (its env and task options) where it can be, to recompute the
        exploitation runs and check them against `results.json`; otherwise the saved
        exploitation trajectories are drawn.
    """),
    code('''
        def read_scalars(logdir):
            """tag -> (steps, values) of one TensorBoard sub-run (last value wins on a repeated step)."""
            acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})  # 0: keep every point
            acc.Reload()
            out = {}
            for tag in acc.Tags()["scalars"]:
                events = {e.step: e.value for e in acc.Scalars(tag)}
                steps = np.array(sorted(events))
                out[tag] = (steps, np.array([events[s] for s in steps]))
            return out


        def rebuild_task(config, results):
            """(task, None) from the config's env and task options, or (None, why not)."""
            env = config.get("env", results["env"])
            options = dict(config.get("task_options") or {})
            if config.get("stage_cost_scale") is not None:  # config.json of earlier versions
                options["stage_cost_scale"] = config["stage_cost_scale"]
            try:
                if env in ENVS:
                    return make(env, **options), None
                if ":" in env:  # train.py --env package.module:factory
                    from torch_mpcrl.training.cli import CommandLine, make_task

                    return make_task(CommandLine(env=env, task_options=options)), None
            except (ValueError, TypeError) as err:
                return None, f"task {env!r} not rebuilt here ({err})"
            return None, f"task {env!r} is not a built-in one (a run of torch_mpcrl.train on your own task)"


        def load_run(run_dir):
            """config, results, task (or None), per-agent scalars and the newest checkpoint of a run folder."""
            run_dir = Path(run_dir)
            config = json.loads((run_dir / "config.json").read_text())
            results = json.loads((run_dir / "results.json").read_text())
            task, no_task = rebuild_task(config, results)
            agents = results["agents"]
            names = [a.get("name") or f"{a['explore']}_seed{a['seed']}" for a in agents]
            ckpts = sorted(run_dir.glob("checkpoint_*.pt"))
            batch_length = (results.get("settings") or {}).get("batch_length") or task.batch_length
            return dict(dir=run_dir, name=run_dir.name, config=config, env=results["env"], task=task, no_task=no_task,
                        batch_length=batch_length, agents=agents, names=names, theta_names=results["theta_names"],
                        scalars={n: read_scalars(run_dir / n) for n in names},
                        checkpoint=ckpts[-1] if ckpts else None,
                        trajectories=run_dir / "trajectories.npz" if (run_dir / "trajectories.npz").is_file() else None,
                        explorers=list(dict.fromkeys(a["explore"] for a in agents)))


        RUNS = []
        for d in RUN_DIRS:
            if not (Path(d) / "results.json").is_file():
                print(f"skipping {d}: no results.json (unfinished run?)")
                continue
            RUNS.append(load_run(d))
        if not RUNS:
            print("No finished run folders: only Fig. 1 is drawn. Train one with, e.g.,\\n"
                  "  python train.py --env lqr --explore all --seeds 5\\n"
                  "or set TORCH_MPCRL_RUNS=<run folder>.")
        for run in RUNS:
            steps = run["agents"][0]["steps"]
            print(f"{run['name']}: env {run['env']}, explorers {run['explorers']}, {len(run['agents'])} agents, "
                  f"{steps // run['batch_length']} batches x {run['batch_length']} steps, "
                  f"checkpoint {run['checkpoint'].name if run['checkpoint'] else '(none)'}")
            if run["task"] is None:
                print(f"{run['name']}: note: {run['no_task']}: the exploitation run is not recomputed")
    '''),
    code('''
        def batches(run, steps):
            """TensorBoard x-axis (global_step, logged after each batch) -> batch number 1, 2, ..."""
            return steps / run["batch_length"]


        def seed_curves(run, explore, tag):
            """(batches, (S, K) values) of tag over the agents of one explorer, on the steps all of them logged."""
            curves = [run["scalars"][n][tag] for n, a in zip(run["names"], run["agents"])
                      if a["explore"] == explore and tag in run["scalars"][n]]
            if not curves:
                return None, None
            common = sorted(set.intersection(*(set(s.tolist()) for s, _ in curves)))
            values = np.array([[dict(zip(s.tolist(), v))[c] for c in common] for s, v in curves])
            return batches(run, np.array(common)), values
    '''),
    # ------------------------------------------------------------------ Fig. 2
    md("""
        ## 3. Fig. 2: IDW variance over batches

        Mean $\\pm$ 2 std of the IDW variance (24) over the states of each batch
        (`idw/variance_mean`, `idw/variance_std`), evaluated at the start of the batch
        against the data set collected so far; the first batch has no data and no point.
        One panel per variance agent, and the seeds pooled (mean of the means;
        std of all the batch's values, $\\sqrt{\\overline{\\sigma^2 + \\mu^2} - \\bar\\mu^2}$).
    """),
    code("""
        def band(ax, x, mean, std, label=None, color=None):
            (line,) = ax.plot(x, mean, ".-", lw=1, ms=3, label=label, color=color)
            ax.fill_between(x, mean - 2 * std, mean + 2 * std, color=line.get_color(), alpha=0.2, lw=0)


        for run in RUNS:
            variance_explorers = [
                e for e in run["explorers"] if seed_curves(run, e, "idw/variance_mean")[0] is not None
            ]
            if not variance_explorers:
                has_idw = any("idw/n_points" in sc for sc in run["scalars"].values())
                why = "its variance agents have no IDW variance yet (logged from the second batch on)" if has_idw \
                    else "no variance agent"
                print(f"{run['name']}: {why}: Fig. 2 skipped")
                continue
            for explore in variance_explorers:
                x, means = seed_curves(run, explore, "idw/variance_mean")
                _, stds = seed_curves(run, explore, "idw/variance_std")
                seeds = [a["seed"] for a in run["agents"] if a["explore"] == explore]
                fig, axes = plt.subplots(1, len(seeds) + 1, figsize=(3.2 * (len(seeds) + 1), 2.8),
                                         sharex=True, sharey=True, squeeze=False)
                for ax, seed, m, s in zip(axes[0], seeds, means, stds):
                    band(ax, x, m, s)
                    ax.set_title(f"{explore}, seed {seed}", fontsize=9)
                pooled_mean = means.mean(0)
                pooled_std = np.sqrt(np.maximum((stds**2 + means**2).mean(0) - pooled_mean**2, 0.0))
                band(axes[0, -1], x, pooled_mean, pooled_std, color="k")
                axes[0, -1].set_title(f"{explore}, {len(seeds)} seeds pooled", fontsize=9)
                for ax in axes[0]:
                    ax.set_xlabel("batch")
                    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
                axes[0, 0].set_ylabel("IDW variance $r^2$ (24)")
                fig.suptitle(f"Fig. 2 ({run['name']}): IDW variance, mean $\\\\pm$ 2 std over the batch", fontsize=10)
                fig.tight_layout()
                show(fig)
    """),
    # ------------------------------------------------------------------ Figs. 3/5
    md("""
        ## 4. Figs. 3/5: states and actions, parameter updates

        Mean $\\pm$ 2 std over seeds, one column per explorer:
        * **exploration**: the states and actions of every training batch, from the
          newest checkpoint's history (long series are thinned to about 2000 points);
        * **exploitation**: each agent's learned $\\theta$ (`results.json`) run greedily from
          the task's initial state for `exploitation_steps` steps, recomputed here; the
          recomputed costs are checked against `results.json` (where the task cannot be
          rebuilt, the run's `trajectories.npz` is drawn instead);
        * **parameter updates**: `params/update_norm` $= \\|\\tilde\\theta - \\theta\\|$ per batch,
          mean over seeds (thin lines: the seeds).
    """),
    code('''
        def names_of(run, n, m):
            """State and action names: the task's, where it has them, else s0, s1, ... and a0, a1, ..."""
            names = getattr(run["task"], "state_names", None)
            if run["env"] == "cartpole":
                names = ["z", "z_dot", "phi", "phi_dot"]
            return list(names or [f"s{i}" for i in range(n)]), [f"a{i}" for i in range(m)]


        def band_grid(groups, state_names, action_names, title, max_points=2000):
            """Rows: state and action components; columns: explorers; mean +- 2 std over seeds."""
            rows = [(0, i, n) for i, n in enumerate(state_names)] + [(1, i, n) for i, n in enumerate(action_names)]
            fig, axes = plt.subplots(len(rows), len(groups), figsize=(3.4 * len(groups), 1.5 * len(rows)),
                                     sharex=True, sharey="row", squeeze=False)
            for c, (explore, arrays) in enumerate(groups.items()):
                for r, (which, i, name) in enumerate(rows):
                    data = np.asarray(arrays[which], dtype=float)[:, :, i]  # (S, T)
                    stride = max(1, data.shape[1] // max_points)
                    t, data = np.arange(data.shape[1])[::stride], data[:, ::stride]
                    mean, std = data.mean(0), data.std(0)
                    ax = axes[r, c]
                    ax.plot(t, mean, lw=0.8, color=f"C{c}")
                    ax.fill_between(t, mean - 2 * std, mean + 2 * std, color=f"C{c}", alpha=0.25, lw=0)
                    ax.set_ylabel(name)
                axes[0, c].set_title(f"{explore} ({len(arrays[0])} seeds)", fontsize=9)
                axes[-1, c].set_xlabel("time step")
            fig.suptitle(title, fontsize=10)
            fig.tight_layout()
            return fig


        def exploration_history(run):
            """Agent list and the (A, T, n) states, (A, T, m) actions of all batches: from the checkpoint,
            or from trajectories.npz (then the agents of results.json), or None."""
            if run["checkpoint"] is not None:
                trainer = torch.load(run["checkpoint"], map_location="cpu", weights_only=False)["trainer"]
                states = torch.cat([h["states"] for h in trainer["history"]], 1).numpy()
                actions = torch.cat([h["actions"] for h in trainer["history"]], 1).numpy()
                return trainer["agents"], states, actions
            if run["trajectories"] is not None:
                with np.load(run["trajectories"]) as npz:
                    return run["agents"], npz["exploration_states"], npz["exploration_actions"]
            return None


        def exploit(task, thetas, steps):
            """Greedy runs of the rows of thetas (all agents batched).

            Returns cost (A,), states (A, T+1, n), actions (A, T, m)."""
            theta = torch.tensor(thetas, dtype=torch.float64)
            s = task.initial_state(len(theta))
            cost, states, actions = torch.zeros(len(theta)), [s], []
            with torch.no_grad():
                for _ in range(steps):
                    a = task.mpc(s, theta=theta).action
                    cost += task.stage_cost(s, a)
                    s = task.step(s, a)
                    states.append(s)
                    actions.append(a)
            return cost.numpy(), torch.stack(states, 1).numpy(), torch.stack(actions, 1).numpy()


        def by_explorer(agents, explorers, states, actions):
            """explorer -> (states, actions) of its agents' rows."""
            return {e: (states[[i for i, a in enumerate(agents) if a["explore"] == e]],
                        actions[[i for i, a in enumerate(agents) if a["explore"] == e]]) for e in explorers}
    '''),
    code("""
        for run in RUNS:
            task, history = run["task"], exploration_history(run)
            if history is None:
                print(f"{run['name']}: no checkpoint and no trajectories.npz, exploration trajectories skipped")
            else:
                agents, states, actions = history
                s_names, a_names = names_of(run, states.shape[2], actions.shape[2])
                fig = band_grid(by_explorer(agents, run["explorers"], states, actions), s_names, a_names,
                                f"{run['name']}: exploration (mean $\\\\pm$ 2 std over seeds)")
                show(fig)

            if task is not None:
                steps = {a["exploitation_steps"] for a in run["agents"]}
                assert len(steps) == 1, f"agents differ in exploitation_steps: {steps}"
                cost, states, actions = exploit(task, [a["theta"] for a in run["agents"]], steps.pop())
                recorded = np.array([a["exploitation_cost"] for a in run["agents"]])
                rel = np.abs(cost - recorded) / np.maximum(np.abs(recorded), 1e-12)
                print(f"{run['name']}: recomputed exploitation costs vs results.json: "
                      f"max relative difference {rel.max():.2e}")
            elif run["trajectories"] is not None:
                print(f"{run['name']}: note: exploitation run not recomputed ({run['no_task']}): "
                      "drawn from trajectories.npz")
                with np.load(run["trajectories"]) as npz:
                    states, actions = npz["exploitation_states"], npz["exploitation_actions"]
            else:
                print(f"{run['name']}: note: exploitation trajectories skipped ({run['no_task']}, no trajectories.npz)")
                continue
            s_names, a_names = names_of(run, states.shape[2], actions.shape[2])
            fig = band_grid(by_explorer(run["agents"], run["explorers"], states, actions), s_names, a_names,
                            f"{run['name']}: exploitation with the learned $\\\\theta$ "
                            "(mean $\\\\pm$ 2 std over seeds)")
            show(fig)
    """),
    code("""
        for run in RUNS:
            fig, ax = plt.subplots(figsize=(7, 3))
            for c, explore in enumerate(run["explorers"]):
                x, norms = seed_curves(run, explore, "params/update_norm")
                if x is None:
                    continue
                ax.plot(x, norms.T, color=f"C{c}", lw=0.5, alpha=0.35)
                ax.plot(x, norms.mean(0), ".-", color=f"C{c}", lw=1.2, ms=3, label=f"{explore} (mean of {len(norms)})")
            ax.set(xlabel="batch", ylabel=r"$\\|\\tilde\\theta - \\theta\\|$", yscale="log",
                   title=f"{run['name']}: parameter-update norms")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.legend(fontsize=7)
            fig.tight_layout()
            show(fig)
    """),
    # ------------------------------------------------------------------ tables
    md("""
        ## 5. Tables I/II: exploration and exploitation costs

        Per explorer: sum of the stage cost over all training steps (exploration) and over
        the greedy run with the learned parameters (exploitation), mean (std) and median
        over seeds, with the paper's row beside it.  The paper's exploration costs are
        for the full runs (LQR 25 x 200 steps, cart pendulum 1000 x 300); shorter runs
        are not comparable with them.  First `torch_mpcrl.training.results.format_table`, then the
        same numbers as a Markdown table and a matplotlib table.
    """),
    code("""
        for run in RUNS:
            print(f"== {run['name']}")
            print(format_table(run["agents"], run["env"]))
            print()
    """),
    code("""
        COLUMNS = ["explorer", "sigma", "seeds", "steps", "exploration mean (std)", "exploitation mean (std)",
                   "paper exploration", "paper exploitation"]


        def table_rows(run):
            paper = PAPER_TABLES.get(run["env"], {})
            rows = []
            for r in summarise(run["agents"]):
                p = paper.get(r["explore"])
                rows.append([r["explore"], f"{r['sigma']:g}", str(r["seeds"]), str(r["steps"]),
                             f"{r['exploration_mean']:.3f} ({r['exploration_std']:.3f})",
                             f"{r['exploitation_mean']:.4f} ({r['exploitation_std']:.4f})",
                             f"{p[1]:.2f} ({p[2]:.2f})" if p else "-", f"{p[3]:.3f} ({p[4]:.2f})" if p else "-"])
            return rows


        for run in RUNS:
            rows = table_rows(run)
            lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
            lines += ["| " + " | ".join(row) + " |" for row in rows]
            display(Markdown(f"**{run['name']}**\\n\\n" + "\\n".join(lines)))

            fig, ax = plt.subplots(figsize=(11, 0.3 * (len(rows) + 1) + 0.5))
            ax.axis("off")
            tab = ax.table(cellText=rows, colLabels=COLUMNS, loc="center", cellLoc="center")
            tab.auto_set_font_size(False)
            tab.set_fontsize(8)
            tab.auto_set_column_width(list(range(len(COLUMNS))))
            ax.set_title(f"{run['name']}: costs (Table {'I' if run['env'] == 'lqr' else 'II'} layout)", fontsize=10)
            show(fig)
    """),
    # ------------------------------------------------------------------ distributions
    md("""
        ## 6. Per-seed distribution of the costs

        Box plot and the individual seeds (jittered dots) of the exploration and
        exploitation costs per explorer; the red cross is the paper's mean (shown for the
        exploration cost only when the run has the paper's full length).
    """),
    code("""
        for run in RUNS:
            paper = PAPER_TABLES.get(run["env"], {})
            # the paper's exploration cost is for full runs: shown where this run has the task's full length
            full = run["task"] is not None and run["env"] in PAPER_TABLES and \
                run["agents"][0]["steps"] == run["task"].defaults.total_batches * run["batch_length"]
            fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
            for ax, key, col in ((axes[0], "exploration_cost", 1), (axes[1], "exploitation_cost", 3)):
                data = [[a[key] for a in run["agents"] if a["explore"] == e] for e in run["explorers"]]
                ax.boxplot(data, widths=0.5, showfliers=False)
                ax.set_xticks(range(1, len(data) + 1), run["explorers"])
                rng = np.random.default_rng(0)
                for i, values in enumerate(data, start=1):
                    ax.plot(i + rng.uniform(-0.12, 0.12, len(values)), values, "o", color=f"C{i - 1}", ms=4, alpha=0.8)
                    p = paper.get(run["explorers"][i - 1])
                    if p and (key == "exploitation_cost" or full):
                        ax.plot(i, p[col], "x", color="red", ms=8, mew=2)
                ax.set(title=key.replace("_", " "), ylabel="summed stage cost")
            fig.suptitle(f"{run['name']}: per-seed costs", fontsize=10)
            fig.tight_layout()
            show(fig)
    """),
]


def build() -> nbformat.NotebookNode:
    nb = new_notebook(cells=CELLS)
    nb.metadata.update(
        {
            "kernelspec": {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"},
            "language_info": {"name": "python"},
        }
    )
    return nb


def main() -> None:
    nb = build()
    for i, cell in enumerate(nb.cells):  # stable ids keep the diffs of regenerated notebooks small
        cell["id"] = f"cell-{i:02d}"
    nbformat.validate(nb)
    nbformat.write(nb, NOTEBOOK)
    print(f"wrote {NOTEBOOK} ({len(nb.cells)} cells, no outputs)")


if __name__ == "__main__":
    main()
