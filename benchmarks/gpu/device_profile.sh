# Call 4 (machine still warm, ~3 min): where the shared kernel's warps stall, per SASS instruction.
# ncu samples one frame of the default head (VARIANTS: full and/or stretch_bend) with source line
# information, for each of METHODS (bench_solver.py's specs); the source page (CSV, one row per
# instruction with its stall samples) and the kernel's CUDA source come back for reading here.
T0=$(date +%s); source /root/w/gpu/device_env.sh
NCU=/usr/local/cuda/bin/ncu
for mth in ${METHODS:-jacobi_persistent}; do for v in ${VARIANTS:-full}; do
  timeout 200 $NCU --kernel-name regex:solve_frame --launch-skip 3 --launch-count 1 --import-source yes \
    --section WarpStateStats --section SchedulerStats --section SourceCounters --section LaunchStats \
    -f -o /tmp/prof_${mth}_$v python3 benchmarks/gpu/profile_persistent.py --mesh /root/w/gpu/head.npz \
    --method $mth --variant $v --lineinfo 2>&1 | grep -v Warning | tail -4
  R=/tmp/prof_${mth}_$v.ncu-rep; X=${mth}_$v
  $NCU -i $R --page details > $OUT/ncu_details_$X.txt 2>&1
  $NCU -i $R --page source --csv --print-source sass > $OUT/ncu_sass_$X.csv 2>&1 || $NCU -i $R --page source --csv > $OUT/ncu_sass_$X.csv 2>&1
  $NCU -i $R --page source --csv --print-source cuda > $OUT/ncu_cuda_$X.csv 2>&1
  head -c 300 $OUT/ncu_sass_$X.csv; echo; wc -c $OUT/ncu_*_$X.*
done; done
cp $(ls -t /root/.cache/warp/*/wp_solve_frame_shared*/*.cu 2>/dev/null | head -1) $OUT/solve_frame_shared.cu
echo "rc $? after $(( $(date +%s) - T0 )) s"
