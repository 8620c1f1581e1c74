"""Registers per thread of decafsim's CUDA kernels and the resident blocks per SM they allow, without a GPU.

Compiles the named kernel modules to sm_90 cubins with Warp's NVRTC (no driver needed) and reads
each kernel's register count from the cubin's ``.nv.info`` section (attribute EIATTR_REGCOUNT).
Resident threads per SM are bounded by 65,536 registers (H100 / H200), 2,048 threads and 32
blocks; the block and persistent kernels' occupancy follows from these counts.

    python benchmarks/gpu/kernel_registers.py                      # the frame kernels, 256 threads
    python benchmarks/gpu/kernel_registers.py --block-dim 128 --modules decafsim.kernels.xpbd_solve
"""

import argparse
import glob
import importlib
import os
import struct
import tempfile

import warp as wp

EIATTR_REGCOUNT = 0x2F
REGISTERS_PER_SM, THREADS_PER_SM, BLOCKS_PER_SM, REGISTER_GRANULE = 65536, 2048, 32, 256


def _sections(data):
    shoff = struct.unpack_from("<Q", data, 0x28)[0]
    entsize, count, strndx = struct.unpack_from("<HHH", data, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * entsize) for i in range(count)]
    names = secs[strndx][4]
    name = lambda off: data[names + off:data.index(b"\0", names + off)].decode()  # noqa: E731
    return [(name(s[0]), s) for s in secs]


def _symbols(data, sections):
    """Symbol index -> name (the .nv.info attributes name kernels by symbol index)."""
    by_name = dict(sections)
    symtab, strtab = by_name[".symtab"], by_name[".strtab"]
    out = {}
    for i in range(symtab[5] // 24):
        st_name = struct.unpack_from("<I", data, symtab[4] + 24 * i)[0]
        out[i] = data[strtab[4] + st_name:data.index(b"\0", strtab[4] + st_name)].decode()
    return out


def register_counts(cubin_path):
    """{kernel name: registers per thread} of one cubin."""
    data = open(cubin_path, "rb").read()
    sections = _sections(data)
    symbols = _symbols(data, sections)
    counts = {}
    for name, s in sections:
        if name != ".nv.info":
            continue
        p, end = s[4], s[4] + s[5]
        while p < end:
            fmt, attr = data[p], data[p + 1]
            if fmt == 0x04:  # EIFMT_SVAL: u16 size, then the value
                size = struct.unpack_from("<H", data, p + 2)[0]
                if attr == EIATTR_REGCOUNT:
                    sym, regs = struct.unpack_from("<II", data, p + 4)
                    counts[symbols.get(sym, str(sym))] = regs
                p += 4 + size
            else:  # EIFMT_NVAL / BVAL / HVAL: 2 or 4 bytes
                p += 2 if fmt == 0x01 else 4
    return counts


def cubin_registers(module):
    """{kernel symbol: registers per thread} of a Warp module compiled for sm_90 with NVRTC (no driver needed)."""
    with tempfile.TemporaryDirectory() as out:
        wp.compile_aot_module(module, arch=90, module_dir=out, use_ptx=False)  # the wheel ships NVRTC
        counts = {}
        for f in glob.glob(os.path.join(out, "*.cubin")):
            counts.update(register_counts(f))
    return counts


def blocks_per_sm(regs, block_dim):
    """Resident blocks per SM: the registers sit in 4 sub-partitions of 16,384, each holding whole
    warps (see decafsim.solvers.xpbd.launch.register_cap; measured on an H100)."""
    per_warp = -(-regs * 32 // REGISTER_GRANULE) * REGISTER_GRANULE
    warps = -(-block_dim // 32)
    return min(4 * (REGISTERS_PER_SM // 4 // per_warp) // warps, THREADS_PER_SM // block_dim, BLOCKS_PER_SM)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modules", nargs="+", default=["decafsim.kernels.xpbd_block"],
                    help="Warp modules to compile (the persistent kernel's are built per layout: "
                         "tests/test_gather_cuda_build.py compiles them)")
    ap.add_argument("--block-dim", type=int, default=256)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    with tempfile.TemporaryDirectory() as out:
        for name in args.modules:
            importlib.import_module(name)
            wp.compile_aot_module(name, arch=90, module_dir=out, use_ptx=False)
        print(f"{'kernel':60s} regs  blocks/SM at {args.block_dim} threads")
        for f in sorted(glob.glob(os.path.join(out, "*.cubin"))):
            for kernel, regs in sorted(register_counts(f).items()):
                if kernel.endswith("_cuda_kernel_forward"):
                    print(f"{kernel[:-len('_cuda_kernel_forward')]:60s} {regs:4d}  {blocks_per_sm(regs, args.block_dim)}")


if __name__ == "__main__":
    main()
