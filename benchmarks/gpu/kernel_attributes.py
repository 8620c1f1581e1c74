"""The CUDA driver's view of one of the solver's frame kernels on this GPU: registers, local memory and the
largest block it launches, for several register caps (``cuFuncGetAttribute``).

    python benchmarks/gpu/kernel_attributes.py --kernel block --caps 0 200 104 96 64 --json out.json

``--kernel block``: the BLOCK schedule's kernel as the solver builds it on CUDA for the default head (its
positions in a shared tile of 5,120 vertices, fast math); ``persistent``: the PERSISTENT schedule's kernel for
the default head (the element layout's blocks of 192 threads, a tile of 544 incidences, the contact in shared
memory, tagged positions, fast math). (Until the schedules, this measured the vertex-gathered persistent kernel,
kernels/xpbd_gather.py, since removed.)

A cap the compiler ignores shows as registers above it; a block larger than
CU_FUNC_ATTRIBUTE_MAX_THREADS_PER_BLOCK fails to launch with CUDA error 701.
"""

import argparse
import ctypes
import json

import warp as wp

ATTRIBUTES = {"max_threads_per_block": 0, "shared_bytes": 1, "const_bytes": 2, "local_bytes": 3, "registers": 4}


def attributes(kernel, device):
    cuda = ctypes.CDLL("libcuda.so.1")
    module_exec = kernel.module.load(device)
    handle = module_exec.get_kernel_hooks(kernel).forward
    out = {}
    for name, code in ATTRIBUTES.items():
        value = ctypes.c_int()
        err = cuda.cuFuncGetAttribute(ctypes.byref(value), code, ctypes.c_void_p(handle))
        out[name] = value.value if err == 0 else f"error {err}"
    return out


def kernel_for(name, cap):
    """The solver's CUDA kernel ``name`` ("block" or "persistent") compiled with at most ``cap`` registers."""
    if name == "block":
        from decafsim.kernels import xpbd_block as kb

        return kb.block_kernel(kb.shared_capacity_for(4980), cap, fast_math=True)
    from decafsim.kernels import xpbd_gather_shared as kgs

    return kgs.shared_kernel(192, 544, cap, True, dataflow=128)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kernel", default="block", choices=("block", "persistent"))
    ap.add_argument("--caps", type=int, nargs="+", default=[0, 200, 104, 96, 64], help="0: no cap")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    wp.init()
    dev = wp.get_device("cuda:0")
    rows = []
    for cap in a.caps:
        row = {"kernel": a.kernel, "cap": cap or None, **attributes(kernel_for(a.kernel, cap or None), dev)}
        print(row, flush=True)
        rows.append(row)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device_name": dev.name, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
