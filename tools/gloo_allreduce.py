"""PyTorch's gloo all-reduce of a gradient-sized buffer between rank processes on this machine,
timed as `scenemotion bench allreduce` times ours: one warm-up, then the slowest rank's time of
each iteration, the median over them, each run with fresh processes.

    python tools/gloo_allreduce.py --ranks 2,4 --runs 3

Needs torch (any build; only its CPU tensors and the gloo backend are used).
"""

import argparse
import os
import socket
import statistics
import time

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rank_main(rank, world, port, elements, iterations, out):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    data = torch.full((elements,), float(rank), dtype=torch.float32)
    times = []
    for i in range(iterations + 1):
        dist.barrier()
        started = time.perf_counter()
        dist.all_reduce(data)
        if i > 0:
            times.append(time.perf_counter() - started)
    expected = sum(range(world)) * world**iterations
    assert data[0].item() == expected and data[-1].item() == expected, (data[0].item(), expected)
    out[rank] = times
    dist.destroy_process_group()


def run(world, elements, iterations):
    out = mp.Manager().dict()
    mp.spawn(rank_main, args=(world, free_port(), elements, iterations, out), nprocs=world, join=True)
    return [max(t) for t in zip(*out.values())]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ranks", default="2,4", help="rank counts, comma-separated")
    p.add_argument("--megabytes", type=float, default=75.96, help="buffer size (the default model's gradients)")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--runs", type=int, default=3)
    args = p.parse_args()
    elements = int(args.megabytes * 1e6 / 4)
    print(f"torch {torch.__version__}, gloo, buffer {elements * 4 / 1e6:.1f} MB, one process per rank")
    for world in [int(r) for r in args.ranks.split(",")]:
        factor = 2 * (world - 1) / world
        medians = []
        for r in range(1, args.runs + 1):
            slowest = sorted(run(world, elements, args.iterations))
            median = slowest[len(slowest) // 2]
            medians.append(median)
            print(
                f"gloo, {world} ranks, run {r}: median {median * 1e3:.1f} ms (best {slowest[0] * 1e3:.1f} ms), "
                f"bus bandwidth {factor * elements * 4 / median / 1e9:.2f} GB/s"
            )
        print(f"gloo, {world} ranks: medians over {len(medians)} runs {min(medians) * 1e3:.1f}-{max(medians) * 1e3:.1f} ms")


if __name__ == "__main__":
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    main()
