# Call 3 (machine still warm, ~4 min): the persistent Jacobi kernels (kernels/xpbd_gather_shared.py, the solver's
# choice for a head, and kernels/xpbd_gather.py, "m"). CUDA vs CPU for 2, 8, 16 and 32 lanes and determinism
# (check_solver.py, CHECK_ONLY=gather), the cost of one grid barrier by grid size (barrier_probe.py), then one
# head with both kernels beside Newton, full and stretch + bending (bench_solver.py; METHODS overrides;
# CHECK_ONLY narrows the checks, e.g. gather8).
T0=$(date +%s); source /root/w/gpu/device_env.sh
CHECK_ONLY=${CHECK_ONLY:-gather} SKIP_GRAD=1 timeout 200 python3 benchmarks/gpu/check_solver.py 2>&1 | grep -v Warning | tail -26
timeout 60 python3 benchmarks/gpu/barrier_probe.py --json $OUT/barrier_probe.json 2>&1 | grep -v Warning
timeout $(( 560 - ($(date +%s) - T0) )) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 \
  --scenes 1 --method ${METHODS:-jacobi_persistent,jacobi_gather8m,jacobi_gather16} --frames 10 --rounds 2 \
  --json $OUT/bench_solver_gpu_x1_gather.json --check-cpu $OUT/consistency_cpu_cuda_gather.json 2>&1 | grep -v Warning
echo "rc $? after $(( $(date +%s) - T0 )) s"
