#!/usr/bin/env bash
# Runner benchmark (issue 2): a 1,000-item manifest through 6 `command` stages.
# Prints (a) the fully cached `run`, (b) `plan`, both medians of 5, and (c) the
# fresh run's overhead per stage execution beyond the commands themselves,
# measured against the same 6,000 commands run by `xargs -P JOBS`.
#
#   benches/runner.sh [ITEMS] [JOBS]        (defaults: 1000 items, 2 jobs)
#
# Peer: benches/peers/snakemake.sh builds the same DAG as a Snakefile.
set -euo pipefail
items=${1:-1000}
jobs=${2:-2}
root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --quiet --manifest-path "$root/Cargo.toml"
target=$(cargo metadata --format-version 1 --no-deps --manifest-path "$root/Cargo.toml" | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
bin=$target/release/texpro-flow
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"
for i in $(seq 0 $((items - 1))); do echo "{\"id\": \"item$i\"}"; done > items.jsonl
{
  printf '[workflow]\nname = "bench"\ncache = "cache"\n\n[dataset]\nkind = "manifest"\npath = "items.jsonl"\n\n'
  printf '[stage.s1]\nkind = "command"\nparams = { argv = ["sh", "-c", "echo {item.id} > {output.r}"], outputs = ["r"] }\n\n'
  for s in 2 3 4 5 6; do
    printf '[stage.s%d]\nkind = "command"\ninputs = { x = "s%d.r" }\nparams = { argv = ["sh", "-c", "cat {input.x} > {output.r}"], outputs = ["r"] }\n\n' "$s" $((s - 1))
  done
} > wf.toml

now() { date +%s.%N; }
median() { sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}'; }

# Baseline: the same 6,000 commands, without the runner.
mkdir -p base
t0=$(now)
seq 0 $((items - 1)) | xargs -P "$jobs" -I{} sh -c 'sh -c "echo item{} > base/{}.1"; for s in 2 3 4 5 6; do sh -c "cat base/{}.$((s-1)) > base/{}.$s"; done'
t1=$(now)
baseline=$(echo "$t1 - $t0" | bc -l)

t0=$(now)
"$bin" run wf.toml -q -j "$jobs" > /dev/null
t1=$(now)
fresh=$(echo "$t1 - $t0" | bc -l)
executions=$((items * 6))

cached=$(for _ in 1 2 3 4 5; do t0=$(now); "$bin" run wf.toml -q -j "$jobs" > /dev/null; t1=$(now); echo "$t1 - $t0" | bc -l; done | median)
plan=$(for _ in 1 2 3 4 5; do t0=$(now); "$bin" plan wf.toml > /dev/null; t1=$(now); echo "$t1 - $t0" | bc -l; done | median)

printf 'texpro-flow: %d items x 6 stages = %d executions, %d jobs\n' "$items" "$executions" "$jobs"
printf '  (a) fully cached run: %.3f s (median of 5)\n' "$cached"
printf '  (b) plan:             %.3f s (median of 5)\n' "$plan"
printf '  fresh run:            %.2f s; the same commands alone (xargs -P%d): %.2f s\n' "$fresh" "$jobs" "$baseline"
printf '  (c) overhead per stage execution: %.2f ms wall (x%d jobs = %.2f ms of a core)\n' \
  "$(echo "($fresh - $baseline) * 1000 / $executions" | bc -l)" "$jobs" \
  "$(echo "($fresh - $baseline) * 1000 * $jobs / $executions" | bc -l)"
