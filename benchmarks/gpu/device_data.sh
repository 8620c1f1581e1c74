# Call 5 (machine still warm): labelled frames/s, 1 worker (with the per-stage split) and WORKERS worker
# processes sharing the GPU, BATCH episodes per solve, compressed npz (~0.31 MB per frame on disk;
# COMPRESS=0: stored, ~0.94 MB). Disk use: WORKERS x BATCH x 30 frames. During each run nvidia-smi
# samples the GPU's utilization every 200 ms ($OUT/gpu_util_w*.csv). TMPDIR=/dev/shm writes to memory
# (no disk, fsync free) to tell the disk's share; W1=0 skips the 1-worker runs; SYNC=blocking lets the
# workers sleep instead of spin while they wait for the GPU (bench_generate --cuda-sync).
T0=$(date +%s); source /root/w/gpu/device_env.sh
B=${BATCH:-128}; W=${WORKERS:-12}; C=""; [ "${COMPRESS:-1}" = 0 ] && C=--no-compress
util() { nvidia-smi --query-gpu=utilization.gpu,utilization.memory,power.draw --format=csv,noheader,nounits -lms 200 > $OUT/gpu_util_$1.csv & }
if [ "${W1:-1}" != 0 ]; then
  util w1; P=$!
  timeout 150 python3 benchmarks/bench_generate.py --device cuda --workers 1 --batch $B --episodes $B --frames 30 \
    --solver 10x10 --stages $C --json $OUT/bench_generate_gpu_w1.json 2>&1 | grep -v Warning | tail -4
  kill $P
fi
util w$W; P=$!
timeout $(( 400 - ($(date +%s) - T0) )) python3 benchmarks/bench_generate.py --device cuda --workers $W --batch $B \
  --episodes ${EPISODES:-$(( W * B ))} --frames 30 --solver 10x10 $C ${SYNC:+--cuda-sync $SYNC} \
  --json $OUT/bench_generate_gpu_w$W.json 2>&1 | grep -v Warning | tail -4
kill $P
echo "rc $? after $(( $(date +%s) - T0 )) s"
