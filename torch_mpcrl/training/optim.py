"""The update of theta_tilde in (14): an optimiser over the (A, p) rows, with the trainer's fast SGD step.

(14) is an SGD step of size alpha on the semi-gradient loss
-(delta.detach() Q_theta_tilde).sum(); rows (agents) are independent, so any
per-element torch optimiser keeps the agents independent too.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["ThetaOptimizer"]


class ThetaOptimizer:
    """The optimiser that owns theta_tilde (an (A, p) leaf tensor) and steps it on a given loss gradient.

    Parameters
    ----------
    theta_tilde : torch.Tensor
        (A, p) leaf tensor, updated in place.
    optimizer : {"sgd", "momentum", "adam"} or callable
        ``"sgd"`` is SGD(lr=alpha), i.e. (14) exactly; ``"momentum"`` SGD(lr=alpha,
        momentum=0.9); ``"adam"`` Adam(lr=alpha). A callable gets ``[theta_tilde]`` and
        returns a ``torch.optim.Optimizer`` (its own lr).
    alpha : float
        Step size of the named optimisers.
    lr_scheduler : callable, optional
        ``lr_scheduler(optimizer)`` -> a ``torch.optim.lr_scheduler`` object.
    bounds : tuple of torch.Tensor, optional
        (low, high), each (p,): with it every step is projected onto the box.
    """

    def __init__(
        self,
        theta_tilde: torch.Tensor,
        optimizer: str | Callable[[list[torch.Tensor]], Any],
        alpha: float,
        lr_scheduler: Callable[[torch.optim.Optimizer], Any] | None = None,
        bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        self.theta_tilde = theta_tilde
        self.bounds = bounds
        self.optimizer = self._make(optimizer, alpha)
        self.lr_scheduler = lr_scheduler(self.optimizer) if lr_scheduler is not None else None

    def _make(self, optimizer, alpha: float) -> torch.optim.Optimizer:
        params = [self.theta_tilde]
        if callable(optimizer):
            opt = optimizer(params)
            if not isinstance(opt, torch.optim.Optimizer):
                raise TypeError(f"optimizer factory must return a torch.optim.Optimizer; got {type(opt)}")
            owned = [q for group in opt.param_groups for q in group["params"]]
            if len(owned) != 1 or owned[0] is not self.theta_tilde:
                raise ValueError("optimizer factory must optimise exactly the list of parameters it is given")
            return opt
        if optimizer == "sgd":
            return torch.optim.SGD(params, lr=alpha)
        if optimizer == "momentum":
            return torch.optim.SGD(params, lr=alpha, momentum=0.9)
        return torch.optim.Adam(params, lr=alpha)

    def step(self, loss_grad: torch.Tensor) -> None:
        """One optimiser step on theta_tilde, given the gradient (A, p) of its loss (then the projection)."""
        group = self.optimizer.param_groups[0]
        if (
            type(self.optimizer) is torch.optim.SGD
            and len(self.optimizer.param_groups) == 1
            and not (group["momentum"] or group["weight_decay"] or group["maximize"])
        ):
            with torch.no_grad():  # what SGD.step does here (param += -lr grad), without its per-call overhead
                self.theta_tilde.add_(loss_grad, alpha=-group["lr"])
        else:
            self.theta_tilde.grad = loss_grad.detach().clone()
            self.optimizer.step()
            self.theta_tilde.grad = None
        if self.bounds is not None:
            with torch.no_grad():
                self.theta_tilde.copy_(torch.maximum(torch.minimum(self.theta_tilde, self.bounds[1]), self.bounds[0]))

    def end_batch(self) -> None:
        """Step the learning-rate scheduler (once per batch), if any."""
        if self.lr_scheduler is not None:
            self.lr_scheduler.step()

    def state_dict(self) -> dict[str, Any]:
        """Deep copies of the optimiser's (and scheduler's) state."""
        return copy.deepcopy(
            {
                "optimizer": self.optimizer.state_dict(),
                "lr_scheduler": None if self.lr_scheduler is None else self.lr_scheduler.state_dict(),
            }
        )

    def load_state_dict(self, st: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        st = copy.deepcopy(st)
        self.optimizer.load_state_dict(st["optimizer"])
        if self.lr_scheduler is not None and st.get("lr_scheduler") is not None:
            self.lr_scheduler.load_state_dict(st["lr_scheduler"])
