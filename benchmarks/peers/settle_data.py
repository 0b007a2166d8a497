"""The DEM settling column that ``cfddem bench dem`` and LIGGGHTS race on, as files.

    python benchmarks/peers/settle_data.py N PREFIX

writes PREFIX.csv (what ``cfddem bench dem --data`` reads) and PREFIX.data (a LIGGGHTS
granular data file) for the column of ``cfddem_jax.lab.bench.settle_column(N)``: equal spheres
d = 5 mm, rho = 2500 kg/m^3, on a cubic lattice with 0.05 mm gaps, seeded random velocities up
to 0.05 m/s per component, in a closed box 1.2 times the column's height. N is rounded up to
whole lattice layers. Prints the sphere count and the box.
"""

import sys

import numpy as np

from cfddem_jax.lab.bench import SETTLE_DENSITY, SETTLE_DIAMETER, settle_column, write_settle_csv


def write_liggghts_data(path, pos, vel, box):
    """LIGGGHTS' ``atom_style granular`` data file: id type diameter density x y z, then velocities."""
    n = len(pos)
    with open(path, "w") as f:
        f.write(f"cfddem-jax settling column, {n} spheres\n\n{n} atoms\n1 atom types\n\n")
        for axis, side in zip("xyz", box):
            f.write(f"0 {side:.7f} {axis}lo {axis}hi\n")
        f.write("\nAtoms\n\n")
        for i, p in enumerate(pos, 1):
            f.write(f"{i} 1 {SETTLE_DIAMETER} {SETTLE_DENSITY} {p[0]:.7f} {p[1]:.7f} {p[2]:.7f}\n")
        f.write("\nVelocities\n\n")
        for i, v in enumerate(vel, 1):
            f.write(f"{i} {v[0]:.7f} {v[1]:.7f} {v[2]:.7f} 0 0 0\n")


def main(argv):
    if len(argv) != 2 or not argv[0].isdigit():
        raise SystemExit("usage: python benchmarks/peers/settle_data.py N PREFIX")
    pos, vel, box = settle_column(int(argv[0]))
    write_settle_csv(argv[1] + ".csv", pos, vel, box)
    write_liggghts_data(argv[1] + ".data", pos, vel, box)
    print(len(pos), *(f"{s:.6f}" for s in box))


if __name__ == "__main__":
    main(sys.argv[1:])
