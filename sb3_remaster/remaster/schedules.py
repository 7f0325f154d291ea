"""
ReMASTER's exploration schedules: the OU action-noise amplitude and the neuronal-noise multiplier,
each an exponential decay per episode (or env step) since the schedules (re)started, or an SB3-style
schedule of the remaining progress. A mixin of ``ReMASTER``, which restarts them per phase
(``restart_schedules``) and puts them on the policy every step (``_apply_noise_schedules``).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np


class NoiseSchedules:
    """The schedules' part of ``ReMASTER`` (its attributes are the algorithm's constructor arguments)."""

    noise_schedule_unit: str
    action_noise_scale: float
    action_noise_floor: float
    action_noise_decay: Any
    neuronal_noise_decay: Any
    num_timesteps: int
    _episode_num: int
    _schedule_start_episode: int
    _warmup_start_timestep: int
    _current_progress_remaining: float
    policy: Any
    target_policy: Any

    #: Allowed values of ``noise_schedule_unit``.
    NOISE_SCHEDULE_UNITS: ClassVar[tuple[str, ...]] = ("episode", "step")

    @staticmethod
    def _is_number(value: Any) -> bool:
        """A real number (Python's or NumPy's, not a bool) that compares with floats."""
        return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))

    def _check_noise_schedules(self) -> None:
        """ValueError for bad noise-schedule arguments, naming the argument and what it allows."""
        if self.noise_schedule_unit not in self.NOISE_SCHEDULE_UNITS:
            raise ValueError(
                f"noise_schedule_unit must be one of {self.NOISE_SCHEDULE_UNITS}, got {self.noise_schedule_unit!r}"
            )
        for name in ("action_noise_scale", "action_noise_floor"):
            value = getattr(self, name)
            if not (self._is_number(value) and value >= 0.0):
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        for name in ("action_noise_decay", "neuronal_noise_decay"):
            value = getattr(self, name)
            if callable(value):
                self._decay_factor(name)  # the schedule's value at the start (progress_remaining = 1)
            elif not (self._is_number(value) and value >= 0.0):
                raise ValueError(
                    f"{name} must be a number >= 0 (a decay rate per {self.noise_schedule_unit}) or a callable "
                    f"of progress_remaining returning the decay factor, got {value!r}"
                )

    @property
    def schedule_episode(self) -> int:
        """Episodes finished (summed over envs) since the noise schedules (re)started."""
        return max(self._episode_num - self._schedule_start_episode, 0)

    @property
    def schedule_step(self) -> int:
        """Env steps (summed over envs) since the noise schedules (re)started."""
        return max(self.num_timesteps - self._warmup_start_timestep, 0)

    @property
    def schedule_count(self) -> int:
        """n of the exponential decays: ``schedule_episode`` or ``schedule_step`` (``noise_schedule_unit``)."""
        return self.schedule_step if self.noise_schedule_unit == "step" else self.schedule_episode

    def _decay_factor(self, name: str) -> float:
        """exp(-decay * n) of the decay ``name``, or its schedule's value at the current progress."""
        decay = getattr(self, name)
        if callable(decay):
            progress = self._current_progress_remaining
            factor = decay(progress)
            if not (self._is_number(factor) and math.isfinite(factor) and factor >= 0.0):
                raise ValueError(
                    f"{name}, a schedule of progress_remaining, must return a finite number >= 0, "
                    f"got {factor!r} at progress_remaining={progress}"
                )
            return float(factor)
        return math.exp(-decay * self.schedule_count)

    @property
    def action_noise_amplitude(self) -> float:
        """Current OU amplitude e = scale * exp(-decay * n) + floor (or scale * decay(progress) + floor)."""
        return self.action_noise_scale * self._decay_factor("action_noise_decay") + self.action_noise_floor

    @property
    def neuronal_noise_multiplier(self) -> float:
        """Current factor exp(-decay * n) (or decay(progress)) on every level's neuronal noise std."""
        return self._decay_factor("neuronal_noise_decay")

    def _noise_levels(self) -> tuple[float, float]:
        """
        ``(neuronal_noise_multiplier, action_noise_amplitude)``, read every step: with both decays
        given as rates, computed again only when their inputs change (once per episode, or per step
        with ``noise_schedule_unit="step"``); a schedule of the progress is called every time.
        """
        action_decay, neuronal_decay = self.action_noise_decay, self.neuronal_noise_decay
        if callable(action_decay) or callable(neuronal_decay):
            return self.neuronal_noise_multiplier, self.action_noise_amplitude
        # The count's inputs directly (schedule_count without its properties' calls)
        if self.noise_schedule_unit == "step":
            count = self.num_timesteps - self._warmup_start_timestep
        else:
            count = self._episode_num - self._schedule_start_episode
        key = (count, action_decay, neuronal_decay, self.action_noise_scale, self.action_noise_floor)
        cached = self.__dict__.get("_noise_levels_cache")
        if cached is None or cached[0] != key:
            cached = self._noise_levels_cache = (key, (self.neuronal_noise_multiplier, self.action_noise_amplitude))
        return cached[1]

    def _apply_noise_schedules(self) -> float:
        """Put the neuronal noise multiplier and the action std on their schedules; returns the amplitude."""
        # Set only on change: nn.Module attribute writes are slow, and this runs every step
        multiplier, amplitude = self._noise_levels()
        if self.policy.core.noise_multiplier != multiplier:
            self.policy.core.noise_multiplier = multiplier
            if self.target_policy is not None:
                self.target_policy.core.noise_multiplier = multiplier
        if self.policy.action_std != amplitude:
            self.policy.action_std = amplitude
        return amplitude
