"""What one software grid barrier costs on this GPU, by grid size (the persistent kernels' floor).

A kernel of ``blocks`` x ``threads`` meets ``barriers`` times at
:func:`decafsim.kernels.grid_barrier.grid_barrier` with nothing in between (and, with
``--work``, after one dependent load + store per thread, as a Jacobi phase has); the time per
barrier is the kernel's GPU time over the barrier count. One head at 3,000 frames/s leaves
3.3 us per iteration for everything.

    python benchmarks/gpu/barrier_probe.py --json $OUT/barrier_probe.json
"""

import argparse
import json
import time

import numpy as np
import warp as wp

from decafsim.kernels.grid_barrier import grid_barrier, grid_barrier_acq_rel


def _probe_kernel(barrier, name):
    def barriers_only(blocks: int, barriers: int, work: int, data: wp.array[float], sync: wp.array[wp.int32]):
        tid = wp.tid()
        n = data.shape[0]
        arrivals = int(0)
        for k in range(barriers):
            if work != 0:
                j = (tid * 7 + k * 131) % n  # another block's element: through L2
                data[tid % n] = data[j] + 1.0
            arrivals += blocks
            barrier(sync, arrivals)

    return wp.kernel(barriers_only, name=f"barriers_only_{name}", module="unique", enable_backward=False)


KERNELS = {"fence": _probe_kernel(grid_barrier, "fence"), "acq_rel": _probe_kernel(grid_barrier_acq_rel, "acq_rel")}


def time_barrier(blocks, threads, barriers, work, device, variant="fence"):
    data = wp.zeros(blocks * threads, dtype=float, device=device)
    sync = wp.zeros(2, dtype=wp.int32, device=device)
    best = float("inf")
    for _ in range(5):
        sync.zero_()
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        wp.launch(KERNELS[variant], dim=blocks * threads, block_dim=threads, inputs=[blocks, barriers, work, data, sync],
                  device=device)
        wp.synchronize_device(device)
        best = min(best, time.perf_counter() - t0)
    if int(sync.numpy()[1]):
        return float("nan")
    return best / barriers * 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--barriers", type=int, default=20000)
    ap.add_argument("--blocks", default="1,16,59,78,132,156,264")
    ap.add_argument("--threads", default="256")
    ap.add_argument("--variants", default="fence,acq_rel", help="fence (the solver's) and/or acq_rel")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    wp.init()
    dev = wp.get_device(a.device)
    rows = []
    for threads in map(int, a.threads.split(",")):
        for blocks in map(int, a.blocks.split(",")):
            for work in (0, 1):
                for variant in a.variants.split(","):
                    us = time_barrier(blocks, threads, a.barriers, work, dev, variant)
                    rows.append({"blocks": blocks, "threads": threads, "work": work, "variant": variant,
                                 "us_per_barrier": us})
                    print(f"{blocks:5d} x {threads:4d} work={work} {variant:8s}: {us:7.3f} us per barrier", flush=True)
    out = {"device_name": dev.name, "sm_count": getattr(dev, "sm_count", None), "barriers": a.barriers, "rows": rows,
           "note": "launch wall time / barriers, best of 5 (the launch itself adds ~10 us over 20,000 barriers)"}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
