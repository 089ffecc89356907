#!/usr/bin/env bash
# The long fuzz run (docs/reliability.md): every fuzz file in turn under the `long` hypothesis
# profile, one log per file with hypothesis's statistics (examples run per test) and pytest's
# durations. Run from the repository root, in the project's environment:
#   nohup nice -n 10 bash tools/fuzz_long.sh > fuzz_long.log 2>&1 &
set -u
mkdir -p fuzz_long
for name in text results datasets weights stores cli images models; do
  echo "== tests/test_fuzz_${name}.py $(date -u +%H:%M:%S)"
  IMPCLI_FUZZ_PROFILE=long OMP_NUM_THREADS=1 python -m pytest "tests/test_fuzz_${name}.py" -p no:cacheprovider \
    -p no:warnings --hypothesis-show-statistics --durations=0 -rA > "fuzz_long/${name}.log" 2>&1
  echo "   exit $? $(date -u +%H:%M:%S)"
done
