"""
Watch a ReMASTER run in TensorBoard.

    python examples/watch_tensorboard.py            # trains, writing runs/ReMASTER_1
    tensorboard --logdir runs                       # in another terminal, then open http://localhost:6006

Every 4 episodes the run writes rollout/success_rate, rollout/ep_rew_mean, rollout/ep_len_mean,
train/critic_loss, train/value_loss_level_1 and _2 (one per level), train/actor_loss,
train/rho_mean and train/rho_clipped_fraction (importance ratios), train/action_noise and
train/neuronal_noise (the annealed exploration), train/learning_rate and time/fps. Runs are
named ReMASTER_1, ReMASTER_2, ...; a ``learn(reset_num_timesteps=False)`` continues the latest.
"""

import argparse

import gymnasium as gym
import torch as th

from sb3_remaster import ReMASTER


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--logdir", default="runs")
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--sequence", default="RGB")
    args = parser.parse_args()
    th.set_num_threads(1)
    env = gym.make("SequentialTargets-v0", sequence=args.sequence)
    model = ReMASTER("MtsrnnPolicy", env, tensorboard_log=args.logdir, verbose=1, seed=0)
    model.learn(max_episodes=args.episodes, progress_bar=True)


if __name__ == "__main__":
    main()
