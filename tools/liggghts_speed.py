"""tdem's step against LIGGGHTS 3.8 on the same kind of bed, alternated in rounds; prints the ratio.

The bed (tools/liggghts/speed/): 14,000 spheres, radii uniform in 0.9-1.6 mm,
density 2650, poured from a lattice into a 70 x 70 mm box and settled
frictionless in LIGGGHTS (made once, then kept in --cache), then timed with
friction 0.6 and rolling friction 0.2 (``hooke/stiffness``, ``tangential
history``, ``rolling_friction epsd2``; dt = 1e-6 s; its own "Loop time").
tdem's side is ``tools/bench.py`` at its defaults (its own bed of the same
radii, Table 1's ball-ball law, local damping 0.7: about the same work a pair).
Each round times LIGGGHTS, then tdem, so both see the same minutes of a
machine whose speed drifts; the last line is the median ratio:

    python tools/liggghts_speed.py [--ranks 2] [--rounds 3] [--steps 10000] [--bench-args "--steps 2000"]

LIGGGHTS is Debian's ``liggghts`` package, run with ``mpirun`` on --ranks ranks.
"""

from __future__ import annotations

import argparse
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench import figures  # tools/bench.py, beside this script

HERE = Path(__file__).resolve().parent
DECKS = HERE / "liggghts" / "speed"
BALLS = 14000  # make_packing.py's count


def liggghts_binary() -> str:
    for name in ("liggghts", "lmp_auto", "lmp"):
        if shutil.which(name):
            return name
    sys.exit("tools/liggghts_speed.py: LIGGGHTS is not installed (apt-get install liggghts openmpi-bin)")


def mpirun(ranks: int, binary: str, *args: str, cwd: Path) -> None:
    cmd = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-np", str(ranks), binary, *args]
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"tools/liggghts_speed.py: {' '.join(cmd)} failed ({done.returncode}):\n{done.stdout[-2000:]}"
                 f"\n{done.stderr[-2000:]}")


def settled_bed(cache: Path, binary: str) -> None:
    """The settled packing's restart file in ``cache`` (about five minutes the first time)."""
    cache.mkdir(parents=True, exist_ok=True)
    for deck in DECKS.glob("*.in"):
        shutil.copy(deck, cache / deck.name)
    if (cache / "settled_dense.restart").is_file():
        return
    print(f"LIGGGHTS: settling the bed in {cache} (once)", flush=True)
    subprocess.run([sys.executable, str(DECKS / "make_packing.py")], cwd=cache, check=True, capture_output=True)
    mpirun(2, binary, "-in", "settle.in", "-var", "dts", "5e-6", "-var", "nsettle", "60000", "-var", "mu", "0.0",
           "-var", "mur", "0.0", "-var", "rst", "settled_dense", "-log", "log.settle", cwd=cache)


def liggghts_rate(cache: Path, binary: str, ranks: int, steps: int) -> float:
    mpirun(ranks, binary, "-in", "bench.in", "-var", "rst", "settled_dense", "-var", "nbench", str(steps),
           "-log", "log.bench", cwd=cache)
    loops = re.findall(r"Loop time of ([0-9.eE+-]+)", (cache / "log.bench").read_text())
    return BALLS * steps / float(loops[-1])  # the last loop is the timed run


def tdem_rate(bench_args: list[str]) -> tuple[float, str]:
    done = subprocess.run([sys.executable, str(HERE / "bench.py"), *bench_args], capture_output=True, text=True)
    found = figures(done.stdout)
    if done.returncode != 0 or "rate" not in found:
        sys.exit(f"tools/bench.py failed ({done.returncode}):\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    return float(found["rate"]), found["detail"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ranks", type=int, default=2, help="LIGGGHTS MPI ranks (default 2)")
    parser.add_argument("--rounds", type=int, default=3, help="alternated rounds (default 3)")
    parser.add_argument("--steps", type=int, default=10000, help="LIGGGHTS timed steps (default 10,000)")
    parser.add_argument("--bench-args", default="", help="flags for tools/bench.py, e.g. \"--wait-policy active\"")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "tdem-liggghts",
                        help="where the settled bed is kept between runs")
    args = parser.parse_args()
    binary = liggghts_binary()
    settled_bed(args.cache, binary)
    ratios = []
    for i in range(args.rounds):
        lig = liggghts_rate(args.cache, binary, args.ranks, args.steps)
        ours, detail = tdem_rate(shlex.split(args.bench_args))
        ratios.append(ours / lig)
        print(f"round {i + 1}: LIGGGHTS ({args.ranks} ranks) {lig / 1e6:.2f} M, tdem {ours / 1e6:.2f} M "
              f"particle-steps/s {detail}: ratio {ours / lig:.2f}", flush=True)
    print(f"tdem/LIGGGHTS: {statistics.median(ratios):.2f} (median of {args.rounds} alternated rounds; "
          f"range {min(ratios):.2f}-{max(ratios):.2f}; LIGGGHTS on {args.ranks} ranks)")


if __name__ == "__main__":
    main()
