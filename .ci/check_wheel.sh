#!/usr/bin/env bash
# The release check: sdist and wheel build, twine accepts them, and the wheel installed into a fresh
# virtual environment outside the repository trains the main job for a few batches and runs the MPC
# layer, with the installed package read-only (Numba's compiled-kernel cache then goes to the user's
# cache folder). Run by .ci/run; needs the dev extra (build, twine) in the calling environment.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
undo=true
trap 'eval "$undo"; rm -rf "$work"' EXIT

python -m build --sdist --wheel --outdir "$work/dist" "$root" > "$work/build.log" 2>&1 || { cat "$work/build.log"; exit 1; }
python -m twine check --strict "$work"/dist/*
python3 -m venv "$work/venv"
"$work/venv/bin/python" -m pip install -q --upgrade pip
"$work/venv/bin/pip" install -q torch==2.13.0      # the CPU build on disk, as in .ci/run
"$work/venv/bin/pip" install -q "$work"/dist/*.whl

site=$("$work/venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
if [ "$(id -u)" = 0 ] && command -v chattr > /dev/null && chattr -R +i "$site/torch_mpcrl" 2> /dev/null; then
  undo="chattr -R -i '$site/torch_mpcrl'"         # root writes anywhere: make the package immutable instead
else
  chmod -R a-w "$site/torch_mpcrl"; undo="chmod -R u+w '$site/torch_mpcrl'"
fi
mkdir -p "$work/outside/home"
cd "$work/outside"                                   # nothing of the repository on the path
export HOME="$work/outside/home" PYTHONPATH= NUMBA_CACHE_DIR=
"$work/venv/bin/torch-mpcrl-train" --env cartpole --explore variance --batches 3 --save-every 1 --no-progress \
  --logdir runs > train.log 2>&1 || { cat train.log; exit 1; }
grep -q "run folder: " train.log || { cat train.log; exit 1; }
"$work/venv/bin/python" - <<'PY'
import torch

import torch_mpcrl

task = torch_mpcrl.envs.make("lqr")
mpc = task.mpc
layer = torch.nn.Sequential(torch.nn.Linear(2, 2, dtype=torch.float64))
s = layer(torch.randn(4, 2, dtype=torch.float64))
theta = mpc.theta.detach().expand(4, -1).clone().requires_grad_(True)
q = mpc.q_value(s, torch.zeros(4, mpc.n_action, dtype=torch.float64), theta=theta)
q.sum().backward()
assert torch.isfinite(theta.grad).all() and theta.grad.abs().sum() > 0
print("installed wheel:", torch_mpcrl.__file__, "MPC layer Q", tuple(q.shape), "dQ/dtheta", tuple(theta.grad.shape))
PY
ls "$HOME/.cache/numba" > /dev/null 2>&1 && echo "numba cache in the user's cache folder: $(ls -R "$HOME/.cache/numba" | grep -c nbc) kernels"
echo "wheel check passed"
