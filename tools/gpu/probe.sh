# environment probe on the device
echo "== tools"; for t in ncu nsys nvcc nvidia-smi; do printf "%s: " $t; command -v $t || ls /usr/local/cuda/bin/$t /opt/nvidia/nsight-*/*/$t 2>/dev/null | head -1 || echo none; done
ls -d /usr/local/cuda*/ /opt/nvidia/* 2>/dev/null
python3 -c "import torch,sys;print('torch',torch.__version__,torch.cuda.is_available(),torch.version.cuda, sys.version)"
python3 -c "import onnxruntime as o;print('ort',o.__version__,o.get_available_providers())"
python3 -c "import transformers, PIL, numpy;print('tf',transformers.__version__,'PIL',PIL.__version__,'np',numpy.__version__)"
python3 -c "import torchvision;print('torchvision',torchvision.__version__)" 2>&1 | tail -1
python3 -c "import zmq, msgpack;print('zmq',zmq.__version__)" 2>&1 | tail -1
python3 -c "import pytest;print('pytest',pytest.__version__)" 2>&1 | tail -1
python3 -c "import torch.profiler as p; print('profiler ok')"
echo "== gst"; gst-inspect-1.0 nvcodec 2>&1 | grep -E "^  [a-z]" | head -30
timeout 20 gst-launch-1.0 -q videotestsrc num-buffers=60 ! video/x-raw,format=RGBA,width=1920,height=1080 ! cudaupload ! 'video/x-raw(memory:CUDAMemory)' ! cudadownload ! fakesink; echo "upload/download rc=$?"
timeout 20 gst-launch-1.0 -q videotestsrc num-buffers=60 ! video/x-raw,format=NV12,width=1920,height=1080 ! cudaupload ! 'video/x-raw(memory:CUDAMemory)' ! fakesink; echo "nv12 upload rc=$?"
ls /tmp/gst/usr/lib/x86_64-linux-gnu/ | grep -i cuda
