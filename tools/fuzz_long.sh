#!/usr/bin/env bash
# The long fuzz run (docs/reliability.md): every hypothesis test of the fuzz files named (all
# of them by default) in turn under the `long` profile, one log per test in fuzz_long/ with
# hypothesis's statistics (the examples it ran) and pytest's durations. From the repository
# root, in the project's environment:
#   nohup nice -n 10 bash tools/fuzz_long.sh > fuzz_long.log 2>&1 &
#   bash tools/fuzz_long.sh text images          # only tests/test_fuzz_text.py and _images.py
set -u
names=("$@")
[ ${#names[@]} -eq 0 ] && names=(text results datasets weights stores cli images models)
mkdir -p fuzz_long
for name in "${names[@]}"; do
  for test in $(python -m pytest -o addopts="" "tests/test_fuzz_${name}.py" --collect-only -q -p no:cacheprovider 2>/dev/null \
                | grep '::' | grep -v '\['); do
    log="fuzz_long/${test##*::}.log"
    echo "== ${test} $(date -u +%H:%M:%S)"
    IMPCLI_FUZZ_PROFILE=long OMP_NUM_THREADS=1 python -m pytest "${test}" -p no:cacheprovider -p no:warnings \
      --hypothesis-show-statistics --durations=0 -rA > "${log}" 2>&1
    echo "   exit $? $(date -u +%H:%M:%S)"
  done
done
