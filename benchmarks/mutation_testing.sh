#!/usr/bin/env bash
# Mutation testing of returns.py and of Safe-PPOC's advantage and loss code with mutmut
# (configuration: [tool.mutmut] in pyproject.toml). Runs in a copy of the tracked tree, so the
# checkout is untouched; prints mutmut's summary and every surviving mutant's diff.
#   pip install mutmut && bash benchmarks/mutation_testing.sh      # about 8 minutes on 2 cores
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
git -C "$root" ls-files -z | (cd "$root" && xargs -0 cp --parents -t "$work")
cd "$work"
mutmut run --max-children "${MUTMUT_CHILDREN:-2}" \
  "safeoc.returns*" \
  "safeoc.deep.ppoc.xǁSafePPOCǁadvantages*" "safeoc.deep.ppoc.xǁSafePPOCǁat_arrival*" \
  "safeoc.deep.ppoc.xǁSafePPOCǁbatch*" "safeoc.deep.ppoc.xǁSafePPOCǁlosses*" \
  "safeoc.deep.ppoc.x_choice_normalised*" \
  "safeoc.deep.ppoc.x_clipped_loss*" "safeoc.deep.ppoc.x_surrogate*" \
  "safeoc.deep.ppoc.x_weighted_surrogate*" "safeoc.deep.ppoc.x_normalised*" \
  | tr '\r' '\n' > mutmut.log || true
grep -E "^. [0-9]+/[0-9]+" mutmut.log | tail -n 1
for name in $(grep "^🙁" mutmut.log | awk '{print $2}'); do
  echo "survived: $name"
  mutmut show "$name" | grep -E '^[-+] ' || true
done
