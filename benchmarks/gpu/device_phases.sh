# Call 2 in one (after call 1): unpack warp + newton, then where the shared kernel's frame goes, block by block
# (phase_profile.py: per-warp cycle counters for each of METHODS and VARIANTS), then one head beside Newton
# (bench_solver.py) for the same methods, inside one call's limit.
T0=$(date +%s)
CHECK=0 bash /root/w/gpu/device_solver.sh || exit 1
source /root/w/gpu/device_env.sh
for M in $(echo ${METHODS:-jacobi_persistent} | tr , ' '); do
  timeout 240 python3 benchmarks/gpu/phase_profile.py --mesh /root/w/gpu/head.npz --method $M \
    --variants ${VARIANTS:-full,tracking,stretch_bend} --json $OUT/phase_profile_$M.json 2>&1 | grep -v Warning
done
[ "${BENCH:-1}" = 0 ] || timeout $(( 575 - ($(date +%s) - T0) )) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz \
  --device cuda:0 --scenes 1 --method ${METHODS:-jacobi_persistent} --frames 10 --rounds ${ROUNDS:-2} \
  --variants ${VARIANTS:-full,tracking,stretch_bend} --json $OUT/bench_solver_gpu_x1_phases.json 2>&1 | grep -v Warning
echo "rc $? after $(( $(date +%s) - T0 )) s"
