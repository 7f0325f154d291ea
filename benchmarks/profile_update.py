"""
Where an update's time goes: the torch profiler over ReMASTER updates at the paper's settings, one
torch thread. Prints the operators by self CPU time and their counts per update (the counts do not
depend on the machine's load, the times do).

    python benchmarks/profile_update.py [--updates 30] [--rows 25]
"""

import argparse

import torch as th
from torch.profiler import ProfilerActivity, profile

from throughput import filled_remaster


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=30, help="updates profiled")
    parser.add_argument("--rows", type=int, default=25, help="operators listed")
    args = parser.parse_args()
    th.set_num_threads(1)
    model = filled_remaster()
    for _ in range(20):  # warm-up
        model.train(gradient_steps=1, batch_size=model.batch_size)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.updates):
            model.train(gradient_steps=1, batch_size=model.batch_size)
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[: args.rows]
    print(f"{'operator':40s} {'calls/update':>12s} {'self ms/update':>15s}")
    for event in events:
        print(f"{event.key:40s} {event.count / args.updates:12.1f} {event.self_cpu_time_total / 1e3 / args.updates:15.3f}")


if __name__ == "__main__":
    main()
