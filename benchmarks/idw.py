"""Benchmark of torch_mpcrl.idw.IDWVariance (not a test).

Times the IDW variance (24) plus its gradient (28) w.r.t. eta and V_hat (autograd
backward) for Q = 27 queries against M = 5000 stored points of dimension q = 30,
single-threaded, float64, and ``add`` of 200 points into a full data set (rule 27).

Then the statistics of a training batch, (24) without gradient at the batch's 300 states
against a full data set of 5000 points of a run (q = 21, points on trajectories: thousands of
query-point pairs in the cancellation zone of the expanded distance), on the host path
(NumPy + Numba in blocks of rows, what ``torch.no_grad`` on the CPU uses) and on the torch
path (``IDWVariance.host_path = False``), interleaved.

Run:  PYTHONPATH=. python benchmarks/idw.py
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

from torch_mpcrl.idw import IDWVariance, expanded_rows

Q, M, DIM, TARGET_MS = 27, 5000, 30, 2.0


def median_ms(fn: Callable[[], object], reps: int, warmup: int) -> tuple[float, float, float]:
    """Median, 10th and 90th percentile wall time of ``fn()`` in ms."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    q = statistics.quantiles(times, n=10)
    return statistics.median(times), q[0], q[-1]


def full_idw(weighting: str, gen: torch.Generator) -> IDWVariance:
    eta_min, eta_max = -torch.ones(DIM, dtype=torch.float64), 2.0 * torch.ones(DIM, dtype=torch.float64)
    idw = IDWVariance(eta_min, eta_max, weighting=weighting, max_samples=M)
    points = eta_min + 3.0 * torch.rand(M, DIM, generator=gen, dtype=torch.float64)
    idw.add(points, torch.randn(M, generator=gen, dtype=torch.float64))
    return idw


def main() -> None:
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    rows = []
    for weighting in ("exp", "inverse"):
        idw = full_idw(weighting, gen)
        eta = (-1.0 + 3.0 * torch.rand(Q, DIM, generator=gen, dtype=torch.float64)).requires_grad_()
        v_hat = torch.randn(Q, generator=gen, dtype=torch.float64, requires_grad=True)

        def r2_and_grad() -> None:
            eta.grad = v_hat.grad = None
            idw(eta, v_hat).sum().backward()

        def r2_only() -> None:
            with torch.no_grad():
                idw(eta, v_hat)

        rows.append((f"r2 + grad (eta, V_hat), {weighting}", *median_ms(r2_and_grad, 200, 20), f"{TARGET_MS:g}"))
        rows.append((f"r2 forward only, {weighting}", *median_ms(r2_only, 200, 20), "-"))

    idw = full_idw("exp", gen)
    n_rep = []

    def add_200() -> None:
        batch = -1.0 + 3.0 * torch.rand(200, DIM, generator=gen, dtype=torch.float64)
        n_rep.append(idw.add(batch, torch.randn(200, generator=gen, dtype=torch.float64))[1])

    rows.append(("add 200 points to a full set (27)", *median_ms(add_200, 20, 2), "-"))
    assert idw.n_points == M

    print(f"IDWVariance: Q={Q} queries, M={M} points, q={DIM}, float64, torch {torch.__version__}, 1 thread")
    print(f"{'case':40s} {'median ms':>10s} {'p10':>8s} {'p90':>8s} {'target ms':>10s}")
    for name, med, p10, p90, target in rows:
        print(f"{name:40s} {med:10.3f} {p10:8.3f} {p90:8.3f} {target:>10s}")
    print(f"add: {statistics.median(n_rep):.0f} of 200 points replaced a stored one (median)")
    batch_statistics(gen)


def trajectories(n: int, q: int, gen: torch.Generator) -> torch.Tensor:
    """n points eta = (theta, s) in [-1, 1]^q on trajectories of 300 steps, as a run's: theta
    moves little from batch to batch, the state settles from a random start to the equilibrium."""
    decay = torch.exp(-torch.arange(300.0, dtype=torch.float64) / 30)[:, None]
    rows = []
    for _ in range(-(-n // 300)):
        theta = 0.2 + 1e-3 * torch.randn(1, q - 4, generator=gen, dtype=torch.float64)
        s = (torch.rand(1, 4, generator=gen, dtype=torch.float64) - 0.5) * decay
        noise = 4e-3 * torch.randn(300, 4, generator=gen, dtype=torch.float64)
        rows.append(torch.cat([theta.expand(300, -1), s + noise], 1))
    return torch.cat(rows)[:n]


def batch_statistics(gen: torch.Generator) -> None:
    q, queries = 21, 300
    idw = IDWVariance(-torch.ones(q, dtype=torch.float64), torch.ones(q, dtype=torch.float64), max_samples=M)
    idw.add(trajectories(M, q, gen), 100.0 * torch.rand(M, generator=gen, dtype=torch.float64))
    eta, v_hat = trajectories(queries, q, gen), 100.0 * torch.rand(queries, generator=gen, dtype=torch.float64)
    a = idw.scale(eta) - idw._origin
    rows, thr = expanded_rows(a, idw._phi_aug[:, :M])
    zone = int((rows @ idw._phi_aug[:, :M] <= thr).sum())
    times: dict[bool, list[float]] = {True: [], False: []}
    values = {}
    for _ in range(30):  # interleaved
        for host in (True, False):
            IDWVariance.host_path = host
            with torch.no_grad():
                t0 = time.process_time()
                values[host] = idw(eta, v_hat)
                times[host].append(1e3 * (time.process_time() - t0))
    IDWVariance.host_path = True
    diff = float(((values[True] - values[False]).abs() / values[False].abs().clamp_min(1e-300)).max())
    h, t = statistics.median(times[True]), statistics.median(times[False])
    print(
        f"\nbatch statistics, (24) without gradient: {queries} queries x {M} points, q = {q}, "
        f"{zone} pairs in the cancellation zone"
    )
    print(
        f"  host path (NumPy + Numba) {h:7.2f} ms   torch path {t:7.2f} ms   torch/host {t / h:4.1f}x   "
        f"max rel. difference {diff:.1e}   (CPU ms, median of 30)"
    )


if __name__ == "__main__":
    main()
