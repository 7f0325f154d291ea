"""Exploration noise of ReMASTER: an annealed, clipped Ornstein-Uhlenbeck process per env, and its step."""

import math
from typing import Any, NamedTuple

import numpy as np

from sb3_remaster.common.kernels import ou_exploration_kernel


def gaussian_log_prob(deviation: Any, std: float) -> Any:
    """
    Log-density of a diagonal Gaussian with equal std, summed over the last axis, without the
    constant -log(sqrt(2 pi)) per dimension (it cancels in the importance ratio). Works on numpy
    arrays and tensors.

    :param deviation: action minus mean, (..., action_dim)
    :param std: the std of every dimension
    :return: (...,)
    """
    return (-0.5 * (deviation / std) ** 2).sum(-1) - deviation.shape[-1] * math.log(std)


class Exploration(NamedTuple):
    """One exploration step on the policy's means (``AnnealedOUNoise.step``)."""

    action: np.ndarray  # (n_envs, action_dim): the executed action, unscaled to the action bounds
    scaled_action: np.ndarray  # (n_envs, action_dim): mean + noise in [-1, 1] units (stored)
    log_prob: np.ndarray  # (n_envs,): its log-density under the behaviour policy (``gaussian_log_prob``)
    out_of_bounds: int  # components of ``scaled_action`` outside [-1, 1]


class AnnealedOUNoise:
    """
    Ornstein-Uhlenbeck action noise as in the authors' code, one process per env and action
    dimension. At an episode start the noise is drawn i.i.d. ``N(0, scale^2)``; afterwards::

        n <- clip((1 - theta) n + scale * sqrt(2 theta) * xi, -clip * scale, clip * scale)

    ``scale`` (the paper's e, in action units) is given by the caller each step from its schedule.
    ``step`` is a whole exploration step (the noise, the executed action, its behaviour density),
    in numpy or as one compiled call (``kernels.ou_exploration_kernel``), bit for bit the same.

    :param n_envs: Number of parallel environments.
    :param action_dim: Number of action dimensions.
    :param theta: Mean-reversion rate (paper: 0.3).
    :param clip: Clip at this many ``scale`` (original: 3).
    :param rng: NumPy generator the noise is drawn from.
    """

    def __init__(self, n_envs: int, action_dim: int, theta: float, clip: float, rng: np.random.Generator) -> None:
        if not 0.0 < theta <= 1.0:
            raise ValueError(f"ou_theta must be in (0, 1], got {theta}")
        if not clip > 0.0:
            raise ValueError(f"ou_clip must be > 0, got {clip}")
        self.theta = theta
        self.clip = clip
        self.rng = rng
        self.noise = np.zeros((n_envs, action_dim))
        #: ``_compiled_constants``' last result, with what it was made from
        self._constants: tuple | None = None

    def __call__(self, scale: float, episode_starts: np.ndarray) -> np.ndarray:
        """
        :param scale: Current noise amplitude e.
        :param episode_starts: (n_envs,) True where a new episode begins (restart the process).
        :return: Noise of shape (n_envs, action_dim), to be added to the policy mean.
        """
        xi = self.rng.standard_normal(self.noise.shape)
        stepped = (1.0 - self.theta) * self.noise + scale * math.sqrt(2.0 * self.theta) * xi
        np.clip(stepped, -self.clip * scale, self.clip * scale, out=stepped)
        self.noise = np.where(episode_starts[:, None], scale * xi, stepped)
        return self.noise

    def step(
        self,
        means: np.ndarray,
        episode_starts: np.ndarray,
        scale: float,
        std: float,
        low: np.ndarray,
        high: np.ndarray,
        compiled: bool = False,
    ) -> Exploration:
        """
        One exploration step: the OU step, the executed action ``means + noise``, its log-density
        under the behaviour policy (a Gaussian of std ``std`` around the means) and the action
        unscaled to the bounds as ``BasePolicy.unscale_action`` does.

        :param means: (n_envs, action_dim) the policy's means, float64.
        :param episode_starts: (n_envs,) bool, True where the process restarts.
        :param scale: The current OU amplitude e.
        :param std: The behaviour policy's std (e plus a small epsilon).
        :param low: The action space's low bound (action_dim,). :param high: Its high bound.
        :param compiled: One compiled call (the backend's ``compiled_exploration``) instead of numpy.
        """
        if compiled and np.ndim(low) == 1:
            return self._compiled_step(means, episode_starts, scale, std, low, high)
        noise = self(scale, episode_starts)
        scaled = means + noise
        action = low + (0.5 * (scaled + 1.0) * (high - low))  # BasePolicy.unscale_action
        out_of_bounds = int(np.count_nonzero(np.abs(scaled) > 1.0))
        return Exploration(action, scaled, gaussian_log_prob(noise, std), out_of_bounds)

    def _compiled_step(
        self, means: np.ndarray, episode_starts: np.ndarray, scale: float, std: float, low: np.ndarray, high: np.ndarray
    ) -> Exploration:
        coefs, low64, span = self._compiled_constants(scale, std, low, high)
        xi = self.rng.standard_normal(self.noise.shape)
        # Fresh outputs every step: the caller keeps the actions, the process the noise
        out, log_prob = np.empty((4, *xi.shape)), np.empty(xi.shape[0])
        counts = np.zeros(2, dtype=np.int64)
        ou_exploration_kernel(means, xi, self.noise, episode_starts, coefs, low64, span, out, log_prob, counts)
        if xi.shape[1] > 2:  # gaussian_log_prob's sum of the terms: numpy's summation order
            log_prob = out[2].sum(-1) - coefs[5]
        self.noise = out[0]
        return Exploration(out[3], out[1], log_prob, int(counts[0]))

    def _compiled_constants(
        self, scale: float, std: float, low: np.ndarray, high: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kernel's coefficients and bounds, made again only when the amplitude (once per episode),
        the process's parameters or the bounds change: acting runs this every step."""
        key = (scale, std, self.theta, self.clip)
        cached = self._constants
        if cached is not None and cached[0] == key and cached[1] is low and cached[2] is high:
            return cached[3]
        coefs = np.array(
            [
                1.0 - self.theta,
                scale * math.sqrt(2.0 * self.theta),
                self.clip * scale,
                scale,
                std,
                low.shape[0] * math.log(std),
            ]
        )
        # high - low in the space's dtype, as unscale_action subtracts them (float64 holds both exactly)
        constants = (coefs, low.astype(np.float64), (high - low).astype(np.float64))
        self._constants = (key, low, high, constants)
        return constants
