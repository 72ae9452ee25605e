#!/bin/bash
# The wheels a bare GPU machine of this workplace lacks for benchmarks/gpu_check.py (its image has JAX with CUDA,
# flax, optax, onnx, onnxruntime, matplotlib, tqdm and pillow, not gymnasium or mujoco), for its Python 3.12, into
# .whl/ (ignored by git; about 14 MB), at the versions this project's environment had when this was written.
set -euo pipefail
grep -qx "/.whl/" .git/info/exclude 2>/dev/null || echo "/.whl/" >> .git/info/exclude
python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl \
  gymnasium==1.4.0 farama-notifications==0.0.6 mujoco==4.1.0 mujoco-core==4.1.0 glfw==2.11.1 pyopengl==4.0.0
du -sh .whl
