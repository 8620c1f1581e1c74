# Call 3 (machine still warm): one head, every solver path vs Newton, launch profile with GPU kernel times (~3 min).
T0=$(date +%s); source /root/w/gpu/device_env.sh
timeout 420 python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 --probe --scenes 1 \
  --method ${METHODS:-block256,colours,jacobi,jacobi_persistent,jacobi_persistent128,jacobi_persistent512} --frames 10 --rounds 2 \
  --json $OUT/bench_solver_gpu_x1.json --check-cpu $OUT/consistency_cpu_cuda.json 2>&1 | grep -v Warning
echo "rc $? after $(( $(date +%s) - T0 )) s"
