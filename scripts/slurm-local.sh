#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for running sharded stages as array jobs
# (README, Scale: sharded stages) and for the suite's Slurm test.
#
#   scripts/slurm-local.sh start    install slurm-wlm and munge if missing, start munged,
#                                   slurmctld and slurmd; print the SLURM_CONF to export
#   scripts/slurm-local.sh stop     stop the three daemons
#   scripts/slurm-local.sh env      print `export SLURM_CONF=…` (the cluster must be started)
#
# Everything lives in one private folder (ISOPIPE_SLURM_DIR, default /var/tmp/isopipe-slurm):
# its own slurm.conf, munge key and socket, spool and logs, so that a system Slurm or munge
# configuration is never touched. Client commands (sbatch, squeue, …) find the cluster through
# SLURM_CONF. Needs root (or passwordless sudo) to install the packages and run slurmd.
# Exit status: 0 started (or already running), 3 the packages cannot be installed or the
# daemons cannot start (the message says why), other values for usage errors.
set -euo pipefail

DIR="${ISOPIPE_SLURM_DIR:-/var/tmp/isopipe-slurm}"
CTLD_PORT="${ISOPIPE_SLURMCTLD_PORT:-6817}"
SLURMD_PORT="${ISOPIPE_SLURMD_PORT:-6818}"
CONF="$DIR/slurm.conf"
SOCKET="$DIR/munge/munge.socket"

cannot() {
    echo "slurm-local: $*" >&2
    exit 3
}

as_root() {
    if [ "$(id -u)" -eq 0 ]; then
        "$@"
    elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
        sudo -n "$@"
    else
        return 1
    fi
}

install_packages() {
    local missing=()
    for cmd in slurmctld slurmd sbatch munged; do
        command -v "$cmd" >/dev/null || PATH="$PATH:/usr/sbin" command -v "$cmd" >/dev/null || missing+=("$cmd")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    echo "slurm-local: installing slurm-wlm munge (missing: ${missing[*]})" >&2
    command -v apt-get >/dev/null || cannot "no apt-get to install slurm-wlm and munge"
    as_root true || cannot "installing slurm-wlm and munge needs root or passwordless sudo"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq >&2 || cannot "apt-get update failed"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >&2 \
        || cannot "apt-get install slurm-wlm munge failed"
}

running() {
    [ -f "$CONF" ] && SLURM_CONF="$CONF" timeout 5 scontrol ping 2>/dev/null | grep -q "UP" \
        && SLURM_CONF="$CONF" timeout 5 sinfo -h -o %T 2>/dev/null | grep -Eq "idle|mix|alloc"
}

write_config() {
    local node
    # slurmd -C describes this host as Slurm sees it (CPUs, sockets, memory).
    node="$(/usr/sbin/slurmd -C | head -n 1)"
    case "$node" in
        NodeName=*) ;;
        *) cannot "slurmd -C did not describe this host: $node" ;;
    esac
    local host="${node#NodeName=}"
    host="${host%% *}"
    as_root mkdir -p "$DIR/munge" "$DIR/spool/ctld" "$DIR/spool/d" "$DIR/log"
    as_root chmod 0755 "$DIR" "$DIR/munge"
    if [ ! -s "$DIR/munge/munge.key" ]; then
        as_root dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
    fi
    as_root chmod 0400 "$DIR/munge/munge.key"
    as_root tee "$CONF" >/dev/null <<EOF
# Written by isopipe's scripts/slurm-local.sh: a one-node cluster on $host.
ClusterName=isopipe-local
SlurmctldHost=$host
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$SOCKET
StateSaveLocation=$DIR/spool/ctld
SlurmdSpoolDir=$DIR/spool/d
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
# No cgroups in a container: plain process tracking, no task affinity, no accounting.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=1
MinJobAge=30
InactiveLimit=0
KillWait=5
$node
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
}

start() {
    install_packages
    if running; then
        echo "slurm-local: already running ($CONF)" >&2
        echo "export SLURM_CONF=$CONF"
        return 0
    fi
    as_root true || cannot "starting slurmd needs root or passwordless sudo"
    stop_daemons quietly
    write_config
    as_root /usr/sbin/munged --force --socket="$SOCKET" --key-file="$DIR/munge/munge.key" \
        --pid-file="$DIR/munge/munged.pid" --log-file="$DIR/log/munged.log" --seed-file="$DIR/munge/munged.seed" \
        || cannot "munged did not start (see $DIR/log/munged.log)"
    as_root env SLURM_CONF="$CONF" /usr/sbin/slurmctld -f "$CONF" \
        || cannot "slurmctld did not start (see $DIR/log/slurmctld.log)"
    as_root env SLURM_CONF="$CONF" /usr/sbin/slurmd -f "$CONF" \
        || cannot "slurmd did not start (see $DIR/log/slurmd.log)"
    for _ in $(seq 1 60); do
        if running; then
            echo "slurm-local: one-node cluster up ($CONF)" >&2
            echo "export SLURM_CONF=$CONF"
            return 0
        fi
        sleep 0.5
    done
    echo "--- slurmctld.log" >&2
    tail -n 20 "$DIR/log/slurmctld.log" >&2 || true
    echo "--- slurmd.log" >&2
    tail -n 20 "$DIR/log/slurmd.log" >&2 || true
    cannot "the node did not become idle within 30 s"
}

stop_daemons() {
    local pidfile pid
    for pidfile in "$DIR/slurmd.pid" "$DIR/slurmctld.pid" "$DIR/munge/munged.pid"; do
        [ -f "$pidfile" ] || continue
        pid="$(cat "$pidfile" 2>/dev/null || true)"
        if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
            as_root kill "$pid" || true
            for _ in $(seq 1 20); do
                kill -0 "$pid" 2>/dev/null || break
                sleep 0.25
            done
        fi
        as_root rm -f "$pidfile"
    done
    [ "${1:-}" = quietly ] || echo "slurm-local: stopped" >&2
}

case "${1:-start}" in
    start) start ;;
    stop) stop_daemons ;;
    env)
        running || cannot "not running: scripts/slurm-local.sh start"
        echo "export SLURM_CONF=$CONF"
        ;;
    *)
        echo "usage: $0 [start|stop|env]" >&2
        exit 2
        ;;
esac
