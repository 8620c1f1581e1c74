# Call 2 in one (after call 1, ~9 min): unpack warp + newton, then the shared kernel's variants: CUDA vs CPU
# (check_solver.py, CHECK_ONLY, default gather: every lane count and variant), one grid barrier's cost (fence vs acquire/release), and
# one head beside Newton for each of METHODS (bench_solver.py --method specs), all inside one call's limit.
T0=$(date +%s)
CHECK=0 bash /root/w/gpu/device_solver.sh || exit 1
source /root/w/gpu/device_env.sh
CHECK_ONLY=${CHECK_ONLY:-gather} SKIP_GRAD=1 timeout 200 python3 benchmarks/gpu/check_solver.py 2>&1 | grep -v Warning | tail -64
timeout 45 python3 benchmarks/gpu/barrier_probe.py --blocks 1,125,132 --json $OUT/barrier_probe.json 2>&1 | grep -v Warning
timeout $(( 575 - ($(date +%s) - T0) )) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 \
  --scenes 1 --method ${METHODS:-jacobi_persistent,jacobi_gather8igf,jacobi_gather4} \
  --frames 10 --rounds ${ROUNDS:-5} --variants ${VARIANTS:-full,stretch_bend,tracking} --json $OUT/bench_solver_gpu_x1_variants.json 2>&1 | grep -v Warning
echo "rc $? after $(( $(date +%s) - T0 )) s"
