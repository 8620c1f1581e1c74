# Sourced on the GPU machine: warp and newton from /tmp/site, decafsim from the staged archive.
export PYTHONUNBUFFERED=1 PYTHONPATH=/tmp/site:/root/w/gpu/pkg DECAFSIM_CACHE=/root/w/gpu/cache
export DECAFSIM_COMMIT=$(cat /root/w/gpu/COMMIT)
cd /root/w/gpu/src
python3 -c "import warp" 2>/dev/null || { echo "NO-WARP: the machine went back; start again with call 1"; exit 3; }
