#!/usr/bin/env bash
# A real one-node SLURM cluster on this machine, for the tests and CI (Slurm 22.05 and munge 0.5 from Debian's
# slurm-wlm and munge packages, which scripts/setup.sh installs). Everything but the munge key lives in one
# state directory: the conf, the controller's state, slurmd's spool, the pid and log files, munged's socket,
# the job completion log.
#
#   scripts/slurm_cluster.sh start    # as root; a no-op when the cluster already answers
#   export SLURM_CONF=/tmp/lerobot_tfd_slurm/slurm.conf   # start prints this line
#   scripts/slurm_cluster.sh status   # exit 0 iff the controller answers and the node is up
#   scripts/slurm_cluster.sh stop     # kills slurmd, slurmctld and munged by their pid files
#
# SLURM_STATE_DIR picks the directory (default /tmp/lerobot_tfd_slurm); SLURM_START_TIMEOUT_S (default 60)
# bounds the wait for the node to come up idle.
#
# Accounting: without slurmdbd (a database daemon) Slurm 22.05 has no job accounting (accounting_storage/none;
# the filetxt accounting plugin is gone since 15.08), so a plain `sacct` answers "Slurm accounting storage is
# disabled". The conf turns on the job completion log (jobcomp/filetxt), which `sacct --completion` reads, and
# `bin/sacct` in the state directory answers submitit's `sacct -o JobID,State,NodeList --parsable2 -j ...`
# from `squeue` (pending and running jobs) and that log (finished ones). `start` prints the PATH line that puts
# it first.
set -euo pipefail

DIR="${SLURM_STATE_DIR:-/tmp/lerobot_tfd_slurm}"
CONF="$DIR/slurm.conf"
MUNGE_SOCKET="$DIR/munge/munge.socket.2"
HOST=$(hostname -s)
TIMEOUT_S="${SLURM_START_TIMEOUT_S:-60}"

log() { printf '\033[1m[slurm]\033[0m %s\n' "$*"; }
# One start or stop at a time (two test workers may both find no cluster and start one).
lock() {
    mkdir -p "$(dirname "$DIR")"
    exec 9>"$DIR.lock"
    flock -w 120 9 || die "another scripts/slurm_cluster.sh holds $DIR.lock since over 120 s"
}
die() { echo "[slurm] error: $*" >&2; exit 1; }

# alive PIDFILE: the process named in PIDFILE runs.
alive() { [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

# node_state: the node's state as sinfo prints it (idle, mixed, allocated, down*, drained, ...), or nothing when
# the controller does not answer.
node_state() { SLURM_CONF="$CONF" timeout 10 sinfo -h -n "$HOST" -o %T 2>/dev/null | head -n1; }

answers() {
    [ -f "$CONF" ] || return 1
    case "$(node_state)" in
        idle|mixed|allocated|completing) return 0 ;;
        *) return 1 ;;
    esac
}

print_env() {
    echo "export SLURM_CONF=$CONF"
    echo "export PATH=$DIR/bin:\$PATH   # bin/sacct: sacct for submitit without slurmdbd (see the script's header)"
}

write_conf() {
    local cpus mem_mb
    cpus=$(nproc)
    # RealMemory must not exceed what slurmd finds or the node drains ("Low RealMemory"): MemTotal less 10 %.
    mem_mb=$(awk '/^MemTotal:/ {printf "%d", $2 / 1024 * 0.9}' /proc/meminfo)
    cat > "$CONF" <<EOF
# Written by scripts/slurm_cluster.sh: a one-node cluster for lerobot_tfd's tests.
ClusterName=lerobot-tfd
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
# cred_expire: also how long a requeued job waits before it may start again (default 120 s)
AuthInfo=socket=$MUNGE_SOCKET,cred_expire=10
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
MpiDefault=none
SwitchType=switch/none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
JobRequeue=1
# No slurmdbd: no accounting; finished jobs go to the completion log (sacct --completion, bin/sacct).
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/filetxt
JobCompLoc=$DIR/jobcomp.log
# A down node is noticed within seconds; finished jobs stay in squeue for MinJobAge seconds.
SlurmdTimeout=10
MinJobAge=120
KillWait=2
InactiveLimit=0
NodeName=$HOST CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
}

# bin/sacct: the real sacct when it answers (a cluster with slurmdbd), else the same columns from squeue and
# the completion log. Only what submitit asks for: -o/--format, --parsable2/-P, -j/--jobs (repeatable,
# comma-separated); fields JobID, State, NodeList, JobName, ExitCode.
write_sacct_shim() {
    mkdir -p "$DIR/bin"
    cat > "$DIR/bin/sacct" <<'EOF'
#!/usr/bin/env python3
"""sacct without slurmdbd (scripts/slurm_cluster.sh): squeue for live jobs, the jobcomp/filetxt log for the rest."""

import os
import re
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def real_sacct():
    path = [p for p in os.environ.get("PATH", "").split(os.pathsep) if os.path.abspath(p or ".") != HERE]
    for p in path:
        exe = os.path.join(p, "sacct")
        if os.access(exe, os.X_OK):
            return exe
    return None


def main(argv):
    exe = real_sacct()
    if exe is not None:
        probe = subprocess.run([exe, *argv], capture_output=True, text=True)
        if probe.returncode == 0 and "accounting storage is disabled" not in probe.stderr:
            sys.stdout.write(probe.stdout)
            sys.stderr.write(probe.stderr)
            return 0
    fields, jobs, it = ["JobID", "JobName", "State", "ExitCode"], set(), iter(argv)
    for arg in it:
        key, _, value = arg.partition("=")
        if key in ("-o", "--format"):
            fields = (value or next(it)).split(",")
        elif key in ("-j", "--jobs"):
            jobs.update((value or next(it)).split(","))
        elif arg.startswith("-o") and len(arg) > 2:
            fields = arg[2:].split(",")
        elif arg.startswith("-j") and len(arg) > 2:
            jobs.update(arg[2:].split(","))
    rows = {}
    conf = os.environ.get("SLURM_CONF", "/etc/slurm/slurm.conf")
    log = None
    if os.path.exists(conf):
        for line in open(conf):
            m = re.match(r"\s*JobCompLoc\s*=\s*(\S+)", line)
            if m:
                log = m.group(1)
    if log and os.path.exists(log):
        for line in open(log):
            rec = dict(kv.split("=", 1) for kv in line.split() if "=" in kv)
            jid = rec.get("JobId", "")
            array_job, array_task = rec.get("ArrayJobId", "0"), rec.get("ArrayTaskId", "4294967294")
            if array_job not in ("", "0") and array_task.isdigit() and int(array_task) < 4294967294:
                jid = f"{array_job}_{array_task}"
            state = rec.get("JobState", "UNKNOWN")
            exit_code = rec.get("ExitCode", "0:0")
            rows[jid] = {"JobID": jid, "JobName": rec.get("Name", ""), "State": state,
                         "NodeList": rec.get("NodeList", ""), "ExitCode": exit_code,
                         "_base": jid.split("_")[0], "_alias": rec.get("JobId", "")}
    out = subprocess.run(["squeue", "-h", "-a", "-r", "-t", "all", "-o", "%i|%j|%T|%N|%A"],
                         capture_output=True, text=True)
    for line in out.stdout.splitlines():
        jid, name, state, nodes, raw = (line.split("|") + [""] * 5)[:5]
        row = rows.setdefault(jid, {"JobID": jid, "JobName": name, "ExitCode": "0:0"})
        row.update(State=state, NodeList=nodes, _base=jid.split("_")[0], _alias=raw)
    print("|".join(fields))
    for row in rows.values():
        if jobs and not ({row["_base"], row["JobID"], row["_alias"]} & jobs):
            continue
        print("|".join(row.get(f, "") for f in fields))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
EOF
    chmod +x "$DIR/bin/sacct"
}

start_munged() {
    local key=/etc/munge/munge.key
    if [ ! -s "$key" ]; then
        mkdir -p /etc/munge && chmod 0700 /etc/munge
        if command -v mungekey >/dev/null; then
            mungekey --create --keyfile="$key"
        else
            dd if=/dev/urandom of="$key" bs=1 count=1024 status=none
        fi
        chmod 0400 "$key"
        log "created the munge key $key"
    fi
    alive "$DIR/munge/munged.pid" && return 0
    mkdir -p "$DIR/munge" && chmod 0700 "$DIR/munge"
    # --force: munged refuses to run as root (or with /tmp above its socket) without it.
    munged --force --key-file="$key" --socket="$MUNGE_SOCKET" --pid-file="$DIR/munge/munged.pid" \
        --log-file="$DIR/munge/munged.log" --seed-file="$DIR/munge/munged.seed" \
        </dev/null >"$DIR/munge/munged.out" 2>&1 9>&- \
        || die "munged did not start: $(cat "$DIR/munge/munged.out"); see $DIR/munge/munged.log"
}

start() {
    lock
    if answers; then
        log "already running (node $HOST: $(node_state))"
        print_env
        return 0
    fi
    [ "$(id -u)" -eq 0 ] || die "start needs root (slurmd runs jobs as their users; SlurmUser=root)"
    for exe in munged slurmctld slurmd sinfo; do
        command -v "$exe" >/dev/null || die "$exe is missing: apt-get install slurm-wlm munge (scripts/setup.sh does)"
    done
    mkdir -p "$DIR/state" "$DIR/spool"
    write_conf
    write_sacct_shim
    start_munged
    # The daemons get neither the lock (fd 9) nor the caller's stdout: a caller that reads it would wait forever.
    local daemon
    for daemon in slurmctld slurmd; do
        alive "$DIR/$daemon.pid" && continue
        "$daemon" -f "$CONF" </dev/null >"$DIR/$daemon.out" 2>&1 9>&- \
            || die "$daemon did not start: $(cat "$DIR/$daemon.out"); see $DIR/$daemon.log"
    done
    local waited=0 state
    until answers; do
        if [ "$waited" -ge "$TIMEOUT_S" ]; then
            state=$(node_state)
            die "the node $HOST is not idle after ${TIMEOUT_S} s (state: ${state:-no answer from slurmctld});" \
                "see $DIR/slurmctld.log and $DIR/slurmd.log"
        fi
        # A node left down by an earlier run comes back at once (ReturnToService=2 does it when slurmd registers).
        case "$(node_state)" in
            down*|drain*) SLURM_CONF="$CONF" scontrol update nodename="$HOST" state=resume 2>/dev/null || true ;;
        esac
        sleep 1
        waited=$((waited + 1))
    done
    log "running: node $HOST ($(nproc) CPUs) idle in partition debug after ${waited} s; state in $DIR"
    print_env
}

stop() {
    local name pidfile pid i
    lock
    for name in slurmd slurmctld munge/munged; do
        pidfile="$DIR/$name.pid"
        alive "$pidfile" || continue
        pid=$(cat "$pidfile")
        kill "$pid"
        for i in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
        if kill -0 "$pid" 2>/dev/null; then
            kill -9 "$pid"
        fi
        log "stopped ${name#munge/} (pid $pid)"
    done
}

status() {
    if answers; then
        log "running: node $HOST $(node_state); SLURM_CONF=$CONF"
        return 0
    fi
    log "not answering (SLURM_CONF=$CONF${DIR:+; state ${DIR}})"
    return 1
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    *) echo "usage: $0 {start|stop|status}" >&2; exit 2 ;;
esac
