"""
Where an update's time goes, at the paper's settings, one torch thread.

First the update's parts, each timed on its own through the public pieces an update is made of
(median of ``--updates`` calls) of the unfused update: replay sampling, the neuronal noise, the
no-grad replay passes, the targets, the heads and losses with the core's backward (and the core's backward alone), and
the two optimiser steps, beside a whole ``train()`` update; for the compiled CPU kernels and for
``cpu_kernels=False`` (PyTorch throughout) in the same run; and the fused update (one compiled call
per update, ``common.fused_update``: the default on the CPU) as a whole, its compiled call alone
(after sampling), the same with the noise given, and its generator alone drawing the update's noise.

Then the torch profiler over updates of the PyTorch path: the operators by self CPU time and their
calls per update (counting the calls an operator makes inside another, such as the ``mm`` inside
``matmul``; the counts do not depend on the machine's load, the times do), then per kind of
operator its calls from Python (not nested) and self time, beside the unprofiled wall time of an
update (the gap is Python and what torch does between operators, less the profiler's own overhead).

    python benchmarks/profile_update.py [--updates 30] [--rows 25]
"""

import argparse
import time

import numpy as np
import torch as th
from throughput import filled_remaster, timed
from torch.profiler import ProfilerActivity, profile

from sb3_remaster.common.backends import WindowPass
from sb3_remaster.common.fused_update import fill_standard_normal

#: Operator kinds for the summary; anything not listed counts as "other".
KINDS = {
    "matrix products": {"aten::addmm", "aten::addmm_", "aten::mm", "aten::bmm", "aten::matmul", "aten::linear"},
    "element-wise arithmetic": {
        "aten::mul", "aten::mul_", "aten::add", "aten::add_", "aten::sub", "aten::rsub", "aten::div", "aten::pow",
        "aten::tanh", "aten::lerp", "aten::exp", "aten::clamp", "aten::sqrt_", "aten::addcdiv_", "aten::addcmul_",
        "aten::sum", "aten::mean", "aten::ge", "aten::isfinite", "aten::bitwise_and", "aten::where",
        "aten::_foreach_mul_", "aten::_foreach_addcmul_", "aten::_foreach_add", "aten::_foreach_sqrt_",
        "aten::_foreach_addcdiv_", "aten::tanh_backward", "aten::mse_loss",
    },
    "random numbers": {"aten::normal_", "aten::randn"},
    "copies, indexing and shapes": {
        "aten::copy_", "aten::cat", "aten::stack", "aten::select", "aten::slice", "aten::_to_copy", "aten::to",
        "aten::expand", "aten::as_strided", "aten::view", "aten::reshape", "aten::transpose", "aten::t",
        "aten::clone", "aten::empty", "aten::empty_strided", "aten::empty_like", "aten::zeros", "aten::zeros_like",
        "aten::fill_", "aten::zero_", "aten::repeat", "aten::unsqueeze", "aten::squeeze", "aten::contiguous",
        "aten::resolve_conj", "aten::resolve_neg", "aten::detach", "aten::detach_", "aten::alias", "aten::lift_fresh",
        "aten::_unsafe_view", "aten::unbind", "aten::split", "aten::narrow", "aten::expand_as", "aten::from_numpy",
    },
}


def update_parts_ms(model, repeats: int) -> dict[str, float]:
    """Milliseconds of each part of one update (the steps of ``ReMASTER.gradient_step``)."""
    policy, batch_size = model.policy, model.batch_size
    data = model.replay_buffer.sample(batch_size)
    seq_len, n_seq = data.mask.shape
    noise = policy.core.draw_noise(seq_len + 1, 3 * n_seq)

    def replay():
        return policy.replay(data.observations, data.next_observations, data.initial_states, noise, True)

    passes = replay()
    targets = model.targets_from_replay(data, passes)

    def gradients():  # as gradient_step: the losses' gradients in closed form, then the heads and the core by hand
        values, means = passes.training_values, passes.training_means
        value_errors = (targets.values - values) * data.mask
        mean_errors = (targets.means - means) * data.mask.unsqueeze(-1)
        critic_loss, actor_loss = (value_errors**2).mean(), (mean_errors**2).mean()
        value_grad, mean_grad = value_errors * (-2.0 / values.numel()), mean_errors * (-2.0 / means.numel())
        obs, state, outputs = data.observations, data.initial_states, passes.training_outputs
        grads = policy.gradients_from_heads(
            obs, state, outputs, means, [value_grad, None], [None, mean_grad], saved=passes.training_saved
        )
        return (critic_loss, actor_loss), grads

    _, (critic_grads, actor_grads) = gradients()
    params = policy.trainable_parameters()
    x = policy.flatten_observations(data.observations)
    outputs = passes.training_outputs
    output_grads = [th.randn(2, *o.shape) for o in outputs]

    def optimizer_steps():
        for optimizer, grads in ((policy.critic_optimizer, critic_grads), (policy.actor_optimizer, actor_grads)):
            for param, grad in zip(params, grads):
                param.grad = grad
            optimizer.step()
        policy.zero_grad(set_to_none=True)

    snapshot = [p.detach().clone() for p in params]
    parts = {
        "replay sampling (16 windows)": lambda: model.replay_buffer.sample(batch_size),
        "neuronal noise (3 passes)": lambda: policy.core.draw_noise(seq_len + 1, 3 * n_seq),
        "replay passes (no grad, 3 blocks)": replay,
        "targets": lambda: model.targets_from_replay(data, passes),
        "heads, losses and backward": gradients,
        "  of which the core's backward": lambda: policy.backend.sequence_gradients(
            x, data.initial_states, WindowPass(outputs, (), passes.training_saved), output_grads
        ),
        "both optimiser steps": optimizer_steps,
        "whole update (train, 1 step)": lambda: model.train(gradient_steps=1, batch_size=batch_size),
    }
    model.fused_update = False  # the parts above are the unfused update's
    result = {name: 1e3 * timed(fn, repeats) for name, fn in parts.items()}
    model.fused_update = None
    fused = model.policy.fused_update()
    if fused is not None:  # one compiled call (the default on the CPU kernels), and inside it
        n_noise = (seq_len + 1) * 3 * n_seq * sum(policy.core.level_sizes)
        given = np.random.default_rng(0).standard_normal(n_noise).astype(policy.backend.theta.dtype)
        draws = np.empty(n_noise, policy.backend.theta.dtype)
        fused_parts = {
            "whole update, fused": parts["whole update (train, 1 step)"],
            "  fused: the compiled call (no sampling)": lambda: model._fused_gradient_step(fused, data),
            "  fused: the same, noise given": lambda: model._fused_gradient_step(fused, data, noise=given),
            "  fused: its generator alone": lambda: fill_standard_normal(draws, 1),
        }
        result.update({name: 1e3 * timed(fn, repeats) for name, fn in fused_parts.items()})
    with th.no_grad():  # leave the weights as they were
        for param, value in zip(params, snapshot):
            param.copy_(value)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=30, help="updates profiled")
    parser.add_argument("--rows", type=int, default=25, help="operators listed")
    args = parser.parse_args()
    th.set_num_threads(1)
    model = filled_remaster()
    with_kernels = update_parts_ms(model, args.updates)
    model.policy.set_cpu_kernels(False)
    with_pytorch = update_parts_ms(model, args.updates)
    print(f"{'part of an update (ms, median)':40s} {'kernels':>10s} {'PyTorch':>10s}")
    for name in with_kernels:
        pytorch_ms = f"{with_pytorch[name]:10.3f}" if name in with_pytorch else f"{'-':>10s}"
        print(f"{name:40s} {with_kernels[name]:10.3f} {pytorch_ms}")
    fused_over_pytorch = with_pytorch["whole update (train, 1 step)"] / with_kernels["whole update, fused"]
    print(f"{'fused over PyTorch (whole update)':40s} {fused_over_pytorch:10.2f}x")
    listed = [name for name in with_kernels if not name.startswith(" ") and not name.startswith("whole")]
    print(f"{'sum of the parts':40s} {np.sum([with_kernels[n] for n in listed]):10.3f}"
          f" {np.sum([with_pytorch[n] for n in listed]):10.3f}\n")

    def update() -> None:  # of the PyTorch path (the fused update has no operators to list)
        model.train(gradient_steps=1, batch_size=model.batch_size)

    for _ in range(20):  # warm-up
        update()
    start = time.perf_counter()
    for _ in range(args.updates):
        update()
    wall_ms = 1e3 * (time.perf_counter() - start) / args.updates
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.updates):
            update()
    # Operators only (the profiler also lists Python-level scopes such as Optimizer.step)
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    events.sort(key=lambda e: -e.self_cpu_time_total)
    print(f"{'operator':40s} {'calls/update':>12s} {'self ms/update':>15s}")
    for event in events[: args.rows]:
        print(
            f"{event.key:40s} {event.count / args.updates:12.1f}"
            f" {event.self_cpu_time_total / 1e3 / args.updates:15.3f}"
        )

    def kind_of(name: str) -> str:
        return next((kind for kind, ops in KINDS.items() if name in ops), "other")

    by_kind = dict.fromkeys([*KINDS, "other"], 0.0)
    for event in events:
        by_kind[kind_of(event.key)] += event.self_cpu_time_total / 1e3 / args.updates
    calls = dict.fromkeys(by_kind, 0.0)
    for event in prof.events():  # the operators called from Python: no operator above them
        parent = event.cpu_parent
        while parent is not None and not parent.name.startswith("aten::"):
            parent = parent.cpu_parent
        if event.name.startswith("aten::") and parent is None:
            calls[kind_of(event.name)] += 1 / args.updates
    print(f"\n{'kind of operator':40s} {'calls/update':>12s} {'self ms/update':>15s}")
    for kind, ms in by_kind.items():
        print(f"{kind:40s} {calls[kind]:12.1f} {ms:15.3f}")
    print(f"{'all operators':40s} {sum(calls.values()):12.1f} {sum(by_kind.values()):15.3f}")
    print(f"{'wall time of an update, not profiled':40s} {'':12s} {wall_ms:15.3f}")


if __name__ == "__main__":
    main()
