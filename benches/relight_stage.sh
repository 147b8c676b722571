#!/usr/bin/env bash
# The `relight` stage alone, two binaries in turn on the same cache:
#
#     benches/relight_stage.sh OLD_BINARY NEW_BINARY [ROUNDS] [ITEMS]
#
# Runs the demo once with OLD to fill a scratch cache (every stage), then,
# ROUNDS times (default 3), re-runs only `relight` with each binary in
# turn (alternating which goes first): each run sets the stage's `background`
# to a value no run used before (0.8 minus 1e-4 per run, a change far below
# one 8-bit level), so the cache misses on `relight` only and the work is the
# same. Prints user+system CPU seconds and wall seconds of each run, their
# medians and the OLD/NEW ratios. CPU seconds are the figure to read on a
# shared machine: other load inflates wall time much more.
set -euo pipefail
old=$(realpath "$1")
new=$(realpath "$2")
rounds=${3:-3}
items=${4:-chair,table,lamp,bed}
root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
sets=(--set "workflow.cache=$work/cache" --set "workflow.out=$work/out")
"$old" run "$root/workflows/demo.toml" -q --items "$items" "${sets[@]}" >/dev/null
runs=0
one() { # binary label
    runs=$((runs + 1))
    local bg
    bg=$(awk -v k="$runs" 'BEGIN { printf "%.4f", 0.8 - 1e-4 * k }')
    # CPU of waited-for children, of this (sub)shell: the binary is its child.
    local me=$BASHPID t0 t1 c0 c1
    t0=$(date +%s.%N)
    c0=$(awk '{ print $16 + $17 }' "/proc/$me/stat")
    "$1" run "$root/workflows/demo.toml" -q --items "$items" "${sets[@]}" \
        --set "stage.relight.params.background=$bg" >/dev/null &
    wait $!
    c1=$(awk '{ print $16 + $17 }' "/proc/$me/stat")
    t1=$(date +%s.%N)
    awk -v l="$2" -v w="$(echo "$t1 - $t0" | bc)" -v c="$(echo "($c1 - $c0) / 100" | bc -l)" \
        'BEGIN { printf "%s %.2f %.2f\n", l, c, w }'
}
{
    for ((r = 0; r < rounds; r++)); do
        if ((r % 2 == 0)); then one "$old" old; one "$new" new; else one "$new" new; one "$old" old; fi
    done
} | tee "$work/times"
awk '
    { cpu[$1] = cpu[$1] " " $2; wall[$1] = wall[$1] " " $3 }
    function med(s,   a, n, i, j, t) {
        n = split(s, a, " ")
        for (i = 1; i <= n; i++) for (j = i + 1; j <= n; j++) if (a[j] < a[i]) { t = a[i]; a[i] = a[j]; a[j] = t }
        return n % 2 ? a[(n + 1) / 2] : (a[n / 2] + a[n / 2 + 1]) / 2
    }
    END {
        co = med(cpu["old"]); cn = med(cpu["new"]); wo = med(wall["old"]); wn = med(wall["new"])
        printf "relight stage, median of the rounds: cpu old %.2f s new %.2f s (%.1fx); wall old %.2f s new %.2f s (%.1fx)\n", co, cn, co / cn, wo, wn, wo / wn
    }' "$work/times"
echo "load average: $(cut -d' ' -f1-3 /proc/loadavg)"
