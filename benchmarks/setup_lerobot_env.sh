#!/usr/bin/env bash
# Create .venv-lerobot/: lerobot 0.4.4 in its own environment, to load squeezelab's
# LeRobot v3.0 exports (scripts/check_lerobot_export.py) and to run LeRobot training
# benchmarks.  It cannot live in .venv: lerobot 0.4.4 pins torch<2.11 and
# torchvision<0.26 (PyPI's torchvision does not import beside our torch 2.13), numpy<2.3,
# av<16 and more.  So: a torch/torchvision pair that loads together (2.14.1/0.29.1), then
# lerobot --no-deps plus the packages its dataset, policy and training code import.
#
# Video decoding: torchvision 0.29 no longer has torchvision.io.VideoReader, which
# lerobot's "pyav" backend uses, so frames are decoded with torchcodec (lerobot's
# default backend when installed); torchcodec 0.17 matches torch 2.14 and loads the
# system FFmpeg libraries (Debian's ffmpeg, installed here when missing).
#
# Writes .venv-lerobot/READY when lerobot's dataset class, ACT policy and training
# script import and torchcodec decodes a frame.
#   benchmarks/setup_lerobot_env.sh            (idempotent; PYTHON=python3.11 to choose)
set -euo pipefail
cd "$(dirname "$0")/.."
ENV=.venv-lerobot
PY=${PYTHON:-python3}
if [ -f "$ENV/READY" ]; then echo "$ENV ready"; exit 0; fi

if ! ldconfig -p 2>/dev/null | grep -q 'libavcodec\.so'; then
  if [ "$(id -u)" -eq 0 ]; then sudo=""; else sudo="sudo"; fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends ffmpeg >/dev/null
fi

[ -x "$ENV/bin/python" ] || "$PY" -m venv "$ENV"
P="$ENV/bin/python -m pip install -q"
$ENV/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
$P "torch==2.14.1" "torchvision==0.29.1"
$P --no-deps "lerobot==0.4.4" "torchcodec==0.17.0"
# lerobot 0.4.4's own dependency list, at versions inside its ranges (numpy < 2.3:
# save_episode fails on shape-(1,) features under numpy 2.4), less what it does not
# need here (cmake, pynput, rerun-sdk, the hub CLI extras).
$P "numpy==2.2.6" "datasets==4.8.5" "av==15.1.0" "draccus==0.10.0" "huggingface-hub==0.35.3" \
   "accelerate>=1.10,<2" "diffusers>=0.27.2,<0.36" "einops>=0.8,<0.9" \
   "opencv-python-headless>=4.9,<4.13" "jsonlines>=4,<5" "packaging>=24.2,<26" "pyserial>=3.5,<4" \
   "wandb>=0.24,<0.25" "gymnasium>=1.1.1,<2" "deepdiff>=7.0.1,<9" "imageio[ffmpeg]>=2.34,<3" \
   "termcolor>=2.4,<4" "setuptools>=71,<81" \
   "safetensors" "pandas" "fsspec" "pyarrow" "pillow" "tqdm" "pyyaml"
HF_HUB_OFFLINE=1 $ENV/bin/python - <<'PY'
import tempfile, fractions, os
import numpy, torch, torchvision, av
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: F401
from lerobot.policies.act.modeling_act import ACTPolicy        # noqa: F401
import lerobot.scripts.lerobot_train                           # noqa: F401
from torchcodec.decoders import VideoDecoder
path = os.path.join(tempfile.mkdtemp(), "probe.mp4")
with av.open(path, "w") as c:
    s = c.add_stream("h264", rate=15)
    s.width, s.height, s.pix_fmt = 32, 32, "yuv420p"
    for i in range(4):
        f = av.VideoFrame.from_ndarray(numpy.full((32, 32, 3), 60 * i, numpy.uint8), format="rgb24")
        f.pts, f.time_base = i, fractions.Fraction(1, 15)
        for p in s.encode(f):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
assert VideoDecoder(path).get_frames_at(indices=[3]).data.shape == (1, 3, 32, 32)
import importlib.metadata as md
print("lerobot", md.version("lerobot"), "torch", torch.__version__, "torchvision", torchvision.__version__,
      "torchcodec", md.version("torchcodec"), "numpy", numpy.__version__, "av", av.__version__)
PY
date -u +%FT%TZ > "$ENV/READY"
echo "$ENV ready"
