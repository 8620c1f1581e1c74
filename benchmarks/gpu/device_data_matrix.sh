# Call 5b (machine still warm, after device_solver.sh): what bounds many generate workers on one GPU.
# One short 1-worker run fills the kernel cache, then WORKERS (16) workers with batches of 128 under
# four settings, each its own JSON: the driver's default CUDA wait (spin) or DECAFSIM_CUDA_SYNC=blocking,
# episodes written to /tmp (disk) or /dev/shm (memory, fsync free); time-sliced (--cuda-mps off, as
# in the ninth session's run of it; device_data_mps.sh measures MPS). ~70 s per run, ~5 min in all; each
# run holds ~19 GB of episodes until it ends. nvidia-smi utilisation per run (gpu_util_*.csv)
# and vmstat every 2 s (vmstat_*.txt: user / system / idle / iowait CPU %; spin-waits show as user) in $OUT/samples.tgz.
T0=$(date +%s); source /root/w/gpu/device_env.sh
W=${WORKERS:-16}; B=128; E=$(( W * B ))
timeout 120 python3 benchmarks/bench_generate.py --device cuda --workers 1 --batch $B --episodes $B --frames 2 \
  --solver 10x10 2>&1 | grep -v Warning | tail -1
for SYNC in spin blocking; do
  for DIR in /tmp /dev/shm; do
    TAG=${SYNC}_$(basename $DIR)
    nvidia-smi --query-gpu=utilization.gpu --format=csv,noheader,nounits -lms 200 > $OUT/gpu_util_$TAG.csv & P=$!
    V=; command -v vmstat >/dev/null && { vmstat -n 2 > $OUT/vmstat_$TAG.txt & V=$!; }
    TMPDIR=$DIR timeout $(( 560 - ($(date +%s) - T0) )) python3 benchmarks/bench_generate.py --device cuda --workers $W \
      --batch $B --episodes $E --frames 30 --solver 10x10 --cuda-sync $SYNC --cuda-mps off --json $OUT/bench_generate_w${W}_$TAG.json \
      2>&1 | grep -v Warning | tail -1
    kill $P $V; echo "$TAG cpu us/sy/id/wa $(awk 'NR>3 {u+=$13; s+=$14; i+=$15; w+=$16; n++} END {if (n) printf "%.0f/%.0f/%.0f/%.0f", u/n, s/n, i/n, w/n}' $OUT/vmstat_$TAG.txt 2>/dev/null) load $(cut -d' ' -f1-3 /proc/loadavg) util $(awk -F, '{u+=$1; n++} END {printf "%.0f", u/n}' $OUT/gpu_util_$TAG.csv) %"
  done
done
tar czf $OUT/samples.tgz -C $OUT $(cd $OUT && ls gpu_util_* vmstat_*) && rm -f $OUT/gpu_util_* $OUT/vmstat_*  # <= 8 files come back
echo "rc $? after $(( $(date +%s) - T0 )) s"
