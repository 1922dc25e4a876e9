#!/usr/bin/env bash
# Make this checkout ready to run SLVS, idempotently:
#  1. a Python virtual environment (.venv) with the pinned packages: the ros-jazzy-* wheels
#     from PyPI (rclpy + Fast DDS, common interfaces, ament_cmake, rosidl) when no
#     /opt/ros/jazzy exists, else the system ROS with only the Python libraries on top;
#  2. the wheels' CMake include-path fix (their *rosidl_generator_pyExport.cmake files name
#     the build host's /opt/python/... include dirs; point them at this interpreter's);
#  3. colcon build of the five packages into install/ (symlinked Python sources);
#  4. the numba kernels compiled into their cache.
# Each step is skipped when the inputs it depends on are unchanged (stamp files).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${SLVS_VENV:-$ROOT/.venv}
say() { [ -n "${SLVS_QUIET:-}" ] || echo "[bootstrap] $*" >&2; }
hash_of() { cat "$@" 2>/dev/null | sha256sum | cut -c1-32; }

ROS_SYSTEM=""
if [ -f /opt/ros/jazzy/setup.bash ]; then
    ROS_SYSTEM=/opt/ros/jazzy
fi

pick_python() {
    if [ -n "$ROS_SYSTEM" ]; then echo /usr/bin/python3; return; fi
    for py in python3.12 python3.11 python3; do
        if command -v "$py" >/dev/null 2>&1 && "$py" -V >/dev/null 2>&1 &&
           "$py" -c 'import sys; sys.exit(sys.version_info[:2] not in ((3, 11), (3, 12)))'; then
            command -v "$py"; return
        fi
    done
    echo "bootstrap: need CPython 3.11 or 3.12 (the ros-jazzy-* wheels exist for those only)" >&2
    exit 1
}

# 1. virtual environment --------------------------------------------------------------
if [ -n "$ROS_SYSTEM" ]; then
    REQ=("$ROOT/requirements-python.txt")
else
    REQ=("$ROOT/requirements-venv.txt")
fi
req_hash="$(hash_of "${REQ[@]}" "$ROOT/requirements-python.txt")-${ROS_SYSTEM:-wheels}"
if [ "$(cat "$VENV/.slvs-req" 2>/dev/null)" != "$req_hash" ]; then
    if [ ! -x "$VENV/bin/python" ]; then
        PY=$(pick_python)
        say "creating $VENV with $("$PY" --version)"
        if [ -n "$ROS_SYSTEM" ]; then
            "$PY" -m venv --system-site-packages "$VENV"
        else
            "$PY" -m venv "$VENV"
        fi
    fi
    say "installing pinned packages (first run: about a minute)"
    # (this machine's pip configuration warns about every absent local index: keep it quiet)
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -r "${REQ[@]}" \
        2> >(grep -v '^WARNING: Location' >&2)
    rm -f "$VENV/.slvs-cmakefix" "$VENV/.slvs-build"
    echo "$req_hash" > "$VENV/.slvs-req"
fi

# shellcheck source=env.sh
source "$ROOT/scripts/env.sh"

# 2. CMake include-path fix ------------------------------------------------------------
if [ -z "$ROS_SYSTEM" ] && [ ! -f "$VENV/.slvs-cmakefix" ]; then
    say "pointing the wheels' rosidl_generator_py CMake exports at $(python --version)"
    python - "$VENV" <<'PY'
import glob
import re
import sys
import sysconfig

import numpy

venv = sys.argv[1]
dirs = sysconfig.get_paths()['include'] + ';' + numpy.get_include()
pattern = re.compile(r'INTERFACE_INCLUDE_DIRECTORIES "[^"]*/opt/python/[^"]*"')
for path in glob.glob(f'{venv}/share/*/cmake/*rosidl_generator_pyExport.cmake'):
    text = open(path).read()
    fixed = pattern.sub(f'INTERFACE_INCLUDE_DIRECTORIES "{dirs}"', text)
    if fixed != text:
        open(path, 'w').write(fixed)
PY
    touch "$VENV/.slvs-cmakefix"
fi

# 3. colcon build ----------------------------------------------------------------------
build_inputs=$(cd "$ROOT" && find slvs_* colcon.meta \( -name package.xml -o -name setup.py \
    -o -name setup.cfg -o -name CMakeLists.txt -o -name '*.msg' -o -name '*.srv' \
    -o -name '*.action' -o -path '*/resource/*' -o -path '*/config/*' -o -name colcon.meta \) \
    -type f | sort)
build_hash=$( (cd "$ROOT" && echo "$build_inputs" && cat $build_inputs) | sha256sum | cut -c1-32)
if [ "$(cat "$VENV/.slvs-build" 2>/dev/null)" != "$build_hash" ] || [ ! -f "$ROOT/install/setup.bash" ]; then
    say "colcon build (slvs_msgs, slvs_phase, slvs_servo, slvs_sim, slvs_bringup)"
    log="$ROOT/log/bootstrap-colcon.log"
    mkdir -p "$ROOT/log"
    if ! (cd "$ROOT" && colcon --log-base "$ROOT/log" build --symlink-install \
            --base-paths "$ROOT" --build-base "$ROOT/build" --install-base "$ROOT/install" \
            --event-handlers console_direct- \
            --cmake-args -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF \
            >"$log" 2>&1); then
        tail -n 40 "$log" >&2
        echo "bootstrap: colcon build failed; full log in $log" >&2
        exit 1
    fi
    echo "$build_hash" > "$VENV/.slvs-build"
fi

# 4. numba kernels ---------------------------------------------------------------------
# Compiled once into numba's cache (~1 min CPU from an empty cache), so the first node
# processes and tests load them in about a second instead of each compiling them.
# slvs_phase.warmup calls every kernel module's warm_up(). The stamp covers the kernel
# modules and the modules they take constants from (reason codes, the parallel lock):
# numba's cache notices edits of a kernel module but not of those, so a change there
# clears the kernels' cache before the warm-up.
deps_hash=$(cd "$ROOT/slvs_phase/slvs_phase" && cat decode_layout.py parallel.py warmup.py |
            sha256sum | cut -c1-32)
kernel_hash=$(cd "$ROOT" && cat slvs_phase/slvs_phase/*kernels*.py slvs_sim/slvs_sim/*kernels*.py |
              sha256sum | cut -c1-32)
kernel_hash=$kernel_hash-$deps_hash
if [ "$(cat "$VENV/.slvs-kernels" 2>/dev/null)" != "$kernel_hash" ]; then
    if [ "$(cut -d- -f2 "$VENV/.slvs-kernels" 2>/dev/null)" != "$deps_hash" ]; then
        rm -f "$ROOT"/slvs_phase/slvs_phase/__pycache__/*kernels*.nb[ic] \
              "$ROOT"/slvs_sim/slvs_sim/__pycache__/*kernels*.nb[ic]
    fi
    say "compiling the numba kernels (decoder, feature extraction, renderer)"
    if ! bash -c "source '$ROOT/scripts/env.sh' >/dev/null && python -m slvs_phase.warmup"; then
        echo "bootstrap: compiling the numba kernels failed" >&2
        exit 1
    fi
    echo "$kernel_hash" > "$VENV/.slvs-kernels"
fi
say "ready"
