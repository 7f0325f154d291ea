"""
Where an update's time goes: the torch profiler over ReMASTER updates at the paper's settings, one
torch thread. Prints the operators by self CPU time and their calls per update (counting the calls
an operator makes inside another, such as the ``mm`` inside ``matmul``; the counts do not depend on
the machine's load, the times do), then per kind of operator its calls from Python (not nested)
and self time, beside the unprofiled wall time of an update (the gap is Python and what torch does
between operators, less the profiler's own overhead inside them).

    python benchmarks/profile_update.py [--updates 30] [--rows 25]
"""

import argparse
import time

import torch as th
from throughput import filled_remaster
from torch.profiler import ProfilerActivity, profile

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=30, help="updates profiled")
    parser.add_argument("--rows", type=int, default=25, help="operators listed")
    args = parser.parse_args()
    th.set_num_threads(1)
    model = filled_remaster()

    def update() -> None:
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
