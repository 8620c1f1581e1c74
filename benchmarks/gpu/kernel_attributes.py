"""The CUDA driver's view of the vertex-gathered kernel on this GPU: registers, local memory and the
largest block it launches, for several register caps (``cuFuncGetAttribute``).

    python benchmarks/gpu/kernel_attributes.py --caps 0 200 104 96 64 --json out.json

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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--caps", type=int, nargs="+", default=[0, 200, 104, 96, 64], help="0: no cap")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    wp.init()
    from decafsim.kernels import xpbd_gather as kg

    dev = wp.get_device("cuda:0")
    rows = []
    for cap in a.caps:
        row = {"cap": cap or None, **attributes(kg.gather_kernel(cap or None), dev)}
        print(row, flush=True)
        rows.append(row)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device_name": dev.name, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
