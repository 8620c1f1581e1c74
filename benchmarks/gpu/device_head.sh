# Call 3 (machine still warm): one head, every solver path vs Newton, launch profile with GPU kernel times (~3 min);
# then (SWEEP) e.g. the persistent kernel with 256 and 512 threads per block, each its own run (a launch that needs more
# registers than the SM has fails, as block_dim=1024 does, and must not take the other paths with it).
T0=$(date +%s); source /root/w/gpu/device_env.sh
timeout 300 python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 --probe --scenes 1 \
  --method ${METHODS:-colours,jacobi,jacobi_persistent} --frames 10 --rounds 2 \
  --json $OUT/bench_solver_gpu_x1.json --check-cpu $OUT/consistency_cpu_cuda.json 2>&1 | grep -v Warning
for M in ${SWEEP:-}; do  # e.g. SWEEP="jacobi_persistent256 jacobi_persistent512"
  timeout $(( 560 - ($(date +%s) - T0) )) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 \
    --scenes 1 --method $M --frames 10 --rounds 2 --no-profile --json $OUT/bench_solver_gpu_x1_$M.json 2>&1 | grep -v Warning
done
echo "rc $? after $(( $(date +%s) - T0 )) s"
