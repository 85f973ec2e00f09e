#!/usr/bin/env bash
# Where the many-bus wall stands (issue 25, item 5): in one process, or on the device.
# N NVDEC-fed 1080p30 CUDA buses alone (no branch, no detector; bench.gpu.streams --buses-only,
# policy legs in CUDA memory, then in system memory), first all N in one process, then the same
# N split over P processes started together (N/P buses each). If the split holds where one
# process does not, what serialises the buses is inside one process (one CUDA context, one
# GLib main context, a lock of ours or GStreamer's), not the decoders or the device.
# On the GPU machine (tools/gpu/stage.sh staged .gpu), with the 1080p30 file carried:
#     N=96 P=2 bash .gpu/buses_split.sh [.gpu/h264_1080p30.mp4]
# or as a part of the proof: PART=bench BENCHES=buses_split bash .gpu/run.sh (SPLIT_N, SPLIT_P).
# Each process's table rows are printed; logs go to $OUT/split (or /tmp/split).
set -uo pipefail
[ -n "${GST_REGISTRY:-}" ] || . .gpu/prelude.sh  # already set up when run.sh calls it
export PYTHONPATH=$PWD/python:$PWD:$PYTHONPATH PYTHONUNBUFFERED=1
N=${N:-96}; P=${P:-2}; S=${SECONDS_EACH:-6}; H=${1:-.gpu/h264_1080p30.mp4}
D=${OUT:-/tmp}/split; mkdir -p "$D"
run() {  # $1: label, $2: buses in this process
  OPENRAL_BENCH_OUT=$D/$1 timeout 150 python3 -m bench.gpu.streams --buses-only \
    --streams "$2" --h264 "$H" --seconds "$S" --budget 140 > "$D/$1.txt" 2>&1
  echo "$1 rc=$?"
}
echo "== $N buses in one process"
run one "$N"; grep -E "buses, policy" "$D/one.txt" | cut -c1-220
echo "== $N buses in $P processes of $((N / P)) at once"
for i in $(seq 1 "$P"); do run "split$i" $((N / P)) & done; wait
for i in $(seq 1 "$P"); do echo "-- process $i"; grep -E "buses, policy" "$D/split$i.txt" | cut -c1-220; done
