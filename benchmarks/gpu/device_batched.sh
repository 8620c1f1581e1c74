# Call 4+ (machine still warm): batches vs Newton, one bench run per method so that a killed call keeps
# what finished (each writes its own JSON); full variant, 2 rounds x one hand cycle. SCENES=64,256,1024.
T0=$(date +%s); source /root/w/gpu/device_env.sh
for M in ${METHODS:-block256 colours jacobi_persistent}; do
  timeout $(( 570 - ($(date +%s) - T0) )) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 \
    --scenes ${SCENES:-1024} --method $M --variants full --frames 2 --rounds 2 --no-profile \
    --json $OUT/bench_solver_gpu_batched_$M.json 2>&1 | grep -v Warning
done
echo "rc $? after $(( $(date +%s) - T0 )) s"
