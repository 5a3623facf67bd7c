"""The warm QP core of a training step: FixedThetaMPC.solve vs DAQP per row (not a test).

For A agents with fixed theta rows, a 60-step closed-loop cart-pendulum trajectory per
agent (actions perturbed by N(0, 0.3^2)); at each step the V problems at the visited
states are solved (a) by ``FixedThetaMPC.solve`` (warm-started active set, value and
envelope statistics included) and (b) by one ``daqp.Model`` per row on the same
reduced QP (H, g(s), G, h(s)), set up once and then updated in f and the bounds (its
workspace keeps the previous active set), QP only. CPU seconds per row.

Run:  python benchmarks/qp_core_warm.py      (a few seconds; needs daqp)
"""

import time

import daqp
import numpy as np
import torch

torch.set_num_threads(1)
from torch_mpcrl.envs import make

task = make("cartpole")
mpc = task.mpc
gen = torch.Generator().manual_seed(0)
for A in (1, 9, 80):
    th = task.theta0 + 0.02 * torch.randn(A, 17, generator=gen, dtype=torch.float64)
    s = task.initial_state(A) + 0.05 * torch.randn(A, 4, generator=gen, dtype=torch.float64)
    traj = []
    with torch.no_grad():
        for k in range(60):  # a closed-loop trajectory per agent
            u = mpc(s, theta=th).action
            traj.append((s, u))
            s = task.step(s, u + 0.3 * torch.randn(A, 1, generator=gen, dtype=torch.float64).clamp(-7, 7)).clamp(-5, 5)
    at = mpc.at(th)
    prog = at.prog
    # (a) FixedThetaMPC: V rows at s, warm, with the value (no gradient)
    t0 = time.process_time()
    for s_, u_ in traj:
        at.solve(s_, validate=False)
    ta = (time.process_time() - t0) / len(traj) / A
    # (b) DAQP Model per row, same reduced QP (H, g(s), G, h(s)), warm (kept workspace), numpy in/out
    H = at.H.numpy()
    G = prog.G.numpy()
    models = []
    for i in range(A):
        m = daqp.Model()
        models.append(m)
    first = True
    t0 = time.process_time()
    for s_, u_ in traj:
        g = (
            torch.einsum("bn,bna->ba", s_, at.Kg)
            + at._kg_maps[0]
            + torch.einsum("bi,bia->ba", torch.cat([at.z_ref, at.x_ref], 1), at._kg_maps[1])
        ).numpy()
        h = (prog.h0 - s_ @ prog.Gs.T).numpy()
        for i in range(A):
            if first:
                models[i].setup(H[i], g[i], G, h[i], np.full_like(h[i], -np.inf))
            else:
                models[i].update(f=g[i], bupper=h[i])
            x, fv, flag, info = models[i].solve()
            assert flag >= 1
        first = False
    tb = (time.process_time() - t0) / len(traj) / A
    print(
        f"A = {A:3d}: FixedThetaMPC {ta * 1e3:.3f} ms/row   DAQP Model (warm, per row) {tb * 1e3:.3f} ms/row   "
        f"ratio {tb / ta:.1f}"
    )
