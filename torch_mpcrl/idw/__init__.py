"""IDW interpolation and variance of the value function (paper Sec. IV, eqs. 18-24, 27).

Notation follows "Variance-driven exploration for learning-based MPC": a point is
``eta = (theta, s)`` in R^q (parameters first, then state), the data set D holds
points ``eta_i`` with value targets ``V_t,i`` (e.g. the p-step TD targets of eq. 26),
and ``V_hat(eta)`` is the (MPC) predictor whose IDW variance is ``r^2`` (eq. 24).
The gradient (28) is obtained by autograd through :meth:`IDWVariance.forward`.

Numerics
--------
* Distances (19) use the expanded form ``|a|^2 + |b|^2 - 2 a.b`` as one GEMM of
  augmented matrices, with both sides taken relative to the mean of the stored
  ``phi(eta_i)``.  Entries where that form loses relative precision,
  ``d^2 <= eps^(1/4) (|a|^2 + max_i |b_i|^2)`` (i.e. near stored points), are
  recomputed with the difference form ``|a - b|^2``, so ``d^2`` and its gradient
  stay accurate (relative error ~1e-11 instead of ~eps / d^2).
* ``d^2`` is floored at ``D2_FLOOR = 1e-30``.  At a stored point (``d^2 = 0``) this
  makes ``v`` one-hot to within ``1e-30 / d_j^2`` (the exact case of eq. 22); the
  floor only acts at scaled distances below 1e-15, where the true gradient of ``v``
  is itself O(1e-15), and it keeps every ``1 / d^2`` and ``log d^2`` finite.
* The selection (22) is normalised by the weight of the nearest point k:
  ``u_i = w_i / w_k = c r_i <= 1``, ``v = u / sum(u)``.  For (21) this is done in log
  space, ``u_i = exp(L_k - L_i)`` with ``L = -log w = d^2 + log d^2`` (a max-shifted
  ``softmax(log w)``), so nothing under- or overflows, even at ``d^2 ~ 1e4``.
* The k-th term is written out analytically with ``u_k = 1`` (a constant), and the
  other sums ``sum_{i != k} u_i [1, t_i, t_i^2]`` (``t = V_t - mean(V_t)``) come from
  one GEMM.  The gradient w.r.t. ``d_k^2`` is carried by the factor ``c`` of the
  small off-k sums, so autograd never forms the cancelling ``1 - v_k`` of a plain
  softmax, which makes the gradient noisy (error ~ eps / |phi(eta) - phi(eta_k)|)
  close to a stored point.  (24) is then
  ``r^2 = ((t_k - h)^2 + sum_{i != k} u_i (t_i - h)^2) / sum_i u_i``, ``h = V_hat -
  mean(V_t)``, the off-k part expanded in powers of ``t_i``.
* Without autograd on the CPU (a batch's variance statistics: 300 queries x 5000
  points) the same operations run on blocks of 16 query rows in NumPy and Numba
  (:func:`~torch_mpcrl.idw.distances.host_sums`), so the (rows, M) arrays stay in the cache; values equal the
  autograd path's to rounding (~1e-15 relative), 2-3x faster on a run's data.

Modules: :mod:`~torch_mpcrl.idw.variance` (:class:`IDWVariance`), :mod:`~torch_mpcrl.idw.distances`
((19)-(22) and their compiled kernels), :mod:`~torch_mpcrl.idw.rule27` (rule (27), compiled).
"""

from torch_mpcrl.idw.distances import D2_FLOOR, augment, expanded_rows, squared_distances
from torch_mpcrl.idw.rule27 import rule_27, sums_27
from torch_mpcrl.idw.variance import IDWVariance

__all__ = ["IDWVariance", "D2_FLOOR", "augment", "expanded_rows", "squared_distances", "sums_27", "rule_27"]
