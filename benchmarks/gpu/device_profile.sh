# Call 4 (machine still warm, ~3 min): where the shared kernel's warps stall, per SASS instruction.
# ncu samples one frame of the default head (full and stretch + bending) with source line information;
# the source page (CSV, one row per instruction with its stall samples) and the kernel's CUDA source
# come back for reading here. METHOD overrides the kernel (bench_solver.py's specs).
T0=$(date +%s); source /root/w/gpu/device_env.sh
NCU=/usr/local/cuda/bin/ncu
for v in ${VARIANTS:-full stretch_bend}; do
  timeout 200 $NCU --kernel-name regex:solve_frame --launch-skip 3 --launch-count 1 --import-source yes \
    --section WarpStateStats --section SchedulerStats --section SourceCounters --section LaunchStats \
    -f -o /tmp/prof_$v python3 benchmarks/gpu/profile_persistent.py --mesh /root/w/gpu/head.npz \
    --method ${METHOD:-jacobi_persistent} --variant $v --lineinfo 2>&1 | grep -v Warning | tail -4
  $NCU -i /tmp/prof_$v.ncu-rep --page details > $OUT/ncu_details_$v.txt 2>&1
  $NCU -i /tmp/prof_$v.ncu-rep --page source --csv --print-source sass > $OUT/ncu_source_sass_$v.csv 2>&1 \
    || $NCU -i /tmp/prof_$v.ncu-rep --page source --csv > $OUT/ncu_source_sass_$v.csv 2>&1
  $NCU -i /tmp/prof_$v.ncu-rep --page source --csv --print-source cuda > $OUT/ncu_source_cuda_$v.csv 2>&1
  head -c 300 $OUT/ncu_source_sass_$v.csv; echo; wc -c $OUT/ncu_source_*_$v.csv
done
cp $(ls -t /root/.cache/warp/*/wp_solve_frame_shared*/*.cu 2>/dev/null | head -1) $OUT/solve_frame_shared.cu
echo "rc $? after $(( $(date +%s) - T0 )) s"
