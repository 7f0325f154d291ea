"""Exploration noise of ReMASTER: an annealed, clipped Ornstein-Uhlenbeck process per env."""

import math

import numpy as np


class AnnealedOUNoise:
    """
    Ornstein-Uhlenbeck action noise as in the original code (spec 5.1), one process per env and
    action dimension. At an episode start the noise is drawn i.i.d. ``N(0, scale^2)``; afterwards::

        n <- clip((1 - theta) n + scale * sqrt(2 theta) * xi, -clip * scale, clip * scale)

    ``scale`` (the paper's e, in action units) is set by the caller each step from its schedule.
    ReMASTER on the CPU kernels runs the same step compiled, on this object's generator and noise
    (``kernels.ou_exploration_kernel``; tests/test_remaster.py holds the two to the same bits).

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
