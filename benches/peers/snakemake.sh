#!/usr/bin/env bash
# Peer for benches/runner.sh: the same 1,000-item, 6-stage DAG as a Snakefile,
# timed the same way: (a) an up-to-date run, (b) a dry run, (c) the fresh run's
# overhead per job beyond the commands themselves (against xargs -P JOBS).
#
#   benches/peers/snakemake.sh [ITEMS] [JOBS]
#
# Installs snakemake into a venv under ${SNAKEMAKE_VENV:-/tmp/venv-snakemake}.
set -euo pipefail
items=${1:-1000}
jobs=${2:-2}
venv=${SNAKEMAKE_VENV:-/tmp/venv-snakemake}
if [ ! -x "$venv/bin/snakemake" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet snakemake
fi
snakemake="$venv/bin/snakemake"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"
cat > Snakefile <<SNAKE
ITEMS = [f"item{i}" for i in range($items)]
rule all:
    input: expand("out/{item}.6", item=ITEMS)
rule s1:
    output: "out/{item}.1"
    shell: "echo {wildcards.item} > {output}"
SNAKE
for s in 2 3 4 5 6; do
  printf 'rule s%d:\n    input: "out/{item}.%d"\n    output: "out/{item}.%d"\n    shell: "cat {input} > {output}"\n' "$s" $((s - 1)) "$s" >> Snakefile
done

now() { date +%s.%N; }
median() { sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}'; }

mkdir -p base
t0=$(now)
seq 0 $((items - 1)) | xargs -P "$jobs" -I{} sh -c 'sh -c "echo item{} > base/{}.1"; for s in 2 3 4 5 6; do sh -c "cat base/{}.$((s-1)) > base/{}.$s"; done'
t1=$(now)
baseline=$(echo "$t1 - $t0" | bc -l)

t0=$(now)
"$snakemake" --cores "$jobs" --quiet all > /dev/null 2>&1
t1=$(now)
fresh=$(echo "$t1 - $t0" | bc -l)
executions=$((items * 6))

cached=$(for _ in 1 2 3; do t0=$(now); "$snakemake" --cores "$jobs" --quiet all > /dev/null 2>&1; t1=$(now); echo "$t1 - $t0" | bc -l; done | median)
plan=$(for _ in 1 2 3; do t0=$(now); "$snakemake" --cores "$jobs" -n --quiet all > /dev/null 2>&1; t1=$(now); echo "$t1 - $t0" | bc -l; done | median)

printf 'snakemake %s: %d items x 6 rules = %d jobs, %d cores\n' "$("$snakemake" --version)" "$items" "$executions" "$jobs"
printf '  (a) up-to-date run:   %.3f s (median of 3)\n' "$cached"
printf '  (b) dry run:          %.3f s (median of 3)\n' "$plan"
printf '  fresh run:            %.2f s; the same commands alone (xargs -P%d): %.2f s\n' "$fresh" "$jobs" "$baseline"
printf '  (c) overhead per job: %.2f ms wall\n' "$(echo "($fresh - $baseline) * 1000 / $executions" | bc -l)"
