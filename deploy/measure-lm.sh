#!/bin/sh
# Wall time of one guess of case B, PSI+LM, through a coordinator with 1 and with 2 workers
# (1 slot, 1 thread each), submit to done, and whether the estimates are identical.
#
#   deploy/measure-lm.sh [REPEATS]     (after `cargo build --release`)
#
# Prints one line per run and the ratio of the medians. Loopback, no tokens, a fresh store
# in a temporary directory each time.
set -eu
repeats=${1:-1}
root=$(cd "$(dirname "$0")/.." && pwd)
bin=${FETALFARM_BIN:-$root/target/release}
tmp=$(mktemp -d)
pids=""
cleanup() {
    for p in $pids; do kill "$p" 2>/dev/null || true; done
    rm -rf "$tmp"
}
trap cleanup EXIT INT TERM

# The 9-point stencil, as in docs/FARM.md's figures (its Jacobians are 12 tasks; the default
# exact one is 3).
cat >"$tmp/job.toml" <<'TOML'
case = "B"
method = "psi+lm"
guesses = 1
seed = 1

[lm]
jacobian = "stencil9"
TOML

free_port() {
    python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'
}

# run WORKERS TAG: one coordinator, WORKERS workers, the job; prints the seconds.
run() {
    port=$(free_port)
    url="http://127.0.0.1:$port"
    "$bin/fetalfarm" serve --listen "127.0.0.1:$port" --db "$tmp/$2.db" 2>"$tmp/$2.coord.log" &
    coord=$!
    pids="$pids $coord"
    ws=""
    for k in $(seq "$1"); do
        "$bin/fetalfarm-worker" --coordinator "$url" --slots 1 --threads 1 --name "w$k" \
            2>"$tmp/$2.w$k.log" &
        ws="$ws $!"
        pids="$pids $!"
    done
    sleep 1
    t0=$(date +%s.%N)
    id=$("$bin/fetalfarm" submit --coordinator "$url" --job "$tmp/job.toml" --wait 2>"$tmp/$2.submit.log")
    t1=$(date +%s.%N)
    "$bin/fetalfarm" results --coordinator "$url" "$id" --out "$tmp/$2" >/dev/null 2>&1
    for p in $ws $coord; do kill "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done
    python3 -c "print(f'{$t1 - $t0:.2f}')"
}

one=""
two=""
for r in $(seq "$repeats"); do
    s1=$(run 1 "one$r")
    s2=$(run 2 "two$r")
    same=$(python3 - "$tmp/one$r/results.json" "$tmp/two$r/results.json" <<'PY'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:])
key = lambda r: (r["guess"], r["method"])
ra = sorted(a["runs"], key=key)
rb = sorted(b["runs"], key=key)
same = len(ra) == len(rb) and all(
    x["estimate"] == y["estimate"] and x["objective"] == y["objective"]
    and x["evaluations"] == y["evaluations"] for x, y in zip(ra, rb))
print("identical" if same else "DIFFERENT")
PY
)
    echo "run $r: 1 worker $s1 s, 2 workers $s2 s, ratio $(python3 -c "print(f'{$s2 / $s1:.3f}')"), estimates $same"
    one="$one $s1"
    two="$two $s2"
done
python3 - "$one" "$two" <<'PY'
import statistics, sys
one = [float(x) for x in sys.argv[1].split()]
two = [float(x) for x in sys.argv[2].split()]
m1, m2 = statistics.median(one), statistics.median(two)
print(f"median: 1 worker {m1:.2f} s, 2 workers {m2:.2f} s, ratio {m2 / m1:.3f}")
PY
