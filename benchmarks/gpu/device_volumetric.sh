# Call 6 (machine still warm): the volumetric head on CUDA: CUDA-vs-CPU checks, then timings beside the
# surface head and Newton's tet XPBD on the same tet mesh.
T0=$(date +%s); source /root/w/gpu/device_env.sh
timeout 120 python3 benchmarks/gpu/check_volumetric.py 2>&1 | grep -v Warning | tail -8
timeout $(( 420 - ($(date +%s) - T0) )) python3 benchmarks/bench_volumetric.py --mesh /root/w/gpu/vol_head.npz --device cuda \
  --json $OUT/bench_volumetric_gpu.json 2>&1 | grep -v Warning | tail -20
echo "rc $? after $(( $(date +%s) - T0 )) s"
