# The GPU run (staged by tools/gpu/stage.sh): most valuable first, each step capped by a global deadline.
. .gpu/prelude.sh
export PYTHONPATH=$PWD/python:$PWD:$PYTHONPATH
export OPENRAL_TEST_PHOTOS=$PWD/.gpu/photos
export OPENRAL_BENCH_OUT=$OUT/bench
T0=$(date +%s); DEADLINE=${DEADLINE:-320}
el() { echo "[t+$(( $(date +%s) - T0 ))s] $*"; }
left() { local l=$(( DEADLINE - ($(date +%s) - T0) )); [ $l -gt $1 ] && echo $1 || echo $(( l > 5 ? l : 5 )); }
# torchvision (the hf extra's image ops) where the machine lacks it: carried in .gpu/opt
if ! python3 -c "import torchvision" 2>/dev/null && ls .gpu/opt/torchvision-*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site-opt .gpu/opt/torchvision-*.whl
  export PYTHONPATH=$PYTHONPATH:/tmp/site-opt
fi
bash .gpu/probe.sh > $OUT/probe.txt 2>&1; grep -E "torch|ort|tf |pytest|upload|nv12|ncu:|nsys:" $OUT/probe.txt
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
COLUMNS=140 timeout 40 python3 -m openral doctor > $OUT/doctor.txt 2>&1; grep -E "^(CUDA|NVRTC|GStreamer CUDA|ONNX|torch)|nanodet|cuda  " $OUT/doctor.txt
el "pytest tests/test_gpu.py tests/test_torch_engine.py"
timeout $(left 150) python3 -m pytest tests/test_gpu.py tests/test_torch_engine.py -v -rs -s -p no:cacheprovider > $OUT/pytest-gpu.txt 2>&1; echo "rc=$?"; grep -E "PASSED|FAILED|ERROR|SKIPPED|Error:|assert |passed|failed|memcpy|copies" $OUT/pytest-gpu.txt | head -50
el "the detectors' docstring examples (the tier they pick depends on the host)"
timeout $(left 30) python3 -m pytest tests/test_docs.py -k detectors -q -rs -p no:cacheprovider > $OUT/pytest-docs.txt 2>&1; echo "rc=$?"; tail -3 $OUT/pytest-docs.txt
el "nvmm"
(cd .gpu/nvmm && export OPENRAL_FIXTURES=$(cd ../../tests/fixtures/detect && pwd) && \
 timeout $(left 30) ./gpu --test-threads=1 > $OUT/test-gpu.txt 2>&1; echo "gpu tests rc=$?"; tail -3 $OUT/test-gpu.txt; \
 timeout $(left 40) ./nvmm_selfcheck --json $OUT/nvmm_selfcheck.json > $OUT/selfcheck.txt 2>&1; echo "selfcheck rc=$?"; grep -vE "^(astronaut|coffee|grace_hopper) " $OUT/selfcheck.txt | tail -20; echo "FAIL rows: $(grep -c FAIL $OUT/selfcheck.txt)")
el "bench engines (torch eager / captured, ORT where it has CUDA)"
timeout $(left 90) python3 -m bench.gpu.engines > $OUT/engines.txt 2>&1; echo "rc=$?"; tail -14 $OUT/engines.txt
el "bench end to end"
timeout $(left 100) python3 -m bench.gpu.end_to_end --frames ${E2E_FRAMES:-3000} --copy-frames ${COPY_FRAMES:-600} > $OUT/end_to_end.txt 2>&1; echo "rc=$?"; tail -16 $OUT/end_to_end.txt
el "teebus cuda tests"
timeout $(left 45) .gpu/teebus/cuda --nocapture --test-threads=1 > $OUT/teebus-cuda.txt 2>&1; echo "rc=$?"; grep -E "^test |max \||SKIP|panicked|result" $OUT/teebus-cuda.txt | head -20
el "torch eager"
timeout $(left 20) python3 bench/gpu/torch_eager.py --iters 500 > $OUT/torch_eager.json 2>&1; tail -2 $OUT/torch_eager.json
el "open vocab (OmDet on cuda)"
timeout $(left 90) python3 -m bench.open_vocab --device cuda --full-size --frames ${OV_FRAMES:-20} --parts omdet > $OUT/open_vocab.txt 2>&1; echo "rc=$?"; tail -14 $OUT/open_vocab.txt
el "nvdec probe"
timeout $(left 50) bash .gpu/nvdec_probe.sh > $OUT/nvdec.txt 2>&1; tail -25 $OUT/nvdec.txt
el "done"
