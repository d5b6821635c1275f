#!/usr/bin/env bash
# Wheels for scripts/device_check.sh: what the device tool's GPU image lacks (Python
# 3.12, x86-64, no network there), into .whl/ (ignored by git; carried by the tool).
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
for pkg in metaworld==3.1.1 mujoco==3.3.0 gymnasium==1.4.0 farama-notifications==0.0.4 \
           glfw==2.11.1 pyopengl==4.0.0; do
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform any -d .whl "$pkg"
done
du -sh .whl
