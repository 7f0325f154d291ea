"""Environments of the paper, registered with gymnasium on import of ``sb3_remaster``."""

import gymnasium

from sb3_remaster.envs.sequential_targets import SequentialTargetsEnv

# Truncation at 128 steps is gymnasium's TimeLimit, so SB3 sees `TimeLimit.truncated` and bootstraps.
MAX_EPISODE_STEPS = 128

if "SequentialTargets-v0" not in gymnasium.registry:
    gymnasium.register(
        id="SequentialTargets-v0",
        entry_point="sb3_remaster.envs.sequential_targets:SequentialTargetsEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )

__all__ = ["MAX_EPISODE_STEPS", "SequentialTargetsEnv"]
