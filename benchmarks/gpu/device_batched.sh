# Call 4+ (machine still warm): batches vs Newton, one bench run per method so that a killed call keeps
# what finished (each writes its own JSON); full variant, 2 rounds x one hand cycle. SCENES=64,256,1024.
# Newton runs beside the first method only (NEWTON=0: not at all; NEWTON=all: beside every method). Default
# methods: the solver's default (shared tile, positions only, register cap), positions + masses, global memory.
T0=$(date +%s); source /root/w/gpu/device_env.sh
N=0
for M in ${METHODS:-gauss_seidel block256s block256}; do
  PEER=""; { [ "${NEWTON:-1}" = 0 ] || { [ $N -gt 0 ] && [ "${NEWTON:-1}" != all ]; }; } && PEER=--no-newton
  timeout $(( 570 - ($(date +%s) - T0) )) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 \
    --scenes ${SCENES:-1024} --method $M --variants full --frames 2 --rounds 2 --no-profile $PEER \
    --json $OUT/bench_solver_gpu_batched_$M.json 2>&1 | grep -v Warning
  N=$((N + 1))
done
echo "rc $? after $(( $(date +%s) - T0 )) s"
