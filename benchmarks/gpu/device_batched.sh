# Call 4 (machine still warm): 64 and 256 heads vs Newton (1,024: call 2).
T0=$(date +%s); source /root/w/gpu/device_env.sh
timeout 360 python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz --device cuda:0 --scenes ${SCENES:-64,256} \
  --method ${METHODS:-block256,colours,jacobi,jacobi_persistent} --frames 10 --rounds 3 --no-profile --json $OUT/bench_solver_gpu_batched.json 2>&1 | grep -v Warning
echo "rc $? after $(( $(date +%s) - T0 )) s"
