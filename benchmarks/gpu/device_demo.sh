# Call (machine warm): `decafsim demo --device cuda` (no USD: the GPU image has no pxr), summary and pictures to $OUT.
T0=$(date +%s); source /root/w/gpu/device_env.sh
timeout 240 python3 -c "import sys; from decafsim.cli import main; sys.exit(main(sys.argv[1:]))" demo --device cuda \
  --no-usd --quiet --out $OUT/demo_cuda 2>&1 | grep -v Warning | tail -5
python3 -c "import json; d = json.load(open('$OUT/demo_cuda/summary.json')); print({k: d[k] for k in ('frames', 'vertices', 'max_displacement_mm', 'max_penetration_before_mm', 'max_penetration_after_mm', 'ms_per_frame', 'device')})"
rm -f $OUT/demo_cuda/*.npz
echo "rc $? after $(( $(date +%s) - T0 )) s"
