# Call 2 in one (after call 1): unpack warp + newton, check CHECK_TAGS against the CPU, one head beside Newton
# (bench_solver.py) for METHODS, where the shared kernel's frame goes, block by block (phase_profile.py: per-warp
# cycle counters for PROFILE_METHODS and VARIANTS; PROFILE=0: none), and the bench again if time is left; where
# call 2 also carried .device/base (prepare_base.sh), the base commit's package is benched too, before and after
# HEAD's (two processes each), inside one call's limit.
T0=$(date +%s)
CHECK=0 bash /root/w/gpu/device_solver.sh || exit 1
[ -d .device/base ] && rm -rf /root/w/base && cp -r .device/base /root/w/base
source /root/w/gpu/device_env.sh
left() { echo $(( ${LIMIT:-575} - ($(date +%s) - T0) )); }
# CUDA vs CPU on the press scene for the persistent kernels (CHECK_TAGS: check_solver.py's path tags)
CHECK_ONLY=jacobi CHECK_TAGS=${CHECK_TAGS:-jacobi_persistent_gather8,jacobi_persistent_gather8m,jacobi_persistent_gather8_head} \
  SKIP_GRAD=1 timeout 120 python3 benchmarks/gpu/check_solver.py 2>&1 | grep -v Warning | tail -20
bench() {  # $1: label, $2: the package directory
  PYTHONPATH=/tmp/site:$2 timeout $(left) python3 benchmarks/bench_solver.py --mesh /root/w/gpu/head.npz \
    --device cuda:0 --scenes 1 --method ${METHODS:-jacobi_persistent} --frames 10 --rounds ${ROUNDS:-5} \
    --variants ${BENCH_VARIANTS:-full,stretch_bend} --json $OUT/bench_solver_gpu_x1_$1.json 2>&1 | grep -v Warning
}
profile() {  # PROFILE_METHODS (default METHODS), VARIANTS
  for M in $(echo ${PROFILE_METHODS:-${METHODS:-jacobi_persistent}} | tr , ' '); do
    timeout $(( $(left) > 240 ? 240 : $(left) )) python3 benchmarks/gpu/phase_profile.py --mesh /root/w/gpu/head.npz \
      --method $M --variants ${VARIANTS:-full,tracking,stretch_bend} --json $OUT/phase_profile_$M.json 2>&1 | grep -v Warning
  done
}
if [ "${BENCH:-1}" != 0 ]; then
  if [ -d /root/w/base ]; then
    echo "base $(cat /root/w/base/COMMIT)"; bench base_a /root/w/base/pkg
    echo "head $DECAFSIM_COMMIT"; bench head_a /root/w/gpu/pkg
    [ "${PROFILE:-1}" != 0 ] && profile
    if [ $(left) -gt 200 ]; then echo "base again"; bench base_b /root/w/base/pkg; echo "head again"; bench head_b /root/w/gpu/pkg; fi
  else
    bench head_a /root/w/gpu/pkg
    [ "${PROFILE:-1}" != 0 ] && profile
    if [ $(left) -gt 150 ]; then echo "head again"; bench head_b /root/w/gpu/pkg; fi
  fi
fi
echo "rc $? after $(( $(date +%s) - T0 )) s"
