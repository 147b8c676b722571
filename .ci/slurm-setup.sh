#!/usr/bin/env bash
# A single-node Slurm cluster on localhost for the Slurm integration test
# (tests/cli/slurm.rs): installs Debian's slurm-wlm and munge, writes a munge key
# and a slurm.conf for this host, starts munged, slurmctld and slurmd, and waits
# until `sinfo` shows the node idle.
#
# Idempotent: a cluster this script started that is still up is left alone, and
# anything it started before is stopped and started again otherwise. It needs
# root (CI runs as root). Exit status 0 means the cluster is up; anything else
# means it is not, with the reason on stderr and in $STATE/why, and .ci/run then
# skips the test instead of failing the whole run.
set -uo pipefail

STATE=/var/spool/texpro-slurm
CONF=/etc/slurm/slurm.conf
MARK="# written by texpro-flow .ci/slurm-setup.sh"
WAIT_S=60

mkdir -p "$STATE"
rm -f "$STATE/why"

fail() {
    echo "slurm-setup: $*" >&2
    echo "$*" 2>/dev/null >"$STATE/why"
    exit 1
}

log() { echo "slurm-setup: $*" >&2; }

if [ "$(id -u)" != 0 ]; then
    fail "needs root to install and start Slurm (running as $(id -un))"
fi

# A cluster we started earlier and that still answers: nothing to do.
if [ -f "$CONF" ] && grep -qF "$MARK" "$CONF" && command -v sinfo >/dev/null &&
    timeout 10 sinfo -h -o %T 2>/dev/null | grep -qx idle; then
    log "cluster already up"
    exit 0
fi

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null ||
    ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
    log "installing slurm-wlm and munge"
    export DEBIAN_FRONTEND=noninteractive
    # Package scripts must not try to start services: this script does that.
    policy=/usr/sbin/policy-rc.d
    policy_ours=0
    if [ ! -e "$policy" ]; then
        printf '#!/bin/sh\nexit 101\n' >"$policy" && chmod +x "$policy" && policy_ours=1
    fi
    { timeout 600 apt-get update -q &&
        timeout 900 apt-get install -y -q --no-install-recommends slurm-wlm munge; } \
        >"$STATE/apt.log" 2>&1
    status=$?
    [ "$policy_ours" = 1 ] && rm -f "$policy"
    if [ "$status" != 0 ]; then
        tail -n 20 "$STATE/apt.log" >&2
        fail "apt-get install slurm-wlm munge failed (log: $STATE/apt.log)"
    fi
fi

if [ -f "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
    fail "$CONF exists and was not written by this script: refusing to replace a real cluster's configuration"
fi

# Stop what an earlier run of this script started (by pid file, nothing else).
for name in slurmd slurmctld; do
    pidfile="$STATE/$name.pid"
    if [ -f "$pidfile" ]; then
        pid=$(cat "$pidfile")
        if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
            kill "$pid" 2>/dev/null
            for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
        fi
        rm -f "$pidfile"
    fi
done

# munge: a key readable only by the munge user, then the daemon as that user.
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
if [ ! -s /etc/munge/munge.key ]; then
    if command -v mungekey >/dev/null; then
        mungekey --create --keyfile=/etc/munge/munge.key --force >/dev/null 2>&1 ||
            dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
    else
        dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
    fi
fi
if id munge >/dev/null 2>&1; then
    chown munge:munge /etc/munge /etc/munge/munge.key /var/lib/munge /var/log/munge /run/munge
fi
chmod 0700 /etc/munge /var/lib/munge /var/log/munge
chmod 0755 /run/munge
chmod 0400 /etc/munge/munge.key
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    if id munge >/dev/null 2>&1; then
        runuser -u munge -- munged >"$STATE/munged.out" 2>&1 ||
            munged --force >>"$STATE/munged.out" 2>&1
    else
        munged --force >"$STATE/munged.out" 2>&1
    fi
    for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
    munge -n 2>/dev/null | unmunge >/dev/null 2>&1 ||
        fail "munged does not answer ($(tail -n 3 "$STATE/munged.out" | tr '\n' ' '))"
fi

# slurm.conf: this host as controller and only compute node. The node's CPU
# count is the one this container may use (nproc), not the host's hardware, and
# config_overrides keeps slurmd from draining the node over the difference.
# Containers have no cgroup support: linuxproc tracks processes, no task plugin.
host=$(hostname -s 2>/dev/null || hostname)
cpus=$(nproc)
mem_mb=$(awk '/MemTotal/ { printf "%d", $2 / 1024 * 0.8 }' /proc/meminfo)
mkdir -p /etc/slurm "$STATE/ctld" "$STATE/d" "$STATE/log"
cat >"$CONF" <<EOF
$MARK
ClusterName=texpro
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SlurmdParameters=config_overrides
ReturnToService=2
MinJobAge=600
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/d
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=texpro Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
# Some installs read cgroup.conf even with linuxproc; an empty one is harmless.
[ -f /etc/slurm/cgroup.conf ] || echo "# no cgroups in containers" >/etc/slurm/cgroup.conf

# -c: a clean controller state, so jobs of an earlier cluster do not come back.
slurmctld -c >"$STATE/slurmctld.out" 2>&1 ||
    fail "slurmctld did not start: $(tail -n 5 "$STATE/slurmctld.out" "$STATE/log/slurmctld.log" 2>/dev/null | tr '\n' ' ')"
slurmd >"$STATE/slurmd.out" 2>&1 ||
    fail "slurmd did not start: $(tail -n 5 "$STATE/slurmd.out" "$STATE/log/slurmd.log" 2>/dev/null | tr '\n' ' ')"

for _ in $(seq $((WAIT_S * 2))); do
    state=$(timeout 10 sinfo -h -o %T 2>/dev/null | head -n 1)
    case "$state" in
    idle)
        log "cluster up: node $host, $cpus CPUs, partition texpro"
        exit 0
        ;;
    down* | drain* | fail*)
        # A node left down by an earlier cluster's state: bring it back.
        scontrol update nodename="$host" state=resume >/dev/null 2>&1
        ;;
    esac
    sleep 0.5
done
fail "node $host not idle after ${WAIT_S} s (state: ${state:-none}); logs in $STATE/log: $(tail -n 5 "$STATE/log/slurmd.log" 2>/dev/null | tr '\n' ' ')"
