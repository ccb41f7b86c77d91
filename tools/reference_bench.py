"""Times the authors' PyTorch SceneMotion on the CPU, to compare with `scenemotion bench model`
in the same hour on the same machine.

The model is built from their `ac_scene_motion.yaml` (the paper's 18,989,457 parameters) with
MODEL.md's feature widths, and fed random inputs of the paper's token counts (its cost does
not depend on the masks). The training step's loss is a stand-in of the same shape of work
(every output in it), followed by backward, gradient clipping and AdamW.

    python tools/reference_bench.py --future-motion PATH --hptr PATH [--threads 2] [--isa avx2] [--profile]

`--isa avx2` keeps ATen, MKL and oneDNN to their AVX2 kernels on a processor with AVX-512, to
compare with a `scenemotion` built without its `avx512` feature: the code path of an AVX2
machine, though not its speed. (MKL may take its AVX2 kernels on AMD processors in any case.)

Needs what tests/fixtures/reference/make_fixture.py needs.
"""

import argparse
import os
import sys
import time


def model():
    from omegaconf import OmegaConf

    from future_motion.models.ac_scene_motion import SceneMotion

    cfg = OmegaConf.to_container(OmegaConf.load(f"{ARGS.future_motion}/future_motion/configs/model/ac_scene_motion.yaml").model)
    cfg.pop("_target_")
    cfg.update(agent_attr_dim=26, map_attr_dim=38, tl_attr_dim=23, n_pl_node=20, use_current_tl=False, pl_aggr=False, n_step_hist=11)
    return SceneMotion(**OmegaConf.create(cfg))


def inputs(scenes, agents):
    g = torch.Generator().manual_seed(0)

    def r(*shape):
        return torch.randn(*shape, generator=g)

    def v(*shape):
        return torch.rand(*shape, generator=g) < 0.9

    s, a = scenes, agents
    return dict(
        target_valid=v(s, a, 11),
        target_type=torch.eye(3)[torch.zeros(s, a, dtype=torch.long)],
        target_attr=r(s, a, 11, 26),
        other_valid=v(s, a, 48, 11),
        other_attr=r(s, a, 48, 11, 26),
        tl_valid=v(s, a, 11, 24),
        tl_attr=r(s, a, 11, 24, 23),
        map_valid=v(s, a, 128, 20),
        map_attr=r(s, a, 128, 20, 38),
        ref_pos=r(s, a, 1, 2),
        ref_rot=r(s, a, 2, 2),
    )


def median(times):
    times = sorted(times)
    return times[len(times) // 2] * 1e3


def main():
    torch.set_num_threads(ARGS.threads)
    print(f"PyTorch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}, {ARGS.threads} threads")
    m = model()
    m.eval()
    for agents in ARGS.focal:
        x = inputs(1, agents)
        times = []
        with torch.no_grad():
            for _ in range(2 + ARGS.iterations):
                t = time.perf_counter()
                m(**x)
                times.append(time.perf_counter() - t)
        print(f"forward, 1 scene, {agents} focal agents: median {median(times[2:]):.0f} ms")
    m.train()
    optimizer = torch.optim.AdamW(m.parameters(), lr=2e-4, weight_decay=0.01)
    x = inputs(1, 8)

    def step():
        _, conf, pred = m(**x)
        loss = pred.square().mean() + conf.logsumexp(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 0.5)
        optimizer.step()

    times = []
    for _ in range(1 + ARGS.iterations):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    print(f"training step, 1 scene x 8 agents: median {median(times[1:]):.0f} ms")
    if ARGS.profile:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--future-motion", required=True, help="a checkout of KIT-MRT/future-motion")
    parser.add_argument("--hptr", required=True, help="a checkout of KIT-MRT/hptr")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--focal", type=int, nargs="*", default=[2, 8])
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--isa", choices=["native", "avx2"], default="native", help="the widest vector instructions PyTorch's kernels may take")
    parser.add_argument("--profile", action="store_true", help="also print PyTorch's profile of one training step")
    ARGS = parser.parse_args()
    if ARGS.isa == "avx2":
        os.environ.update(ATEN_CPU_CAPABILITY="avx2", MKL_ENABLE_INSTRUCTIONS="AVX2", ONEDNN_MAX_CPU_ISA="AVX2")
    # Only now: ATen, MKL and oneDNN read those variables when they load.
    import torch
    sys.path[:0] = [ARGS.future_motion, ARGS.hptr]
    main()
