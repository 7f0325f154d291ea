"""Environments of the paper, registered with gymnasium on import of ``sb3_remaster``."""

import gymnasium

from sb3_remaster.envs.sequential_targets import (
    COLOUR_NAMES,
    COLOURS,
    RENDER_COLOURS,
    SequentialTargetsEnv,
    check_sequence,
)

#: The gymnasium id of the sequential target-reaching task (``gymnasium.make(ENV_ID, sequence=...)``).
ENV_ID = "SequentialTargets-v0"
# Truncation at 128 steps is gymnasium's TimeLimit, so SB3 sees `TimeLimit.truncated` and bootstraps.
MAX_EPISODE_STEPS = 128

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="sb3_remaster.envs.sequential_targets:SequentialTargetsEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )

__all__ = [
    "COLOURS",
    "COLOUR_NAMES",
    "ENV_ID",
    "MAX_EPISODE_STEPS",
    "RENDER_COLOURS",
    "SequentialTargetsEnv",
    "check_sequence",
]
