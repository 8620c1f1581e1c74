# Call 5 (machine still warm): labelled frames/s (1 and 12 worker processes on one GPU), volumetric head.
T0=$(date +%s); source /root/w/gpu/device_env.sh
timeout 120 python3 benchmarks/bench_generate.py --device cuda --workers 1 --batch 64 --episodes 64 --frames 30 \
  --solver 10x10 --stages --no-compress --json $OUT/bench_generate_gpu_w1.json 2>&1 | grep -v Warning | tail -6
timeout 150 python3 benchmarks/bench_generate.py --device cuda --workers ${WORKERS:-12} --batch 64 --episodes ${EPISODES:-768} \
  --frames 30 --solver 10x10 --no-compress --json $OUT/bench_generate_gpu_wN.json 2>&1 | grep -v Warning | tail -6
timeout $(( 420 - ($(date +%s) - T0) )) python3 benchmarks/bench_volumetric.py --mesh /root/w/gpu/vol_head.npz --device cuda \
  --json $OUT/bench_volumetric_gpu.json 2>&1 | grep -v Warning | tail -20
echo "rc $? after $(( $(date +%s) - T0 )) s"
