"""The only place that imports cvxpylayers' private names (tested against cvxpylayers 1.2.0).

torch_mpcrl's layer path calls cvxpylayers' autograd Function and its parameter
flattening directly, to skip per-call work that the MPC does not need, and its
native backend subclasses cvxpylayers' ``SolverInterface``. These names are not
cvxpylayers' public API; if a cvxpylayers release moves them, importing this module
raises one ImportError that says which name is missing and which version works.
"""

from __future__ import annotations

import torch

SUPPORTED = "cvxpylayers==1.2.0"

try:
    from cvxpylayers.interfaces.base import SolverInterface
    from cvxpylayers.interfaces.custom_if import _CvxpyLayer as CustomLayerFunction
    from cvxpylayers.torch import CvxpyLayer
    from cvxpylayers.torch.cvxpylayer import _flatten_and_batch_params as flatten_and_batch_params
    from cvxpylayers.torch.cvxpylayer import _recover_results as recover_results
except ImportError as err:  # pragma: no cover - exercised by tests/test_cvxpylayers_adapter.py
    try:
        from importlib.metadata import version

        found = version("cvxpylayers")
    except Exception:
        found = "not installed"
    raise ImportError(
        f"torch_mpcrl needs {SUPPORTED} (found {found}): {err}. Install it with: pip install '{SUPPORTED}'"
    ) from err

__all__ = [
    "SUPPORTED",
    "SolverInterface",
    "CustomLayerFunction",
    "CvxpyLayer",
    "flatten_and_batch_params",
    "recover_results",
    "native_layer_call",
]


def native_layer_call(layer: CvxpyLayer, params: list, solver_args: dict) -> tuple:
    """``layer(*params)`` for a layer with a SolverInterface, without its per-call overhead.

    Solves the cvxpy program of (5) or (7) (backend ``"native-layer"`` of
    :class:`torch_mpcrl.mpc.MPC`). Does what ``CvxpyLayer.forward`` does on this path
    (cvxpylayers 1.2.0) but maps the parameters to P, q, [A|b] with dense torch
    matrices built once (instead of scipy sparse products and numpy copies of every
    parameter on every call); the autograd Function and the recovery are
    cvxpylayers' own. Tested equal to ``layer(*params)``.

    Parameters
    ----------
    layer : CvxpyLayer
        A layer built with a ``SolverInterface`` (e.g. :class:`~torch_mpcrl.qp.NativeQP`).
    params : list of torch.Tensor
        The layer's parameters, batched as for ``layer(*params)``.
    solver_args : dict
        Passed to the solver (e.g. ``max_iter``).

    Returns
    -------
    tuple of torch.Tensor
        The layer's variables, as ``layer(*params, solver_args=solver_args)`` returns them.
    """
    ctx = layer.ctx
    key = (params[0].dtype, params[0].device)
    cache = layer.__dict__.setdefault("_dense_maps", {})
    if key not in cache:
        cache[key] = tuple(
            None if m is None else torch.as_tensor(m.toarray(), dtype=key[0], device=key[1])
            for m in (layer._P_scipy, layer._q_scipy, layer._A_scipy)
        )
    P_map, q_map, A_map = cache[key]
    batch = ctx.validate_params(list(params))
    p_stack = flatten_and_batch_params(tuple(params), ctx, batch)
    needs_grad = torch.is_grad_enabled() and any(p.requires_grad for p in params)
    primal, dual, _, _ = CustomLayerFunction.apply(
        None if P_map is None else P_map @ p_stack, q_map @ p_stack, A_map @ p_stack, ctx, solver_args, needs_grad, None
    )
    return recover_results(primal, dual, ctx, batch)
