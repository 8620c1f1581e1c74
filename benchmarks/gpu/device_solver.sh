# Call 2: unpack warp + newton; CUDA-vs-CPU checks; one head, every Gauss-Seidel path and Jacobi, vs Newton.
T0=$(date +%s); left() { echo $(( $1 - ($(date +%s) - T0) )); }
cp .device/warp.part.ab /root/w/ || exit 1
mkdir -p /tmp/site && cat /root/w/warp.part.* | xz -T0 -d | tar x -C /tmp/site || exit 1
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/newton-*.whl || exit 1
source /root/w/gpu/device_env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm,clocks.max.mem --format=csv | tee $OUT/nvidia_smi.csv
timeout 150 python3 benchmarks/gpu/check_solver.py 2>&1 | grep -v Warning | tail -30
timeout $(left 330) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 --probe --scenes 1 \
  --method block256,colours,jacobi,jacobi_persistent,jacobi_persistent128,jacobi_persistent512 --frames 20 --rounds 3 --json $OUT/bench_solver_gpu_x1.json \
  --check-cpu $OUT/consistency_cpu_cuda.json 2>&1 | grep -v Warning
echo "rc $? after $(( $(date +%s) - T0 )) s"
# 1,024 heads with the two one-launch-per-frame paths and the colour launches vs Newton (64 / 256 heads: call 4)
timeout $(left 585) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 --scenes 1024 \
  --method block256,jacobi_persistent,colours --frames 10 --rounds 3 --no-profile --json $OUT/bench_solver_gpu_x1024.json 2>&1 | grep -v Warning
echo "rc $? after $(( $(date +%s) - T0 )) s"
