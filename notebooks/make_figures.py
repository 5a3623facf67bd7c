"""Write the README's figures (docs/*.png) from finished run folders.

    python notebooks/make_figures.py --lqr RUN_DIR [RUN_DIR ...] --cartpole RUN_DIR [RUN_DIR ...]
    python notebooks/make_figures.py --readings NAME RUN_DIR [RUN_DIR ...] [--readings NAME ...]

``--readings`` (runs of benchmarks/readings.py) draws one panel per NAME with the
per-seed exploration costs of every explorer under every reading of (30) found in
its run folders, all panels in docs/readings_seeds.png.

Per-seed exploration and exploitation costs (strip plots, one panel per run),
the IDW variance statistics over batches (Fig. 2), the parameter-update norms
(Fig. 3/5 bottom) and, for the cart pendulum, the learned cart reference theta_c.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

from torch_mpcrl.training.results import PAPER_TABLES  # noqa: E402

ORDER = ["variance", "variance-nograd", "param", "action", "none"]


def scalars(run_dir: Path, agent: str, tag: str) -> tuple[np.ndarray, np.ndarray]:
    acc = EventAccumulator(str(run_dir / agent), size_guidance={"scalars": 0})
    acc.Reload()
    if tag not in acc.Tags()["scalars"]:
        return np.zeros(0), np.zeros(0)
    ev = acc.Scalars(tag)
    return np.array([e.step for e in ev]), np.array([e.value for e in ev])


def strip(ax, run_dir: Path, key: str, env: str, title: str) -> None:
    agents = json.loads((run_dir / "results.json").read_text())["agents"]
    names = [e for e in ORDER if any(a["explore"] == e for a in agents)]
    rng = np.random.default_rng(0)
    for i, e in enumerate(names):
        v = np.array([a[key] for a in agents if a["explore"] == e])
        ax.scatter(i + rng.uniform(-0.15, 0.15, v.size), v, s=12, alpha=0.7)
        ax.plot([i - 0.25, i + 0.25], [np.median(v)] * 2, color="k", lw=1.5)
        ref = PAPER_TABLES.get(env, {}).get(e)
        if ref is not None:
            ax.scatter([i], [ref[1] if key == "exploration_cost" else ref[3]], marker="x", color="r", s=50, zorder=5)
    ax.set_xticks(range(len(names)), names, rotation=20, fontsize=8)
    ax.set_yscale("log")
    ax.set_title(title, fontsize=9)


def readings_figure(panels: list[list[str]], out: Path) -> Path:
    """Per-seed exploration costs, one column per (explorer, reading of (30)), one panel per run group."""
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.0 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    rng = np.random.default_rng(0)
    for ax, (name, *runs) in zip(axes.flat, panels):
        groups: dict[str, dict[int, float]] = {}  # an agent found in two runs (the same seed) counts once
        for run in runs:
            res = json.loads((Path(run) / "results.json").read_text())
            sat = res["settings"].get("saturation", "componentwise")
            sat = sat if isinstance(sat, str) else sat[0]
            for a in res["agents"]:
                key = (
                    a["explore"]
                    if a["explore"] in ("param", "action", "variance-nograd")
                    else f"{a['explore']}\n{a.get('saturation', sat)}"
                )
                groups.setdefault(key, {})[a["seed"]] = a["exploration_cost"]
        order = ["param", "action", "variance-nograd"] + [
            f"{e}\n{r}" for r in ("componentwise", "norm", "max") for e in ("variance", "variance-randdir")
        ]
        keys = [k for k in order if k in groups]
        for i, k in enumerate(keys):
            v = np.array(list(groups[k].values()))
            ax.scatter(i + rng.uniform(-0.15, 0.15, v.size), v, s=9, alpha=0.6)
            ax.plot([i - 0.3, i + 0.3], [np.median(v)] * 2, color="k", lw=1.5)
            ax.plot([i - 0.3, i + 0.3], [v.mean()] * 2, color="r", lw=1, ls="--")
        ax.set_xticks(range(len(keys)), [k.replace("variance", "var") for k in keys], rotation=60, fontsize=7)
        ax.set_yscale("log")
        ax.set_title(f"{name}: exploration cost per seed", fontsize=9)
    fig.suptitle("dots: seeds; black: median; red dashed: mean", fontsize=9)
    fig.tight_layout()
    path = out / "readings_seeds.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lqr", nargs="*", default=[], type=Path)
    parser.add_argument("--cartpole", nargs="*", default=[], type=Path)
    parser.add_argument("--out", default=Path("docs"), type=Path)
    parser.add_argument(
        "--readings",
        nargs="+",
        action="append",
        default=[],
        metavar="NAME RUN_DIR",
        help="a panel of per-seed costs under each reading of (30)",
    )
    opts = parser.parse_args()
    opts.out.mkdir(exist_ok=True)
    if opts.readings:
        print(f"wrote {readings_figure(opts.readings, opts.out)}")
    for env, runs in (("lqr", opts.lqr), ("cartpole", opts.cartpole)):
        if not runs:
            continue
        fig, axes = plt.subplots(2, len(runs), figsize=(max(5.0, 3.6 * len(runs)), 5.5), squeeze=False)
        for j, run in enumerate(runs):
            cfg = json.loads((run / "config.json").read_text())
            label = ", ".join(
                f"{k}={v}"
                for k, v in cfg.items()
                if k in ("update", "stage_cost_scale", "variance_states") and v not in (None, "batch_start")
            )
            default = "literal" if env == "lqr" else "defaults: alpha 0.05, batch update"
            strip(axes[0, j], run, "exploration_cost", env, f"exploration cost\n{label or default}")
            strip(axes[1, j], run, "exploitation_cost", env, "exploitation cost")
        fig.suptitle(f"{env}: per-seed costs (dots), median (bar), paper mean (red x)", fontsize=10)
        fig.tight_layout()
        fig.savefig(opts.out / f"{env}_seeds.png", dpi=80)
        plt.close(fig)
        run = runs[0]
        agents = json.loads((run / "results.json").read_text())["agents"]
        names = [a["name"] for a in agents]
        fig, axes = plt.subplots(1, 3 if env == "cartpole" else 2, figsize=(12 if env == "cartpole" else 8, 3))
        stats = [
            (scalars(run, n, "idw/variance_mean"), scalars(run, n, "idw/variance_std")[1])
            for n in names
            if n.startswith("variance_")
        ]
        stats = [(s, m, sd) for (s, m), sd in stats if s.size]
        if len(stats) > 3:  # many seeds: one curve, the per-batch statistics averaged over agents
            n_min = min(len(s) for s, _, _ in stats)
            s = stats[0][0][:n_min]
            m, sd = (np.mean([x[i][:n_min] for x in stats], 0) for i in (1, 2))
            stats, what = [(s, m, sd)], f"averaged over {len(stats)} agents"
        else:
            what = "per variance agent"
        for s, m, sd in stats:
            axes[0].plot(s, m, lw=0.8)
            axes[0].fill_between(s, np.maximum(m - 2 * sd, 0.05 * m), m + 2 * sd, alpha=0.15)
        axes[0].set_yscale("log")
        axes[0].set_title(f"Fig. 2: IDW variance, mean (+2 std), {what}", fontsize=9)
        for e in [x for x in ORDER if any(a["explore"] == x for a in agents)]:
            curves = [scalars(run, a["name"], "params/update_norm") for a in agents if a["explore"] == e]
            s = curves[0][0]
            axes[1].plot(s, np.mean([c[1] for c in curves], 0), lw=0.8, label=e)
            if env == "cartpole":
                th = [scalars(run, a["name"], "theta/theta_c") for a in agents if a["explore"] == e]
                axes[2].plot(th[0][0], np.mean([t[1] for t in th], 0), lw=0.8, label=e)
        axes[1].set_yscale("log")
        axes[1].set_title("parameter-update norm, mean over seeds", fontsize=9)
        axes[1].legend(fontsize=7)
        if env == "cartpole":
            axes[2].axhline(0.5, color="k", ls=":", lw=1)
            axes[2].set_title("learned cart reference theta_c (true 0.5)", fontsize=9)
        for ax in axes:
            ax.set_xlabel("step", fontsize=8)
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        fig.tight_layout()
        fig.savefig(opts.out / f"{env}_learning.png", dpi=80)
        plt.close(fig)
        print(f"wrote {opts.out / (env + '_seeds.png')} and {opts.out / (env + '_learning.png')}")


if __name__ == "__main__":
    main()
