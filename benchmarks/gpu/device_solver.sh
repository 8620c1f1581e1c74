# Call 2: unpack warp + newton + isal; CUDA-vs-CPU checks of every solver path (~1 min).
T0=$(date +%s)
cp .device/warp.part.ab /root/w/ || exit 1
mkdir -p /tmp/site && cat /root/w/warp.part.* | xz -T0 -d | tar x -C /tmp/site || exit 1
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/newton-*.whl .whl/isal-*-cp312-*.whl || exit 1
source /root/w/gpu/device_env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm,clocks.max.mem --format=csv | tee $OUT/nvidia_smi.csv
[ "${CHECK:-1}" = 0 ] || timeout 150 python3 benchmarks/gpu/check_solver.py 2>&1 | grep -v Warning | tail -40  # CHECK=0: unpack only
echo "rc $? after $(( $(date +%s) - T0 )) s"
