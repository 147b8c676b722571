#!/usr/bin/env bash
# Runs benches/runner.sh and benches/peers/snakemake.sh back to back on the
# same DAG (ITEMS items x 6 stages) and prints the ratios.
#   benches/compare_snakemake.sh [ITEMS] [JOBS]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
ours=$("$here/runner.sh" "$@")
theirs=$("$here/peers/snakemake.sh" "$@")
echo "$ours"
echo "$theirs"
num() { echo "$1" | grep "$2" | grep -oE '[0-9]+\.[0-9]+' | head -1; }
a1=$(num "$ours" '(a)'); a2=$(num "$theirs" '(a)')
b1=$(num "$ours" '(b)'); b2=$(num "$theirs" '(b)')
c1=$(num "$ours" '(c)'); c2=$(num "$theirs" '(c)')
printf 'ratios (snakemake / texpro-flow): cached run %.1fx, plan %.1fx, overhead per execution %.0fx\n' \
  "$(echo "$a2 / $a1" | bc -l)" "$(echo "$b2 / $b1" | bc -l)" "$(echo "$c2 / $c1" | bc -l)"
