"""RMSProp as TensorFlow 1 runs it, with a lean multi-tensor step."""

from collections.abc import Callable, Iterable

import torch as th


class RMSpropTF(th.optim.Optimizer):
    """
    RMSProp with TF1's conventions (as the authors' code's optimiser): the mean square starts at
    ``initial_square_avg`` = 1 (not 0, which damps the first few hundred steps) and epsilon is
    added inside the square root::

        ms <- alpha * ms + (1 - alpha) * g^2;   param <- param - lr * g / sqrt(ms + eps)

    SB3's ``RMSpropTFLike`` computes the same but steps one tensor at a time; a ReMASTER update
    steps two optimisers over ~14 small tensors, so this one does each line above as one
    multi-tensor (``torch._foreach_*``) call.

    :param params: Parameters to optimise.
    :param lr: Learning rate.
    :param alpha: Decay of the mean square (TF's ``decay``).
    :param eps: Added to the mean square inside the root.
    :param initial_square_avg: Initial value of the mean square.
    """

    def __init__(
        self,
        params: Iterable[th.nn.Parameter],
        lr: float = 1e-3,
        alpha: float = 0.99,
        eps: float = 1e-10,
        initial_square_avg: float = 1.0,
    ) -> None:
        if not lr >= 0.0:
            raise ValueError(f"lr must be >= 0, got {lr}")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {alpha}")
        if not eps >= 0.0:
            raise ValueError(f"eps must be >= 0, got {eps}")
        super().__init__(params, dict(lr=lr, alpha=alpha, eps=eps, initial_square_avg=initial_square_avg))

    @th.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        loss = None
        if closure is not None:
            with th.enable_grad():
                loss = closure()
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            grads = [p.grad for p in params]
            square_avgs = []
            for param in params:
                state = self.state[param]
                if not state:
                    state["square_avg"] = th.full_like(param, group["initial_square_avg"])
                square_avgs.append(state["square_avg"])
            # The decay as a 0-d tensor: given a Python number, the multi-tensor kernels on the CPU
            # wrap it into a tensor once per tensor (3x slower here; the same products)
            decay = th.tensor(group["alpha"], dtype=square_avgs[0].dtype, device=square_avgs[0].device)
            th._foreach_mul_(square_avgs, decay)
            th._foreach_addcmul_(square_avgs, grads, grads, value=1.0 - group["alpha"])
            roots = th._foreach_add(square_avgs, group["eps"])
            th._foreach_sqrt_(roots)
            th._foreach_addcdiv_(params, grads, roots, value=-group["lr"])
        return loss
