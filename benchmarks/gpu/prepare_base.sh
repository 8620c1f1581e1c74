#!/bin/bash
# Here (repository root): stage the decafsim package of commit $1 (e.g. the last measured one) under
# .device/base/pkg (git-ignored), for device_phases.sh to bench it beside the staged HEAD in the same call.
set -euo pipefail
REV=${1:?usage: prepare_base.sh COMMIT (the base to bench beside HEAD)}
B=.device/base
rm -rf $B && mkdir -p $B/src $B/pkg
git archive "$REV" decafsim kernels | tar x -C $B/src
cp -r $B/src/decafsim $B/pkg/ && cp -r $B/src/kernels $B/pkg/decafsim/kernels   # setup.py's package_dir
git rev-parse --short "$REV" > $B/COMMIT
du -sh $B | awk '{print "base package " $1 " at '"$REV"'"}'
