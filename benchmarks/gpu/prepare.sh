#!/bin/bash
# Here (repository root, .venv active): stage what a GPU session needs under .device/gpu
# (git-ignored): decafsim from a `git archive` of HEAD, the built assets, benchmark inputs and
# the device-side scripts. benchmarks/gpu/README.md gives the calls that use it.
set -euo pipefail
[ -f .device/warp.part.aa ] || bash ../shared/tools/device-warp-prepare.sh
[ -f .whl/newton-1.8.0-py3-none-any.whl ] || python -m pip download -q --no-deps -d .whl newton==1.8.0
# the dataset writer's deflater (the device has Python 3.12 and no package index)
ls .whl/isal-*-cp312-*.whl >/dev/null 2>&1 || python -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux2014_x86_64 -d .whl "isal>=1.7"
G=.device/gpu
rm -rf $G && mkdir -p $G/src $G/pkg $G/cache/assets
git archive HEAD decafsim kernels benchmarks tests | tar x -C $G/src
cp -r $G/src/decafsim $G/pkg/ && cp -r $G/src/kernels $G/pkg/decafsim/kernels   # setup.py's package_dir
ln -s ../kernels $G/src/decafsim/kernels  # scripts that put src/ first on sys.path import the same package
git rev-parse --short HEAD > $G/COMMIT
python - "$G/cache/assets" <<'PY'
import shutil, sys
from decafsim.assets import default_hand, default_head
from decafsim.assets.hand import _cache_dir
from decafsim.assets.hand_build import build_hash
from decafsim.assets.head import head_cache_path
default_head(), default_hand()  # builds them if this machine has not yet
shutil.copy(head_cache_path(), sys.argv[1])
shutil.copy(_cache_dir() / f"hand-{build_hash()}.npz", sys.argv[1])
PY
python benchmarks/bench_solver.py --export $G/head.npz
python benchmarks/bench_volumetric.py --export $G/vol_head.npz
cp benchmarks/gpu/device_*.sh $G/
du -cb .device/warp.part.aa $G | tail -1 | awk '{printf "call 1 carries %.1f MB (limit 67.1)\n", $1 / 1e6}'
