"""
Training speed of ReMASTER against SB3 peers and a plain-PyTorch reference update, in one run.

    python benchmarks/throughput.py [--quick] [--json PATH]

Everything runs on SequentialTargets-v0 with one torch thread. Figures from different runs or
machines are not comparable; compare the ratios inside one run. ``--quick`` finishes within ~60 s.

Measured (ReMASTER on the compiled CPU kernels with the fused update, the default on the CPU, beside
``fused_update=False``, the kernels with the update in parts, and ``cpu_kernels=False``, PyTorch
throughout, the path before the kernels and on CUDA):
- training throughput (env steps per second inside ``learn``, the warm-up excluded) of ReMASTER
  (MTSRNN at the paper's settings), ReMASTER with the LSTM core, SB3 SAC (MlpPolicy, defaults) and
  sb3-contrib RecurrentPPO (MlpLstmPolicy, defaults);
- ReMASTER's time per update (``train()`` with one gradient step, sampling included) against the
  plain reference (``benchmarks/reference_update.py``) on the same batch shapes, and the floor: the
  matrix products of one update alone;
- acting time per env step (the policy step, the noise and the bookkeeping in ``_sample_action``);
- collection without updates per env step, beside SAC's, and the VecEnv step alone: the rest (storing
  the transition, SB3's loop and callbacks) is what a leaner ``collect_rollouts`` could cut at most;
- the same update with the LSTM core (fused, ``fused_update=False`` and ``cpu_kernels=False``);
- how the update time grows with the sequence length (10, 25, 50) and the level sizes.
"""

import argparse
import json
import os
import platform
import sys
import time
from typing import Any

import numpy as np
import torch as th
from sb3_contrib import RecurrentPPO
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference_update import make_plain, plain_update  # noqa: E402

from sb3_remaster import ReMASTER
from sb3_remaster.envs import ENV_ID  # noqa: E402


class TimeAfterWarmup(BaseCallback):
    """Clock from the first step after ``warmup`` steps to the end of training."""

    def __init__(self, warmup: int) -> None:
        super().__init__()
        self.warmup = warmup
        self.start_time: float | None = None
        self.start_steps = 0

    def _on_step(self) -> bool:
        if self.start_time is None and self.num_timesteps >= self.warmup:
            self.start_time, self.start_steps = time.perf_counter(), self.num_timesteps
        return True

    def steps_per_second(self) -> float:
        assert self.start_time is not None
        return (self.num_timesteps - self.start_steps) / (time.perf_counter() - self.start_time)


def training_throughput(model, warmup: int, steps: int) -> float:
    clock = TimeAfterWarmup(warmup)
    model.learn(total_timesteps=warmup + steps, callback=clock)
    return clock.steps_per_second()


def timed(fn, repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls (after two warm-up calls)."""
    fn(), fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def filled_remaster(**kwargs) -> ReMASTER:
    model = ReMASTER("MtsrnnPolicy", ENV_ID, learning_starts=10**9, seed=0, **kwargs)
    model.learn(total_timesteps=3000)  # collect only
    return model


def update_ms(model: ReMASTER, repeats: int) -> float:
    return 1e3 * timed(lambda: model.train(gradient_steps=1, batch_size=model.batch_size), repeats)


def reference_update_ms(model: ReMASTER, sizes, repeats: int) -> float:
    net, optimizers = make_plain(sizes)
    data = model.replay_buffer.sample(model.batch_size)
    args = (data.observations, data.next_observations, data.actions, data.rewards, data.dones, data.mask)
    return 1e3 * timed(lambda: plain_update(net, optimizers, *args, data.behaviour_log_probs), repeats)


def act_us(n_envs: int, repeats: int, cpu_kernels: bool, rnn_type: str = "mtsrnn") -> float:
    model = ReMASTER(
        "MtsrnnPolicy",
        make_vec_env(ENV_ID, n_envs=n_envs, seed=0),
        learning_starts=10**9,
        seed=0,
        policy_kwargs=dict(cpu_kernels=cpu_kernels, rnn_type=rnn_type),
    )
    model.learn(total_timesteps=10 * n_envs)  # sets up _last_obs and the rollout state
    return 1e6 * timed(lambda: model._sample_action(0, None, n_envs), repeats) / n_envs


def collection_us(model, steps: int) -> float:
    """Microseconds per env step of ``learn`` with no update at all (``learning_starts`` beyond the
    run): acting, the env, storing the transition and SB3's own loop and callbacks."""
    return 1e6 / training_throughput(model, 200, steps)


def env_step_us(n_envs: int, repeats: int) -> float:
    """The VecEnv's step alone (the DummyVecEnv of Monitor-wrapped envs ``learn`` uses), random actions."""
    env = make_vec_env(ENV_ID, n_envs=n_envs, seed=0)
    env.reset()
    env.action_space.seed(0)
    actions = np.stack([env.action_space.sample() for _ in range(n_envs)])
    seconds = timed(lambda: env.step(actions), repeats)
    env.close()
    return 1e6 * seconds / n_envs


def products_floor_ms(repeats: int, n_seq: int = 16, seq_len: int = 25, sizes=(100, 50), obs_dim: int = 12) -> float:
    """
    The floor of one update at the paper's sizes on this machine: only its matrix products, as
    preallocated float32 numpy products (BLAS) in the order the kernels make them. Forward of the
    three passes (seq_len + 1 steps, 3 * n_seq columns): per level the recurrent, bottom-up and
    top-down products; backward (seq_len steps, 2 losses side by side): the same, transposed; the
    weight gradients: one product per weight over the window.
    """
    rng = np.random.default_rng(0)
    n1, n2 = sizes
    f32 = np.float32
    w = {name: rng.standard_normal(shape).astype(f32) for name, shape in
         dict(inp=(obs_dim, n1), r1=(n1, n1), r2=(n2, n2), up=(n1, n2), down=(n2, n1)).items()}
    cols_f, cols_b = 3 * n_seq, 2 * n_seq
    c1, c2 = rng.standard_normal((cols_f, n1)).astype(f32), rng.standard_normal((cols_f, n2)).astype(f32)
    g1, g2 = rng.standard_normal((cols_b, n1)).astype(f32), rng.standard_normal((cols_b, n2)).astype(f32)
    d1, d2 = np.empty((cols_f, n1), f32), np.empty((cols_f, n2), f32)
    e1, e2 = np.empty((cols_b, n1), f32), np.empty((cols_b, n2), f32)
    x = rng.standard_normal(((seq_len + 1) * cols_f, obs_dim)).astype(f32)
    xin = np.empty(((seq_len + 1) * cols_f, n1), f32)
    hist1 = rng.standard_normal((n1, seq_len * n_seq)).astype(f32)
    hist2 = rng.standard_normal((n2, seq_len * n_seq)).astype(f32)
    adj1 = rng.standard_normal((2, seq_len * n_seq, n1)).astype(f32)
    adj2 = rng.standard_normal((2, seq_len * n_seq, n2)).astype(f32)
    out = {k: np.empty((2, *v.shape), f32) for k, v in w.items()}
    xg = rng.standard_normal((obs_dim, seq_len * n_seq)).astype(f32)

    def update() -> None:
        np.dot(x, w["inp"], out=xin)
        for _ in range(seq_len + 1):
            np.dot(c1, w["r1"], out=d1)
            np.dot(c2, w["down"], out=d1)
            np.dot(c2, w["r2"], out=d2)
            np.dot(c1, w["up"], out=d2)
        for _ in range(seq_len):
            np.dot(g2, w["r2"].T, out=e2)
            np.dot(g2, w["up"].T, out=e1)
            np.dot(g1, w["r1"].T, out=e1)
            np.dot(g1, w["down"].T, out=e2)
        for k in range(2):
            np.dot(hist1, adj1[k], out=out["r1"][k])
            np.dot(hist2, adj2[k], out=out["r2"][k])
            np.dot(hist1, adj2[k], out=out["up"][k])
            np.dot(hist2, adj1[k], out=out["down"][k])
            np.dot(xg, adj1[k], out=out["inp"][k])

    return 1e3 * timed(update, repeats)


def machine() -> dict:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return dict(
        cpu=cpu,
        cores=os.cpu_count(),
        torch=th.__version__,
        threads=th.get_num_threads(),
        python=platform.python_version(),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="short measurements (about a minute)")
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    args = parser.parse_args()
    th.set_num_threads(1)
    steps = 300 if args.quick else 4000
    repeats = 15 if args.quick else 60
    results: dict = dict(machine=machine(), quick=args.quick)

    def report(key, value, unit):
        results[key] = value
        print(f"{key:32s} {value:10.2f} {unit}", flush=True)

    # Training throughput, warm-up excluded: the compiled CPU kernels (the default on the CPU) and
    # PyTorch throughout (cpu_kernels=False, the path before the kernels and on CUDA)
    report(
        "remaster_steps_per_s", training_throughput(ReMASTER("MtsrnnPolicy", ENV_ID, seed=0), 2560, steps), "steps/s"
    )
    unfused = ReMASTER("MtsrnnPolicy", ENV_ID, seed=0, fused_update=False)
    report("remaster_unfused_steps_per_s", training_throughput(unfused, 2560, steps), "steps/s  (fused_update=False)")
    pytorch = ReMASTER("MtsrnnPolicy", ENV_ID, seed=0, policy_kwargs=dict(cpu_kernels=False))
    report("remaster_pytorch_steps_per_s", training_throughput(pytorch, 2560, steps), "steps/s  (cpu_kernels=False)")
    lstm = ReMASTER("MtsrnnPolicy", ENV_ID, policy_kwargs=dict(rnn_type="lstm"), seed=0)
    report("lstm_steps_per_s", training_throughput(lstm, 2560, steps), "steps/s")
    report("sac_steps_per_s", training_throughput(SAC("MlpPolicy", ENV_ID, seed=0), 100, steps), "steps/s")
    ppo = RecurrentPPO("MlpLstmPolicy", ENV_ID, seed=0)
    report("recurrent_ppo_steps_per_s", training_throughput(ppo, 0, 512 if args.quick else 4096), "steps/s")
    results["remaster_over_sac"] = results["remaster_steps_per_s"] / results["sac_steps_per_s"]
    results["remaster_unfused_over_sac"] = results["remaster_unfused_steps_per_s"] / results["sac_steps_per_s"]
    results["remaster_pytorch_over_sac"] = results["remaster_pytorch_steps_per_s"] / results["sac_steps_per_s"]
    # 8 envs: acting is batched, and (SB3's train_freq counts VecEnv steps) one update per 16 env
    # steps instead of 2, so this changes the replay ratio; gradient_steps=8 would keep it
    vec_model = ReMASTER("MtsrnnPolicy", make_vec_env(ENV_ID, n_envs=8, seed=0), seed=0)
    report("remaster_8_envs_steps_per_s", training_throughput(vec_model, 2560, 4 * steps), "steps/s (8 envs)")

    # One update, against the plain reference on the same shapes
    model = filled_remaster()
    report("update_ms", update_ms(model, repeats), "ms")
    model.fused_update = False
    report("update_unfused_ms", update_ms(model, repeats), "ms  (fused_update=False)")
    model.fused_update = None
    model.policy.set_cpu_kernels(False)
    report("update_pytorch_ms", update_ms(model, repeats), "ms  (cpu_kernels=False)")
    report("reference_update_ms", reference_update_ms(model, (100, 50), repeats), "ms")
    results["update_speedup"] = results["reference_update_ms"] / results["update_ms"]
    model.policy.fast_backward = False
    report("autograd_update_ms", update_ms(model, repeats), "ms  (fast_backward=False)")
    report("update_products_floor_ms", products_floor_ms(repeats), "ms  (the products of one update alone)")
    lstm_model = filled_remaster(policy_kwargs=dict(rnn_type="lstm"))
    report("update_lstm_ms", update_ms(lstm_model, repeats), "ms  (LSTM core)")
    lstm_model.fused_update = False
    report("update_lstm_unfused_ms", update_ms(lstm_model, repeats), "ms  (LSTM core, fused_update=False)")
    lstm_model.policy.set_cpu_kernels(False)
    report("update_lstm_pytorch_ms", update_ms(lstm_model, repeats), "ms  (LSTM core, cpu_kernels=False)")

    # Acting
    report("act_us", act_us(1, 20 * repeats, cpu_kernels=True), "us per env step (1 env)")
    report("act_pytorch_us", act_us(1, 20 * repeats, cpu_kernels=False), "us per env step (1 env, cpu_kernels=False)")
    report("act_us_8_envs", act_us(8, 5 * repeats, cpu_kernels=True), "us per env step (8 envs)")
    report("act_lstm_us", act_us(1, 20 * repeats, cpu_kernels=True, rnn_type="lstm"), "us per env step (LSTM core)")
    report(
        "act_lstm_pytorch_us",
        act_us(1, 20 * repeats, cpu_kernels=False, rnn_type="lstm"),
        "us per env step (LSTM core, cpu_kernels=False)",
    )

    # Collection without updates: what ReMASTER's step costs beside SB3 SAC's (MlpPolicy) in the
    # same loop; the rest of a step beyond acting and the env is storing and SB3's own loop
    no_updates: dict[str, Any] = dict(learning_starts=10**9, seed=0)
    collect = collection_us(ReMASTER("MtsrnnPolicy", ENV_ID, **no_updates), steps)
    report("collect_us", collect, "us per env step (no updates)")
    sac_collect = collection_us(SAC("MlpPolicy", ENV_ID, **no_updates), steps)
    report("sac_collect_us", sac_collect, "us per env step (SAC, no updates)")
    report("env_step_us", env_step_us(1, 20 * repeats), "us per env step (the VecEnv alone)")
    results["collect_other_us"] = results["collect_us"] - results["act_us"] - results["env_step_us"]
    print(f"{'collect_other_us':32s} {results['collect_other_us']:10.2f} us (storing, SB3's loop and callbacks)")

    # Scaling of the update
    results["update_ms_by_sequence_length"] = {}
    for seq_len in (10, 25, 50):
        ms = update_ms(filled_remaster(sequence_length=seq_len), repeats)
        results["update_ms_by_sequence_length"][seq_len] = ms
        print(f"update_ms sequence_length={seq_len:<3d}      {ms:10.2f} ms", flush=True)
    results["update_ms_by_level_sizes"] = {}
    for sizes in ((50, 25), (100, 50), (200, 100)):
        ms = update_ms(filled_remaster(policy_kwargs=dict(level_sizes=sizes)), repeats)
        results["update_ms_by_level_sizes"][str(sizes)] = ms
        print(f"update_ms level_sizes={str(sizes):11s} {ms:10.2f} ms", flush=True)

    print(
        f"\nReMASTER/SAC throughput {results['remaster_over_sac']:.1f}x ({results['remaster_unfused_over_sac']:.1f}x "
        f"with fused_update=False, {results['remaster_pytorch_over_sac']:.1f}x with cpu_kernels=False), "
        f"update {results['update_speedup']:.1f}x faster than the plain reference; "
        f"{results['machine']}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
