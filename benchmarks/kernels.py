"""
The compiled kernels (``sb3_remaster.common.kernels``) against the torch path they replace, at the
paper's sizes, one thread, in the same run:

- replay forward: 3 passes x 16 windows = 48 columns, 26 steps, levels (100, 50), 12 inputs, noise
  on; torch ``MTSRNN.forward`` under no_grad against ``mtsrnn_forward_kernel`` (also writing the
  training block's store: ``MTSRNNReplay``, as the fused update would);
- backward: 16 windows x 25 steps, K = 2 losses; ``MTSRNN.sequence_gradients`` against
  ``mtsrnn_backward_kernel`` (from the forward's store, and with the store built by
  ``mtsrnn_window_store``);
- the recurrence of one update (forward + backward);
- acting: one step for 1 and 8 envs, noise on; ``MTSRNN.forward`` with seq_len 1 under
  inference_mode against ``MTSRNNStepper`` (its own noise, the action head included);
- the LSTM (75 units): ``nn.LSTM`` forward under no_grad and forward + autograd for K = 2 losses
  against the kernels;
- first-call compile times, in fresh processes: with an empty disk cache, then with it filled.

Times are medians over many repetitions after a warm-up (acting: means, as the stepper draws its
noise for 256 steps at once), torch and kernel called alternately; the table gives the thread's
CPU time (the wall time, also in the JSON, includes the time other processes hold the cores on a
shared machine). Compare the ratios within one run.

    python benchmarks/kernels.py [--reps 200] [--dtype float32] [--json PATH] [--no-compile-times]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
import torch as th

from sb3_remaster.common import kernels as K

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "tests"))
import kernel_drivers as D  # noqa: E402  (the Python drivers of the kernels, kept beside the tests)

from sb3_remaster.common.recurrent_cores import MTSRNN, LSTMCore

INPUT_DIM, LEVELS, TAUS, NOISE_STD = 12, (100, 50), (2.0, 8.0), 0.2
N_SEQ, SEQ_LEN, N_LOSSES, ACTION_DIM, LSTM_UNITS = 16, 25, 2, 2, 75


def paired_times(
    torch_fn, kernel_fn, reps: int, warmup: int = 10, reduce=np.median
) -> tuple[float, float, float, float]:
    """
    Median times (s) of two functions, called alternately so that both see the same load: the
    thread's CPU time of each (torch, kernel), then their wall times. On a shared machine the wall
    time of anything longer than a scheduler time slice includes waiting for the other processes,
    so the CPU time is the measure to compare (both run on this thread: one torch thread, and
    numba and its BLAS call run in the caller).
    """
    for _ in range(warmup):
        torch_fn()
        kernel_fn()
    cpu = np.empty((reps, 2))
    wall = np.empty((reps, 2))
    for i in range(reps):
        for j, fn in enumerate((torch_fn, kernel_fn)):
            start_cpu, start = time.thread_time(), time.perf_counter()
            fn()
            wall[i, j] = time.perf_counter() - start
            cpu[i, j] = time.thread_time() - start_cpu
    (cpu_torch, cpu_kernel), (wall_torch, wall_kernel) = reduce(cpu, axis=0), reduce(wall, axis=0)
    return float(cpu_torch), float(cpu_kernel), float(wall_torch), float(wall_kernel)


def compile_probe() -> None:
    """Child process: time the first call of every kernel (float32, paper sizes), print JSON."""
    times, cpu_times = {}, {}
    rng = np.random.default_rng(0)
    dtype = np.float32
    layout = K.MTSRNNLayout(INPUT_DIM, LEVELS, TAUS)
    theta = (rng.standard_normal(layout.n_params) * 0.1).astype(dtype)
    replay = D.MTSRNNReplay(layout, SEQ_LEN, N_SEQ, dtype=dtype)
    replay.noise[...] = rng.standard_normal(replay.noise.shape)
    replay.noise_scales[:] = NOISE_STD
    x = replay.x

    start, start_cpu = time.perf_counter(), time.thread_time()
    replay.forward(theta)
    times["mtsrnn_forward_kernel"] = time.perf_counter() - start
    cpu_times["mtsrnn_forward_kernel"] = time.thread_time() - start_cpu
    start, start_cpu = time.perf_counter(), time.thread_time()
    replay.backward(theta)
    times["mtsrnn_backward_kernel"] = time.perf_counter() - start
    cpu_times["mtsrnn_backward_kernel"] = time.thread_time() - start_cpu
    start, start_cpu = time.perf_counter(), time.thread_time()
    K.mtsrnn_window_store(
        np.ascontiguousarray(x[:SEQ_LEN, :N_SEQ]),
        replay.c0[: N_SEQ * layout.state_size],
        replay.out_c[: SEQ_LEN * N_SEQ * layout.state_size],
        layout.dims,
        replay.store,
    )
    times["mtsrnn_window_store"] = time.perf_counter() - start
    cpu_times["mtsrnn_window_store"] = time.thread_time() - start_cpu
    stepper = D.MTSRNNStepper(layout, 1, ACTION_DIM, dtype)
    start, start_cpu = time.perf_counter(), time.thread_time()
    stepper(x[0, :1])
    times["mtsrnn_step_kernel"] = time.perf_counter() - start
    cpu_times["mtsrnn_step_kernel"] = time.thread_time() - start_cpu
    H = LSTM_UNITS
    w_ih = (rng.standard_normal((4 * H, INPUT_DIM)) * 0.1).astype(dtype)
    w_hh = (rng.standard_normal((4 * H, H)) * 0.1).astype(dtype)
    h0 = np.zeros((N_SEQ, H), dtype)
    start, start_cpu = time.perf_counter(), time.thread_time()
    out = D.lstm_forward(x[:SEQ_LEN, :N_SEQ], h0, h0, w_ih, w_hh, np.zeros(4 * H, dtype))
    times["lstm_forward_kernel"] = time.perf_counter() - start
    cpu_times["lstm_forward_kernel"] = time.thread_time() - start_cpu
    start, start_cpu = time.perf_counter(), time.thread_time()
    D.lstm_backward(
        x[:SEQ_LEN, :N_SEQ],
        h0,
        h0,
        *out,
        rng.standard_normal((N_LOSSES, SEQ_LEN, N_SEQ, H)).astype(dtype),
        w_hh,
    )
    times["lstm_backward_kernel"] = time.perf_counter() - start
    cpu_times["lstm_backward_kernel"] = time.thread_time() - start_cpu
    print(json.dumps({"wall": times, "cpu": cpu_times}))


def compile_times() -> dict:
    """First-call times in two fresh processes sharing an empty cache directory: cold, then cached."""
    result = {}
    with tempfile.TemporaryDirectory() as cache_dir:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
        for label in ("cold", "cached"):
            out = subprocess.run(
                [sys.executable, __file__, "--compile-probe"],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            result[label] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=200, help="timed repetitions per measurement")
    parser.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    parser.add_argument("--json", default=None, help="also write the results to this file")
    parser.add_argument("--no-compile-times", action="store_true", help="skip the fresh-process compile timing")
    parser.add_argument("--compile-probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.compile_probe:
        compile_probe()
        return

    th.set_num_threads(1)
    th.manual_seed(0)
    load_before = os.getloadavg()[0]
    dtype = np.dtype(args.dtype)
    th_dtype = th.float32 if dtype == np.float32 else th.float64
    reps = args.reps
    rows = []  # (what, torch CPU s, kernel CPU s, torch wall s, kernel wall s, note)

    # ---- MTSRNN, replay forward: 3 passes x 16 windows, 26 steps ----
    core = MTSRNN(INPUT_DIM, LEVELS, TAUS, noise_std=NOISE_STD).to(th_dtype)
    layout = K.MTSRNNLayout.from_core(core)
    theta = layout.pack_core(core, dtype)
    T, B = SEQ_LEN + 1, 3 * N_SEQ
    x_t = th.randn(T, B, INPUT_DIM, dtype=th_dtype)
    state_t = tuple(th.randn(B, n, dtype=th_dtype) * 0.3 for n in core.state_sizes)
    noise_t = []
    for n in core.draw_noise(T, B):
        assert n is not None  # every level of a noisy core has noise
        noise_t.append(n.to(th_dtype))

    def torch_forward():
        with th.no_grad():
            return core(x_t, state_t, noise=noise_t)

    replay = D.MTSRNNReplay(layout, SEQ_LEN, N_SEQ, n_blocks=3, n_losses=N_LOSSES, dtype=dtype)
    replay.x[...] = x_t.numpy()
    layout.join(state_t[0::2], out=replay.c0)
    layout.join(state_t[1::2], out=replay.u0)
    layout.join(noise_t, out=replay.noise)
    replay.noise_scales[:] = np.array(core.noise_std) * core.noise_multiplier
    x, c0, u0, noise, scales = replay.x, replay.c0, replay.u0, replay.noise, replay.noise_scales
    out_c, out_u = np.empty_like(replay.out_c), np.empty_like(replay.out_u)
    no_store = np.empty(0, dtype)
    dims, leaks = layout.dims, layout.leaks

    def kernel_forward():
        K.mtsrnn_forward_kernel(x, c0, u0, theta, dims, leaks, noise, scales, out_c, out_u, no_store, 0, 0, 0)

    def kernel_forward_store():
        replay.forward(theta)

    kernel_forward_store()
    forward_error = max(
        float(np.abs(mine - ref.numpy()).max()) for mine, ref in zip(replay.outputs, torch_forward()[0])
    )
    rows.append(("MTSRNN replay forward (26 x 48)", *paired_times(torch_forward, kernel_forward, reps), ""))
    rows.append(
        (
            "  + the training block's store (MTSRNNReplay)",
            *paired_times(torch_forward, kernel_forward_store, reps),
            "",
        )
    )

    # ---- backward: the training block (columns 32:48, 25 steps), K = 2 ----
    train = slice(2 * N_SEQ, 3 * N_SEQ)
    train_x_t = x_t[:SEQ_LEN, train].contiguous()
    train_state_t = tuple(s[train] for s in state_t)
    level_outputs_t = [o[:SEQ_LEN, train] for o in torch_forward()[0]]
    grads_t = [th.randn(N_LOSSES, SEQ_LEN, N_SEQ, n, dtype=th_dtype) for n in LEVELS]

    def torch_backward():
        return core.sequence_gradients(train_x_t, train_state_t, level_outputs_t, grads_t)

    for k in range(N_LOSSES):
        layout.join([g[k] for g in grads_t], out=replay.output_grads[k])
    train_x = np.ascontiguousarray(x[:SEQ_LEN, train])
    train_c0 = layout.join([s.numpy() for s in train_state_t[0::2]])
    train_outputs = layout.join([o.numpy() for o in level_outputs_t])
    own_store = np.empty_like(replay.store)
    grads = np.empty_like(replay.grads)

    def kernel_backward():
        replay.backward(theta)

    def kernel_backward_own_store():
        K.mtsrnn_window_store(train_x, train_c0, train_outputs, dims, own_store)
        K.mtsrnn_backward_kernel(own_store, replay.output_grads, theta, dims, leaks, grads, SEQ_LEN, N_SEQ)

    kernel_backward()
    kernel_backward_own_store()
    reference = torch_backward()
    reference = (
        reference if isinstance(reference, dict) else dict(zip([n for n, _ in core.named_parameters()], reference))
    )
    backward_error = max(
        float(np.abs(mine[name] - g.numpy()).max() / max(float(g.abs().max()), 1e-30))
        for mine in (layout.unpack(replay.grads), layout.unpack(grads))
        for name, g in reference.items()
    )
    rows.append(
        (
            "MTSRNN backward (25 x 16, K=2), from the store",
            *paired_times(torch_backward, kernel_backward, reps),
            "",
        )
    )
    rows.append(
        (
            "  store built by mtsrnn_window_store",
            *paired_times(torch_backward, kernel_backward_own_store, reps),
            "",
        )
    )

    def torch_update():
        torch_forward()
        torch_backward()

    def kernel_update():
        replay.forward(theta)
        replay.backward(theta)

    rows.append(("MTSRNN recurrence of one update (fwd + bwd)", *paired_times(torch_update, kernel_update, reps), ""))

    # ---- acting: one step, 1 and 8 envs ----
    def acting_row(n_envs: int):
        obs_t = th.randn(1, n_envs, INPUT_DIM, dtype=th_dtype)
        act_state = tuple(s.to(th_dtype) for s in core.initial_state(n_envs))

        def torch_step():
            with th.inference_mode():
                return core(obs_t, act_state)

        stepper = D.MTSRNNStepper(layout, n_envs, ACTION_DIM, dtype)
        stepper.load(core)
        stepper.noise_scales[:] = scales
        obs = obs_t[0].numpy()
        starts = np.zeros(n_envs, dtype=bool)

        def kernel_step():
            stepper(obs, starts)

        label = f"acting step, {n_envs} env(s), mean (kernel: + action head)"
        # the mean: the stepper draws its noise 256 steps at a time
        return (label, *paired_times(torch_step, kernel_step, reps * 20, reduce=np.mean), "")

    rows.extend(acting_row(n_envs) for n_envs in (1, 8))

    # ---- LSTM ----
    lstm = LSTMCore(INPUT_DIM, LSTM_UNITS).to(th_dtype)
    H = LSTM_UNITS
    w_ih = lstm.lstm.weight_ih_l0.detach().numpy()  # type: ignore[operator]
    w_hh = lstm.lstm.weight_hh_l0.detach().numpy()  # type: ignore[operator]
    # nn.LSTM's weights are attributes that torch's stubs type as Tensor | Module
    bias = (lstm.lstm.bias_ih_l0 + lstm.lstm.bias_hh_l0).detach().numpy()  # type: ignore[operator]
    lstm_state_t = (th.randn(B, H, dtype=th_dtype) * 0.3, th.randn(B, H, dtype=th_dtype) * 0.3)

    def torch_lstm_forward():
        with th.no_grad():
            return lstm(x_t, lstm_state_t)

    h0, c0_lstm = (s.numpy() for s in lstm_state_t)
    lstm_out = (np.empty((T, B, H), dtype), np.empty((T, B, H), dtype), np.empty((4, T, B, H), dtype))

    def kernel_lstm_forward():
        K.lstm_forward_kernel(x, h0, c0_lstm, w_ih, w_hh, bias, *lstm_out)

    rows.append(("LSTM forward (26 x 48)", *paired_times(torch_lstm_forward, kernel_lstm_forward, reps), ""))

    train_lstm_state_t = tuple(s[2 * N_SEQ :] for s in lstm_state_t)
    lstm_grads_t = th.randn(N_LOSSES, SEQ_LEN, N_SEQ, H, dtype=th_dtype)
    lstm_params = [p for p in lstm.parameters() if p.requires_grad]

    def torch_lstm_train():
        (out,), _ = lstm(train_x_t, train_lstm_state_t)
        return [
            th.autograd.grad((out * lstm_grads_t[k]).sum(), lstm_params, retain_graph=k < N_LOSSES - 1)
            for k in range(N_LOSSES)
        ]

    t_h0, t_c0 = (np.ascontiguousarray(s.numpy()) for s in train_lstm_state_t)
    train_out = (
        np.empty((SEQ_LEN, N_SEQ, H), dtype),
        np.empty((SEQ_LEN, N_SEQ, H), dtype),
        np.empty((4, SEQ_LEN, N_SEQ, H), dtype),
    )
    lstm_grads = lstm_grads_t.numpy()
    g_ih = np.empty((N_LOSSES, 4 * H, INPUT_DIM), dtype)
    g_hh = np.empty((N_LOSSES, 4 * H, H), dtype)
    g_b = np.empty((N_LOSSES, 4 * H), dtype)

    def kernel_lstm_train():
        K.lstm_forward_kernel(train_x, t_h0, t_c0, w_ih, w_hh, bias, *train_out)
        K.lstm_backward_kernel(train_x, t_h0, t_c0, *train_out, lstm_grads, w_hh, g_ih, g_hh, g_b)

    kernel_lstm_train()
    ref_lstm = torch_lstm_train()
    lstm_error = max(
        float(np.abs(mine - ref_lstm[k][i].numpy()).max() / float(ref_lstm[k][i].abs().max()))
        for k in range(N_LOSSES)
        for i, mine in enumerate((g_ih[k], g_hh[k], g_b[k]))
    )
    rows.append(
        (
            "LSTM fwd + bwd (25 x 16, K=2; torch autograd)",
            *paired_times(torch_lstm_train, kernel_lstm_train, reps),
            "",
        )
    )

    compile = None if args.no_compile_times else compile_times()

    print(
        f"dtype {dtype.name}, one thread (torch {th.get_num_threads()}), median of {reps} reps "
        f"(acting: mean of {20 * reps}), thread CPU time; load average {load_before:.1f} before, "
        f"{os.getloadavg()[0]:.1f} after"
    )
    print(f"{'what':<52} {'torch us':>9} {'kernel us':>10} {'speed-up':>9}   {'wall: torch':>11} {'kernel':>8}")
    for what, t_torch, t_kernel, w_torch, w_kernel, _ in rows:
        print(
            f"{what:<52} {t_torch * 1e6:>9.1f} {t_kernel * 1e6:>10.1f} {t_torch / t_kernel:>8.1f}x   "
            f"{w_torch * 1e6:>11.1f} {w_kernel * 1e6:>8.1f}"
        )
    print(
        f"max |kernel - torch|: forward outputs {forward_error:.2e}; relative to the largest: MTSRNN gradients "
        f"{backward_error:.2e}, LSTM gradients {lstm_error:.2e}"
    )
    if compile is not None:
        title = "first call (compile), s, float32, fresh process"
        print(f"{title:<52} {'cold cpu':>9} {'wall':>7} {'cached cpu':>11} {'wall':>7}")
        cold, cached = compile["cold"], compile["cached"]
        for name in cold["cpu"]:
            print(
                f"  {name:<50} {cold['cpu'][name]:>9.2f} {cold['wall'][name]:>7.2f} "
                f"{cached['cpu'][name]:>11.3f} {cached['wall'][name]:>7.3f}"
            )
        print(
            f"  {'total':<50} {sum(cold['cpu'].values()):>9.2f} {sum(cold['wall'].values()):>7.2f} "
            f"{sum(cached['cpu'].values()):>11.3f} {sum(cached['wall'].values()):>7.3f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "dtype": dtype.name,
                    "reps": reps,
                    "load_average": [load_before, os.getloadavg()[0]],
                    "rows": [
                        {
                            "what": w.strip(),
                            "torch_cpu_s": a,
                            "kernel_cpu_s": b,
                            "torch_wall_s": c,
                            "kernel_wall_s": d,
                        }
                        for w, a, b, c, d, _ in rows
                    ],
                    "errors": {
                        "forward_abs": forward_error,
                        "mtsrnn_grad_rel": backward_error,
                        "lstm_grad_rel": lstm_error,
                    },
                    "compile_s": compile,
                },
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
