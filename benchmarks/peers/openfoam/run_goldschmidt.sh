#!/usr/bin/env bash
# OpenFOAM's DPMFoam tutorial "Goldschmidt" (Debian packages openfoam and openfoam-examples), the
# problem of cfddem bench goldschmidt: 24,750 spheres of 2.5 mm in a 15 x 150 x 450 mm column of air
# entering at 1.875 m/s, 2 x 30 x 90 cells, fluid step 2e-5 s. The tutorial is copied to a temporary
# folder and run to END_TIME. Usage: run_goldschmidt.sh [END_TIME=0.004] [EVERY=0] [RANKS=1]
# RANKS > 1: the mesh cut into RANKS slabs along y (decomposePar, the tutorial's own method with its
# count changed; 30 cells across, so RANKS must divide 30) and run with mpirun -np RANKS. The wall
# time is DPMFoam's alone in both cases (not blockMesh's or decomposePar's).
# Prints wall seconds per simulated second; with EVERY > 0 also "t vz" lines every EVERY fluid steps
# (the cloud's mass-weighted mean vertical velocity, from DPMFoam's log: compare the physics).
set -euo pipefail
end=${1:-0.004}
every=${2:-0}
ranks=${3:-1}
[ $((30 % ranks)) = 0 ] || { echo "run_goldschmidt.sh: RANKS = $ranks must divide the 30 cells along y" >&2; exit 1; }
tutorial=$(dpkg -L openfoam-examples 2>/dev/null | grep "lagrangian/DPMFoam/Goldschmidt$" || true)
[ -n "$tutorial" ] || { echo "run_goldschmidt.sh: apt-get install openfoam openfoam-examples" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cp -r "$tutorial/." "$work"
cd "$work"
[ -f constant/kinematicCloudPositions.gz ] && gunzip -f constant/kinematicCloudPositions.gz
sed -i "s/^endTime .*/endTime         $end;/; s/^writeInterval .*/writeInterval   1000;/" system/controlDict
set +u
# shellcheck disable=SC1090
source "$(dpkg -L openfoam | grep "openfoam/etc/bashrc$")" >/dev/null 2>&1 || true
set -u
blockMesh >log.blockMesh 2>&1
if [ "$ranks" = 1 ]; then
    cmd=(DPMFoam)
else
    sed -i "s/^numberOfSubdomains .*/numberOfSubdomains $ranks;/; s/^\( *n *\)(.*);/\1(1 $ranks 1);/" system/decomposeParDict
    decomposePar >log.decomposePar 2>&1
    cmd=(mpirun --allow-run-as-root -np "$ranks" DPMFoam -parallel)
fi
start=$(date +%s.%N)
"${cmd[@]}" >log.DPMFoam 2>&1
stop=$(date +%s.%N)
python3 - "$start" "$stop" "$end" "$every" <<'PY'
import re, sys
start, stop, end, every = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
log = open("log.DPMFoam").read()
steps = len(re.findall(r"^Time = ", log, flags=re.M))
parcels = int(re.findall(r"Current number of parcels\s*=\s*(\d+)", log)[-1])
wall = stop - start
print(f"DPMFoam Goldschmidt: {parcels} parcels, {steps} fluid steps, {wall:.1f} s wall, {wall / end:.0f} wall-s per "
      f"simulated s, {parcels * steps / wall:.3g} particle-fluid-steps/s")
if every:
    for k, block in enumerate(re.split(r"\nTime = ", log)[1:], 1):
        mass = re.search(r"Current mass in system\s*=\s*([0-9.e+-]+)", block)
        momentum = re.search(r"Linear momentum\s*=\s*\(([^)]*)\)", block)
        if k % every == 0 and mass and momentum:
            print(f"{float(block.split(chr(10), 1)[0]):.5f} {float(momentum.group(1).split()[2]) / float(mass.group(1)):+.5f}")
PY
