"""The agent learns: success rates that a random policy does not reach."""

import gymnasium as gym
import numpy as np
import pytest

from sb3_remaster import ReMASTER


def random_success_rate(sequence: str, n_episodes: int = 200) -> float:
    env = gym.make("SequentialTargets-v0", sequence=sequence)
    env.action_space.seed(0)
    successes = []
    for episode in range(n_episodes):
        env.reset(seed=episode)
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
        successes.append(info["is_success"])
    return float(np.mean(successes))


def test_learns_one_target_task():
    """Sequence "R", a smaller network and faster schedules than the paper's, about a minute."""
    model = ReMASTER(
        "MtsrnnPolicy",
        gym.make("SequentialTargets-v0", sequence="R"),
        policy_kwargs=dict(level_sizes=(32, 16)),
        learning_rate=1e-3,
        actor_learning_rate=3e-4,
        learning_starts=500,
        action_noise_decay=1 / 150,
        neuronal_noise_decay=1 / 150,
        stats_window_size=50,
        seed=0,
    )
    model.learn(total_timesteps=8000)
    learned = float(np.mean(model.ep_success_buffer))
    random = random_success_rate("R")
    print(f"success rate over the last 50 training episodes {learned:.2f}, random policy {random:.3f}")
    assert random < 0.1
    assert learned >= 0.6


@pytest.mark.slow
def test_learns_full_task_at_paper_settings():
    """The paper's phase 1 (12,000 episodes of RGB, default arguments); takes about an hour or more."""
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", seed=0)
    model.learn()
    learned = float(np.mean(model.ep_success_buffer))
    print(f"success rate over the last 100 training episodes {learned:.2f}, random policy 0")
    assert random_success_rate("RGB", 100) == 0.0
    assert learned >= 0.8
