"""decafsim: simulation and capture of non-rigid hand-face interaction on NVIDIA Warp.

``kernels/``, ``usd/`` and ``learning/`` live at the repository top level but are
installed as ``decafsim.kernels``, ``decafsim.usd`` and ``decafsim.learning`` so that
no generic top-level import name is claimed in site-packages.
"""

from setuptools import find_packages, setup

VERSION = "0.1.0"

EXTRAS = {
    # omniverse-asset-validator: NVIDIA's validator for `decafsim usd-check` (Apache-2.0, pure Python, no
    # dependencies); 1.18.0 declares Requires-Python <3.13, so newer Pythons get usd-check without it
    "usd": ["usd-core>=26.5,<27", 'omniverse-asset-validator==1.18.0; python_version < "3.13"'],
    "mesh": ["trimesh>=4", "libigl>=2.6,<2.7", "scipy", "fast-simplification>=0.1", "rtree"],
    "tetra": ["pytetwild>=0.4,<0.5", "pyvista>=0.44"],  # pytetwild imports pyvista without declaring it
    "viz": ["matplotlib>=3.8", "pillow"],
    "learning": ["torch==2.13.0"],  # the CPU build on this machine; any other pin pulls a CUDA build
    "data": ["pyyaml>=6", "ray==2.60.0", "isal>=1.7"],  # isal: ISA-L deflate for the dataset writer
    "decaf": ["av>=12"],  # PyAV: decodes the Decaf release's videos (decafsim.io.decaf)
    "dev": ["pytest>=8"],
    "view": ["viser==1.1.1", "playwright==1.65.2", "matplotlib>=3.8", "pillow"],  # decafsim view (+ Debian's chromium)
}
EXTRAS["all"] = sorted({req for reqs in EXTRAS.values() for req in reqs})
# peers for side-by-side benchmarks (not part of "all")
EXTRAS["bench"] = ["newton==1.8.0"]

setup(
    name="decafsim",
    version=VERSION,
    description="Warp simulation and capture of non-rigid hand-face interaction (after Decaf, SIGGRAPH Asia 2023)",
    python_requires=">=3.10",
    packages=[
        "decafsim",
        *(f"decafsim.{name}" for name in find_packages("decafsim")),
        "decafsim.kernels",
        "decafsim.usd",
        "decafsim.learning",
    ],
    package_dir={
        "decafsim": "decafsim",
        "decafsim.kernels": "kernels",
        "decafsim.usd": "usd",
        "decafsim.learning": "learning",
    },
    package_data={"decafsim": ["assets/data/*.npz"]},
    install_requires=["warp-lang>=1.19,<1.20", "numpy>=1.24", "tqdm>=4.60"],
    extras_require=EXTRAS,
    entry_points={"console_scripts": ["decafsim=decafsim.cli:main"]},
)
