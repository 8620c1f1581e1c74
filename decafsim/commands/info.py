"""``decafsim info``: versions, Warp devices, the CUDA driver and the kernel cache folder.

This is the one command that reports a machine without an NVIDIA CUDA driver: every command
starts Warp without its CUDA-driver warning (:mod:`decafsim._warp_runtime`), and ``info`` says
instead that no driver was found and that decafsim runs on the CPU.
"""

import importlib.metadata as md

NAME = "info"
HELP = "print versions of decafsim and its dependencies, Warp devices, the CUDA driver and the kernel cache folder"

_PACKAGES = ["warp-lang", "numpy", "usd-core", "torch", "trimesh", "libigl", "pytetwild", "matplotlib"]

NO_CUDA_DRIVER = "no NVIDIA CUDA driver found: GPU execution is not available, decafsim runs on the CPU"
"""What ``decafsim info`` prints on a machine without an NVIDIA CUDA driver."""


def add_arguments(parser):
    parser.add_argument("--json", action="store_true", help="print a JSON object instead of text")


def collect() -> dict:
    """Versions (None when a package is missing), Warp devices, the CUDA driver and the kernel cache path.

    ``cuda`` is ``{"driver": "12.4" or None (no driver), "device_count": int}``.
    """
    import warp as wp

    import decafsim

    versions = {"decafsim": decafsim.__version__}
    for pkg in _PACKAGES:
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    wp.init()
    devices = [{"alias": d.alias, "name": d.name, "is_cuda": d.is_cuda} for d in wp.get_devices()]
    driver = wp.get_cuda_driver_version()
    cuda = {"driver": f"{driver[0]}.{driver[1]}" if driver else None, "device_count": wp.get_cuda_device_count()}
    return {"versions": versions, "devices": devices, "cuda": cuda, "kernel_cache": wp.config.kernel_cache_dir}


def cuda_line(cuda: dict) -> str:
    """One line on the CUDA driver and devices, for ``cuda`` as :func:`collect` returns it."""
    if cuda["driver"] is None:
        return NO_CUDA_DRIVER
    if cuda["device_count"] == 0:
        return f"driver {cuda['driver']} but no usable CUDA device: decafsim runs on the CPU"
    return f"driver {cuda['driver']}, {cuda['device_count']} device(s)"


def run(args) -> int:
    info = collect()
    if args.json:
        import json

        print(json.dumps(info, indent=2))
        return 0
    for name, version in info["versions"].items():
        print(f"{name:12s} {version or 'not installed'}")
    print("devices:     " + ", ".join(f"{d['alias']} ({d['name']})" for d in info["devices"]))
    print(f"cuda         {cuda_line(info['cuda'])}")
    print(f"kernel cache {info['kernel_cache']}")
    return 0
