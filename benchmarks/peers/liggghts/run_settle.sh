#!/usr/bin/env bash
# LIGGGHTS (Debian package liggghts) on the settling column of in.settle.
# Usage: run_settle.sh [N=20000] [STEPS=2000] [RANKS=1] [WINDOW=2000]; prints particle-steps per
# second over the run (the sum of the loop times), in each window of WINDOW steps, and the wall time
# of the liggghts process (or of mpirun with its ranks).
set -euo pipefail
n=${1:-20000}
steps=${2:-2000}
ranks=${3:-1}
window=${4:-2000}
[ "$window" -le "$steps" ] || window=$steps
here=$(cd "$(dirname "$0")" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
command -v liggghts >/dev/null || { echo "run_settle.sh: liggghts not found (apt-get install liggghts)" >&2; exit 1; }
python3 "$here/../settle_data.py" "$n" "$work/settle" >/dev/null
cd "$work"
if [ "$ranks" = 1 ]; then cmd=(liggghts); else cmd=(mpirun --allow-run-as-root -np "$ranks" liggghts); fi
start=$(date +%s.%N)
"${cmd[@]}" -in "$here/in.settle" -var data settle.data -var steps "$steps" -var window "$window" -log none >out.txt 2>&1
wall=$(python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.2f}')" "$start" "$(date +%s.%N)")
echo "process wall $wall s (start-up, reading the data and the loop)"
python3 - "$(grep 'Loop time' out.txt)" <<'PY'
import re, sys
runs = re.findall(r"Loop time of ([0-9.e+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", sys.argv[1])
t = sum(float(r[0]) for r in runs)
steps = sum(int(r[2]) for r in runs)
procs, atoms = runs[0][1], int(runs[0][3])
rate = atoms * steps / t
print(f"LIGGGHTS settle: {atoms} spheres, {steps} steps, {procs} ranks, {t:.2f} s, {rate:.3g} particle-steps/s")
print(f"windows of {runs[0][2]} steps: " + " ".join(f"{atoms * int(r[2]) / float(r[0]):.3g}" for r in runs))
PY
