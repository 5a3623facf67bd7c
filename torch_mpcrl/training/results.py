"""Reporting: the paper's tables, the measured ones beside them, results.json and figures."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "PAPER_TABLES",
    "summarise",
    "format_table",
    "write_json",
    "read_json",
    "finished_results",
    "trajectory_figure",
    "TrainResult",
]

#: Tables I and II: explorer -> (sigma, exploration mean, std, exploitation mean, std).
PAPER_TABLES: dict[str, dict[str, tuple[float, float, float, float, float]]] = {
    "lqr": {
        "variance": (0.1, 28.74, 16.52, 0.021, 0.00),
        "param": (0.1, 57.66, 6.55, 0.021, 0.00),
        "action": (0.1, 132.66, 1.721, 0.020, 0.00),
    },
    "cartpole": {
        "variance": (0.1, 58071.39, 235.94, 47.86, 0.01),
        "param": (0.1, 60558.04, 155.20, 47.46, 0.03),
        "action": (0.0001, 61586.95, 0.033, 48.86, 0.00),
    },
}


def _stats(values: Sequence[float]) -> tuple[float, float, float]:
    mean = statistics.fmean(values)
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return mean, std, statistics.median(values)


def _label(explore: str, choices: dict | None) -> str:
    """``variance`` or, in a sweep of open choices, ``variance saturation=norm``."""
    return " ".join([explore] + [f"{k}={v}" for k, v in (choices or {}).items()])


def summarise(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (explorer, open choices of a sweep, sigma): mean, std and median of both costs over seeds."""
    rows: dict[tuple[str, float], list[dict[str, Any]]] = {}
    for r in records:
        rows.setdefault((_label(r["explore"], r.get("choices")), r["sigma"]), []).append(r)
    out = []
    for (explore, sigma), rs in rows.items():
        e_mean, e_std, e_med = _stats([r["exploration_cost"] for r in rs])
        x_mean, x_std, x_med = _stats([r["exploitation_cost"] for r in rs])
        out.append(
            dict(
                explore=explore,
                sigma=sigma,
                seeds=len(rs),
                steps=rs[0]["steps"],
                exploration_mean=e_mean,
                exploration_std=e_std,
                exploration_median=e_med,
                exploitation_mean=x_mean,
                exploitation_std=x_std,
                exploitation_median=x_med,
            )
        )
    return out


def format_table(records: Sequence[dict[str, Any]], env: str) -> str:
    """The measured table, like Tables I/II, with the paper's row beside each explorer (for the paper's tasks)."""
    paper = PAPER_TABLES.get(env, {})
    rows = summarise(records)
    w = max([16] + [len(r["explore"]) + 1 for r in rows])
    head = (
        f"{'explorer':<{w}}{'sigma':>8}{'seeds':>6}{'steps':>8}  {'exploration mean (std)':>26}"
        f"{'median':>11}  {'exploitation mean (std)':>24}{'median':>9}"
        + (f"  {'paper: exploration / exploitation':>34}" if paper else "")
    )
    lines = [head, "-" * len(head)]
    best: dict[str, dict] = {}  # in a sigma sweep: the sigma of least mean exploration cost, per explorer
    for row in rows:
        if row["explore"] not in best or row["exploration_mean"] < best[row["explore"]]["exploration_mean"]:
            best[row["explore"]] = row
    swept = {r["explore"] for r in rows if sum(x["explore"] == r["explore"] for x in rows) > 1}
    for row in rows:
        p = paper.get(row["explore"].split(" ")[0])
        ref = f"{p[1]:.2f} ({p[2]:.2f}) / {p[3]:.3f} (sigma {p[0]:g})" if p else "-"
        lines.append(
            f"{row['explore']:<{w}}{row['sigma']:>8g}{row['seeds']:>6}{row['steps']:>8}  "
            f"{row['exploration_mean']:>14.3f} ({row['exploration_std']:>9.3f})"
            f"{row['exploration_median']:>11.3f}  "
            f"{row['exploitation_mean']:>12.4f} ({row['exploitation_std']:>8.4f})"
            f"{row['exploitation_median']:>9.4f}"
            + (f"  {ref:>34}" if paper else "")
            + ("  <- best sigma" if row["explore"] in swept and best[row["explore"]] is row else "")
        )
    return "\n".join(lines)


def write_json(path: str | os.PathLike, payload: Any) -> None:
    """Write JSON atomically (temporary file, fsync, rename)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=2, default=_jsonable)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_json(path: str | os.PathLike) -> Any:
    """Read a results.json written by :func:`write_json`."""
    with open(path) as f:
        return json.load(f)


def _jsonable(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, float) and math.isnan(x):
        return None
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def finished_results(run_dir: str | os.PathLike) -> dict | None:
    """The ``results.json`` of a run folder whose run completed (exploitation included), else None.

    A results file without the ``complete`` key (written before the key existed) counts as complete
    when every agent has its exploitation cost.
    """
    try:
        results = read_json(Path(run_dir) / "results.json")
    except (OSError, ValueError):
        return None
    if not isinstance(results, dict) or not results.get("complete", True):
        return None
    agents = results.get("agents") or []
    if not agents or any(a.get("exploitation_cost") is None for a in agents):
        return None
    return results


def trajectory_figure(
    groups: dict[str, tuple[Any, Any]],
    title: str,
    state_names: Sequence[str],
    action_names: Sequence[str],
    stride: int = 1,
):
    """States and actions, mean +- 2 std over seeds for each explorer (as Figs. 3 and 5).

    Parameters
    ----------
    groups : dict
        explorer -> (states (S, T+1, n), actions (S, T, m)) arrays over S seeds.
    title : str
        Figure title.
    state_names, action_names : sequence of str
        Axis labels.
    stride : int
        Steps between two samples of the arrays (a long run is thinned): the x-axis is the
        time step, sample k at step k * stride.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import numpy as np
    from matplotlib.figure import Figure

    n, m = len(state_names), len(action_names)
    fig = Figure(figsize=(8, 1.7 * (n + m)))
    axes = fig.subplots(n + m, 1, sharex=True, squeeze=False)
    for explore, (states, actions) in groups.items():
        for j, (data, names, offset) in enumerate(((states, state_names, 0), (actions, action_names, n))):
            data = np.asarray(data, dtype=float)
            mean, std = data.mean(0), data.std(0)
            t = np.arange(data.shape[1]) * stride
            for i in range(len(names)):
                ax = axes[offset + i, 0]
                (line,) = ax.plot(t, mean[:, i], lw=0.8, label=explore)
                ax.fill_between(
                    t, mean[:, i] - 2 * std[:, i], mean[:, i] + 2 * std[:, i], color=line.get_color(), alpha=0.2, lw=0
                )
                ax.set_ylabel(names[i])
    axes[0, 0].set_title(title)
    axes[0, 0].legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time step")
    fig.tight_layout()
    return fig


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
    trainer: Any = None
    already_finished: bool = False

    @classmethod
    def finished(cls, done: Mapping[str, Any], run_dir: Path, env: str) -> TrainResult:
        """The result of a run that had finished (``done`` its results.json): nothing was run or written."""
        return cls(
            done["agents"],
            run_dir,
            done.get("env", env),
            done.get("theta_names", []),
            done.get("settings", {}),
            None,
            already_finished=True,
        )

    def table(self) -> str:
        """The Table I/II-style summary of :func:`torch_mpcrl.training.results.format_table`."""
        return format_table(self.records, self.env)


def run_figures(run_dir: Path, task: Any, records: Sequence[dict], traj: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Figs. 3/5 of a run, written to ``run_dir/{exploration,exploitation}.png`` and returned by tag.

    Exploration and exploitation trajectories, mean +- 2 std over the seeds of each (explorer, sigma)
    group; ``records`` are the agents in row order (``explore``, ``sigma``), ``traj`` the arrays of
    ``trajectories.npz`` (exploration thinned to at most 20,000 points, plotted against the true step).
    """
    explo_s, explo_a = traj["exploration_states"], traj["exploration_actions"]
    n, m = explo_s.shape[2], explo_a.shape[2]
    s_names = list(getattr(task, "state_names", None) or [f"s{i}" for i in range(n)])
    a_names = [f"a{i}" for i in range(m)]
    stride = max(1, explo_s.shape[1] // 20000)
    keys = list(dict.fromkeys((r["explore"], r["sigma"]) for r in records))
    sweep = len({s for _, s in keys}) > len({e for e, _ in keys})
    groups_explo, groups_exploit = {}, {}
    for name, sigma in keys:
        rows = [i for i, r in enumerate(records) if (r["explore"], r["sigma"]) == (name, sigma)]
        label = f"{name} sigma={sigma:g}" if sweep else name
        groups_explo[label] = (explo_s[rows, ::stride], explo_a[rows, ::stride])
        groups_exploit[label] = (traj["exploitation_states"][rows], traj["exploitation_actions"][rows])
    figs = {}
    for tag, grouped in (("exploration", groups_explo), ("exploitation", groups_exploit)):
        fig = trajectory_figure(
            grouped,
            f"{task.name}: {tag} (mean +- 2 std over seeds)",
            s_names,
            a_names,
            stride=stride if tag == "exploration" else 1,
        )
        fig.savefig(run_dir / f"{tag}.png", dpi=90)
        figs[tag] = fig
    return figs
