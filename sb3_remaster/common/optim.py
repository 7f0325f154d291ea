"""RMSProp as TensorFlow 1 runs it, on PyTorch's fast (foreach) implementation."""

from collections.abc import Iterable

import torch as th


class RMSpropTF(th.optim.RMSprop):
    """
    ``torch.optim.RMSprop`` whose mean-square statistics start at ``initial_square_avg`` (1, as TF1's
    ``RMSPropOptimizer``) instead of 0, which damps the first few hundred steps. TF adds epsilon
    inside the square root and PyTorch outside it; with the statistics starting at 1 and
    ``eps=1e-10`` the difference is below float precision (spec 3.5). SB3's ``RMSpropTFLike`` matches
    TF exactly but steps one parameter at a time; this one uses PyTorch's multi-tensor kernels.

    :param params: Parameters to optimise.
    :param lr: Learning rate.
    :param alpha: Decay of the mean square (TF's ``decay``).
    :param eps: Added to the root of the mean square.
    :param initial_square_avg: Initial value of the mean square.
    :param kwargs: Other arguments of ``torch.optim.RMSprop`` (momentum and centered are not supported).
    """

    def __init__(
        self,
        params: Iterable[th.nn.Parameter],
        lr: float = 1e-3,
        alpha: float = 0.99,
        eps: float = 1e-10,
        initial_square_avg: float = 1.0,
        **kwargs,
    ) -> None:
        if kwargs.get("momentum", 0) or kwargs.get("centered", False):
            raise ValueError("RMSpropTF supports neither momentum nor centered; use torch.optim.RMSprop")
        super().__init__(params, lr=lr, alpha=alpha, eps=eps, **kwargs)
        # torch creates its state lazily only when it is empty, so pre-filled state is used as is
        for group in self.param_groups:
            for param in group["params"]:
                self.state[param]["step"] = th.zeros((), dtype=th.float32)
                self.state[param]["square_avg"] = th.full_like(param, initial_square_avg)
