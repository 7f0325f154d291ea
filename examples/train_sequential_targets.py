"""
Main job: train ReMASTER on the sequential target-reaching task and report the success rate.

    python examples/train_sequential_targets.py --quick            # ~1 minute: the one-target task "R"
    python examples/train_sequential_targets.py                    # the paper's phase 1 (12,000 episodes of RGB)
    python examples/train_sequential_targets.py --episodes 3000 --tensorboard-log runs --save remaster_rgb

Success means completing the sequence within 50 steps (the paper's criterion). The training
success rate is over the last 100 training episodes (with exploration noise); the evaluation runs
fresh episodes with the stochastic policy.
"""

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_remaster  # noqa: F401  (registers SequentialTargets-v0)
from sb3_remaster import ReMASTER


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="short run on the one-target task (sequence R)")
    parser.add_argument("--sequence", default=None, help="target order, e.g. RGB (default), GBR, BGR, R")
    parser.add_argument("--episodes", type=int, default=None, help="training episodes (default: 12000)")
    parser.add_argument("--timesteps", type=int, default=None, help="training env steps (instead of episodes)")
    parser.add_argument("--rnn-type", default="mtsrnn", choices=["mtsrnn", "lstm"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--tensorboard-log", default=None, help="TensorBoard log directory")
    parser.add_argument("--save", default=None, help="save the trained model to this path")
    parser.add_argument("--monitor", default=None, help="write every episode (return, length, success) to this CSV")
    args = parser.parse_args()

    if args.quick:
        sequence = args.sequence or "R"
        timesteps = args.timesteps or 15_000
        episodes = args.episodes
    else:
        sequence = args.sequence or "RGB"
        timesteps, episodes = args.timesteps, args.episodes
    th.set_num_threads(1)  # small matrices: one thread is fastest

    env = Monitor(gym.make("SequentialTargets-v0", sequence=sequence), args.monitor, info_keywords=("is_success",))
    model = ReMASTER(
        "MtsrnnPolicy",
        env,
        policy_kwargs=dict(rnn_type=args.rnn_type),
        tensorboard_log=args.tensorboard_log,
        seed=args.seed,
        verbose=0,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=timesteps, max_episodes=episodes, progress_bar=not args.quick)
    elapsed = time.perf_counter() - start
    train_success = float(np.mean(model.ep_success_buffer)) if model.ep_success_buffer else float("nan")
    print(
        f"trained on {sequence!r}: {model.num_timesteps} steps, {model.episode_num} episodes, {elapsed:.0f} s; "
        f"success rate over the last {len(model.ep_success_buffer)} training episodes: {train_success:.2f}"
    )

    eval_env = Monitor(gym.make("SequentialTargets-v0", sequence=sequence))
    _, lengths = evaluate_policy(
        model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=False, return_episode_rewards=True
    )
    # Episodes are truncated at 128 steps, so one of at most 50 steps completed the sequence
    eval_success = float(np.mean(np.asarray(lengths) <= 50))
    print(f"evaluation over {args.eval_episodes} episodes (stochastic policy): success rate {eval_success:.2f}")
    if args.save:
        model.save(args.save)
        print(f"saved to {args.save}.zip")


if __name__ == "__main__":
    main()
