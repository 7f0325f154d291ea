"""Step rate of the SequentialTargets environment, raw and through ``gymnasium.make``.

Usage::

    .venv/bin/python benchmarks/env_step_rate.py [--seconds 3] [--json PATH]

Actions are drawn uniformly from ``[-1, 1]^2`` beforehand (float32 arrays, as an SB3 policy passes
them), so only ``step`` and the resets after each episode end are timed. One thread; runs in
about ``4 * seconds`` (under 30 s with the default).
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import gymnasium
import numpy as np

import sb3_remaster  # noqa: F401  (registers SequentialTargets-v0)
from sb3_remaster.envs import SequentialTargetsEnv

N_ACTIONS = 4096


def measure(env: gymnasium.Env, seconds: float, seed: int = 0) -> dict[str, float]:
    """Step ``env`` with random actions for about ``seconds``; reset whenever an episode ends."""
    rng = np.random.default_rng(seed)
    actions = list(rng.uniform(-1.0, 1.0, size=(N_ACTIONS, 2)).astype(np.float32))
    env.reset(seed=seed)
    steps = episodes = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        # Check the clock once per block of steps so timing overhead stays negligible.
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
                episodes += 1
        steps += N_ACTIONS
        now = time.perf_counter()
        if now >= deadline:
            break
    elapsed = now - start
    return {"steps": steps, "episodes": episodes, "seconds": elapsed, "steps_per_s": steps / elapsed}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement (default 3)")
    parser.add_argument("--json", metavar="PATH", help="also write the results to PATH as JSON")
    args = parser.parse_args()

    cases = {
        "raw SequentialTargetsEnv()": lambda: SequentialTargetsEnv(),
        'gymnasium.make("SequentialTargets-v0")': lambda: gymnasium.make("SequentialTargets-v0"),
    }
    results = {}
    for name, factory in cases.items():
        env = factory()
        measure(env, 0.2)  # warm-up
        results[name] = measure(env, args.seconds)
        env.close()
        r = results[name]
        print(f"{name:42s} {r['steps_per_s']:>10,.0f} steps/s  ({r['episodes']} episodes)")

    if args.json:
        payload = {
            "python": platform.python_version(),
            "machine": platform.machine(),
            "processor": platform.processor(),
            "results": results,
        }
        with open(args.json, "w") as file:
            json.dump(payload, file, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
