# Call 5c (machine still warm, after device_solver.sh): many generate workers on one GPU, time-sliced or
# sharing it through the private MPS daemon decafsim starts (generate's default, --cuda-mps auto).
# A short 1-worker run fills the kernel cache; then, with batches of 128 and every worker given a batch:
# 16 workers under the defaults (MPS, blocking waits), 16 without MPS (blocking), 16 without MPS with
# the driver's spin-waits (the eighth session's path), and 24 workers under MPS. ~60-80 s a run,
# ~6 min in all (RUNS="16 auto blocking,24 auto blocking" picks runs, WARM=0 skips the warm-up); nvidia-smi utilisation (gpu_util_*.csv) and vmstat (vmstat_*.txt) in $OUT/samples.tgz.
T0=$(date +%s); source /root/w/gpu/device_env.sh
B=128
[ "${WARM:-1}" = 0 ] || timeout 120 python3 benchmarks/bench_generate.py --device cuda --workers 1 --batch $B \
  --episodes $B --frames 2 --solver 10x10 2>&1 | grep -v Warning | tail -1
IFS=, read -ra LIST <<< "${RUNS:-16 auto blocking,16 off blocking,16 off spin,24 auto blocking}"
for RUN in "${LIST[@]}"; do
  set -- $RUN; W=$1; TAG=w${W}_mps-$2_$3
  nvidia-smi --query-gpu=utilization.gpu --format=csv,noheader,nounits -lms 200 > $OUT/gpu_util_$TAG.csv & P=$!
  vmstat -n 2 > $OUT/vmstat_$TAG.txt & V=$!
  timeout $(( 570 - ($(date +%s) - T0) )) python3 benchmarks/bench_generate.py --device cuda --workers $W --batch $B \
    --episodes $(( W * B )) --frames 30 --solver 10x10 --cuda-mps $2 --cuda-sync $3 --json $OUT/bench_generate_$TAG.json \
    2>&1 | grep -v Warning | tail -1
  kill $P $V; echo "$TAG cpu us/sy/id/wa $(awk 'NR>3 {u+=$13; s+=$14; i+=$15; w+=$16; n++} END {if (n) printf "%.0f/%.0f/%.0f/%.0f", u/n, s/n, i/n, w/n}' $OUT/vmstat_$TAG.txt) util $(awk -F, '{u+=$1; n++} END {printf "%.0f", u/n}' $OUT/gpu_util_$TAG.csv) %"
done
grep -h '"cuda_mps"' $OUT/bench_generate_*.json | sort | uniq -c
tar czf $OUT/samples.tgz -C $OUT $(cd $OUT && ls gpu_util_* vmstat_*) && rm -f $OUT/gpu_util_* $OUT/vmstat_*  # <= 8 files come back
echo "rc $? after $(( $(date +%s) - T0 )) s"
