#!/usr/bin/env bash
# Run the pytest suite one test file per process: `tools/run_tests.sh PYTHON "PYTEST_ARGS" PATH...`.
#
# Why not one pytest process: Taichi 1.7.4 corrupts its heap after a process has built and freed many field
# trees (simulators); the whole suite in one process segfaulted in a late test file, and a long evaluation
# in one process died the same way. A process per file keeps each one's count small, and a crash costs
# that file only, which is then reported by name. Exits non-zero when any file fails.
set -u
python="$1"; eval "args=($2)"; shift 2  # PYTEST_ARGS as the shell would split it (quotes kept: -m 'not slow')
files=()
for p in "$@"; do
  if [ -d "$p" ]; then
    while IFS= read -r f; do files+=("$f"); done < <(find "$p" -name 'test_*.py' | sort)
  else
    files+=("$p")
  fi
done
failed=()
times=()
start=$(date +%s)
for f in "${files[@]}"; do
  t0=$(date +%s)
  "$python" -m pytest -q "${args[@]}" "$f"
  rc=$?
  times+=("$(( $(date +%s) - t0 )) s  $f")
  if [ "$rc" -ne 0 ] && [ "$rc" -ne 5 ]; then  # 5: no test selected in this file (e.g. by -k)
    failed+=("$f (exit $rc)")
  fi
done
echo "== ${#files[@]} test files in $(( $(date +%s) - start )) s; ${#failed[@]} failed; the slowest:"
printf '%s\n' "${times[@]}" | sort -rn | head -8 | sed 's/^/   /'
for f in "${failed[@]}"; do echo "FAILED: $f"; done
[ "${#failed[@]}" -eq 0 ]
