"""Whether LIGGGHTS 3.8's mesh walls keep to the group of their fix wall/gran
(docs/explanation/validation.md, "Against LIGGGHTS").

Two balls of 1 mm fall 0.1 mm onto a floor mesh under gravity; only ball 1 is in the group of the
floor's fix mesh/surface/stress and fix wall/gran. If the group held, ball 2 would fall through the
floor. Prints both balls' heights after 30 000 steps of 1e-6 s.

    python tools/liggghts/wall_group.py
"""

import os
import re
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from liggghts import problem  # noqa: E402

DATA = """two balls over a floor

2 atoms
2 atom types

-0.01 0.01 xlo xhi
-0.01 0.01 ylo yhi
-0.01 0.01 zlo zhi

Atoms

1 1 0.002 2650 -0.004 0 0.0011
2 1 0.002 2650 0.004 0 0.0011
"""

DECK = """atom_style granular
atom_modify map array
boundary f f f
newton off
communicate single vel yes
units si
read_data data.lmp
neighbor 0.0002 bin
neigh_modify delay 0
fix m1 all property/global youngsModulus peratomtype 1e7 1e7
fix m2 all property/global poissonsRatio peratomtype 0.3 0.3
fix m3 all property/global kn peratomtypepair 2 1e4 1e4 1e4 1e4
fix m4 all property/global kt peratomtypepair 2 1e4 1e4 1e4 1e4
fix m5 all property/global gamman peratomtypepair 2 10 10 10 10
fix m6 all property/global gammat peratomtypepair 2 0 0 0 0
fix m7 all property/global coefficientFriction peratomtypepair 2 0.5 0.5 0.5 0.5
group one id 1
pair_style gran model hooke/stiffness tangential history limitForce on tangential_damping off absolute_damping off
pair_coeff * *
timestep 1e-6
fix floor one mesh/surface/stress file floor.stl type 2
fix walls one wall/gran model hooke/stiffness tangential history mesh n_meshes 1 meshes floor limitForce on tangential_damping off absolute_damping off
fix grav all gravity 9.81 vector 0.0 0.0 -1.0
fix integrate all nve/sphere
variable z1 equal z[1]
variable z2 equal z[2]
run 30000
print "heights: ${z1} ${z2}"
"""


def main() -> int:
    exe = problem.liggghts_binary()
    if exe is None:
        print("LIGGGHTS is not installed (apt-get install liggghts openmpi-bin)")
        return 2
    with tempfile.TemporaryDirectory() as folder:
        with open(os.path.join(folder, "data.lmp"), "w") as f:
            f.write(DATA)
        problem._stl(os.path.join(folder, "floor.stl"), "floor",
                     [(-0.009, -0.009, 0), (0.009, -0.009, 0), (0.009, 0.009, 0), (-0.009, 0.009, 0)])
        with open(os.path.join(folder, "wall_group.in"), "w") as f:
            f.write(DECK)
        proc = subprocess.run([exe, "-in", "wall_group.in", "-echo", "none", "-log", "none"], cwd=folder,
                              capture_output=True, text=True)
    found = re.search(r"heights: (\S+) (\S+)", proc.stdout)
    if found is None:
        print(proc.stdout[-2000:], proc.stderr[-2000:])
        return 1
    z1, z2 = (float(v) for v in found.groups())
    print(f"ball 1 (in the walls' group) rests at z = {z1:.6g} m, ball 2 (not in it) at z = {z2:.6g} m")
    print("the floor holds ball 2 as well: the group is not applied" if z2 > 0 else
          "ball 2 fell through the floor: the group is applied")
    return 0


if __name__ == "__main__":
    sys.exit(main())
