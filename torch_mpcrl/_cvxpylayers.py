"""The only place that imports cvxpylayers' private names (tested against cvxpylayers 1.2.0).

torch_mpcrl's layer path calls cvxpylayers' autograd Function and its parameter
flattening directly, to skip per-call work that the MPC does not need, and its
native backend subclasses cvxpylayers' ``SolverInterface``. These names are not
cvxpylayers' public API; if a cvxpylayers release moves them, importing this module
raises one ImportError that says which name is missing and which version works.
"""

from __future__ import annotations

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
        f"torch_mpcrl needs {SUPPORTED} (found {found}): {err}. "
        f"Install it with: pip install '{SUPPORTED}'"
    ) from err

__all__ = ["SUPPORTED", "SolverInterface", "CustomLayerFunction", "CvxpyLayer",
           "flatten_and_batch_params", "recover_results"]
