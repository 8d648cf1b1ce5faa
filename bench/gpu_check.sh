#!/usr/bin/env bash
# The GPU check (bench/gpu_check.py) on a machine that has Python 3 and PyTorch but not this project's venv:
# installs the wheels carried in a folder (Taichi, dill, geomloss, pytest, ...: whatever the machine lacks) into a
# private site folder, puts it and the repository on PYTHONPATH, and runs every stage under its deadline.
#
#   DCUBED_WHEELS=.whl bash bench/gpu_check.sh OUT_DIR [--arch cuda] [gpu_check.py options...]
#   bash bench/gpu_check.sh --wheels .whl OUT_DIR ...        # the same
#   bash bench/gpu_check.sh OUT_DIR --arch cpu --tiny        # the CPU dry run (test/test_gpu_check.py)
#   bash bench/gpu_check.sh --fetch-wheels .whl              # on a machine with the package index: the wheels a
#                                                            # Python 3.12 x86-64 GPU machine without them needs
#
# PYTHON (default python3) is the interpreter; DCUBED_SITE (default /tmp/dcubed-gpu-site) the install folder.
# GPU_CHECK_TOTAL_S (default 540) counts from this script's start, the wheel install included; the stages get what
# is left, and `timeout` caps the whole run 40 s past it whatever happens inside.
set -u
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
# Taichi and what it and the stages import, for CPython 3.12 on x86-64 Linux (no numpy, no torch: the GPU
# machine's own go with its PyTorch)
FETCH="taichi==1.7.4 dill==0.4.1 colorama geomloss==0.3.1 pyyaml pytest pluggy iniconfig packaging"
if [ "${1:-}" = "--fetch-wheels" ]; then
    [ $# -eq 2 ] || { echo "usage: $0 --fetch-wheels DIR" >&2; exit 2; }
    exec "$PYTHON" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
        --platform manylinux_2_27_x86_64 --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
        -d "$2" $FETCH
fi
WHEELS=${DCUBED_WHEELS:-}
if [ "${1:-}" = "--wheels" ]; then WHEELS=$2; shift 2; fi
if [ $# -lt 1 ]; then echo "usage: [DCUBED_WHEELS=DIR] $0 [--wheels DIR] OUT_DIR [gpu_check.py options]" >&2; exit 2; fi
OUT=$1; shift
mkdir -p "$OUT/logs"
SITE=${DCUBED_SITE:-/tmp/dcubed-gpu-site}
if [ -n "$WHEELS" ]; then
    shopt -s nullglob
    whls=("$WHEELS"/*.whl)
    if [ ${#whls[@]} -eq 0 ]; then echo "gpu_check: no .whl files in $WHEELS" >&2; exit 2; fi
    mkdir -p "$SITE"
    echo "gpu_check: installing ${#whls[@]} wheel(s) from $WHEELS into $SITE"
    if ! "$PYTHON" -m pip install -q --no-index --no-deps --disable-pip-version-check --target "$SITE" \
            --upgrade "${whls[@]}" >"$OUT/logs/wheels.log" 2>&1; then
        # no pip, or pip refused: a wheel is a zip archive, unpacked into a --target folder it works the same
        echo "gpu_check: pip failed (logs/wheels.log); unpacking the wheels instead" | tee -a "$OUT/logs/wheels.log"
        "$PYTHON" - "$SITE" "${whls[@]}" <<'PY' >>"$OUT/logs/wheels.log" 2>&1 || exit 3
import sys, zipfile
for w in sys.argv[2:]:
    zipfile.ZipFile(w).extractall(sys.argv[1])
    print("unpacked", w)
PY
    fi
    export PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
TOTAL=${GPU_CHECK_TOTAL_S:-540}
LEFT=$(( ${TOTAL%.*} - SECONDS ))
exec timeout -k 10 $(( LEFT + 40 )) "$PYTHON" bench/gpu_check.py "$OUT" --total-s "$LEFT" "$@"
