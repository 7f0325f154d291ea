"""
The LSTM baseline: the same algorithm with the recurrent core swapped through ``policy_kwargs``,
trained side by side with the MTSRNN on the same task and seed.

    python examples/lstm_baseline.py --sequence R --timesteps 15000
"""

import argparse

import gymnasium as gym
import numpy as np
import torch as th

import sb3_remaster  # noqa: F401  (registers SequentialTargets-v0)
from sb3_remaster import ReMASTER


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", default="R")
    parser.add_argument("--timesteps", type=int, default=15_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)

    for name, policy_kwargs in (("MTSRNN", dict()), ("LSTM", dict(rnn_type="lstm"))):
        env = gym.make("SequentialTargets-v0", sequence=args.sequence)
        # LSTM: one level of 75 units, one value head, gamma 1 - 0.16 / 4 = 0.96 (as the original)
        model = ReMASTER("MtsrnnPolicy", env, policy_kwargs=policy_kwargs, seed=args.seed)
        model.learn(total_timesteps=args.timesteps)
        n_params = sum(p.numel() for p in model.policy.trainable_parameters())
        print(
            f"{name:6s} gamma={model.level_gammas} parameters={n_params}: success rate over the last "
            f"{len(model.ep_success_buffer)} training episodes {np.mean(model.ep_success_buffer):.2f}"
        )


if __name__ == "__main__":
    main()
