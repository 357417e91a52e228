"""Write the paper's 5 x 47 quad mesh of the semicircular arch (Lin et al. 2013, Sec. 5.2).

The paper takes its SPH particles from the nodes of a 5 x 47 quad mesh (5 nodes across the
width, 47 along the arc). This script builds that grid with the project's own generator
(:func:`sphshell.geometry.arch_strip`: mid-surface radius R = 100 mm, a semicircle, width
b = 20 mm, the arch in the x-z plane with its centre at the origin, the crown at (0, y, R))
and writes it as an Abaqus .inp (:func:`sphshell.mesh.write_quad_mesh`, S4R quads) with the
node sets ``end0`` and ``end1`` (the clamped ends, at x = -R and x = +R) and ``crown`` (the
node line at the top, phi = 0: 47 is odd, so a node line lies exactly on the crown).

    python examples/semicircular_arch/make_mesh.py            # writes arch_5x47.inp here
    python examples/semicircular_arch/make_mesh.py --n-arc 93 --n-width 9 --out other.inp
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sphshell.geometry import arch_strip
from sphshell.mesh import write_quad_mesh

HERE = Path(__file__).resolve().parent
RADIUS, WIDTH = 100.0, 20.0  # mm


def make_mesh(path: Path, n_arc: int = 47, n_width: int = 5, radius: float = RADIUS,
              width: float = WIDTH) -> Path:
    if n_arc % 2 == 0:
        raise ValueError("n_arc must be odd so that a node line lies on the crown")
    g = arch_strip(radius, np.pi, width, n_arc, n_width)
    quads = dict(g.cells)["quad"]
    sets = {name: g.sets[name] for name in ("end0", "end1", "crown")}
    write_quad_mesh(path, g.positions, quads, sets)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-arc", type=int, default=47, help="nodes along the arc (odd)")
    ap.add_argument("--n-width", type=int, default=5, help="nodes across the width")
    ap.add_argument("--out", type=Path, default=None, help="output .inp file")
    args = ap.parse_args(argv)
    out = args.out or HERE / f"arch_{args.n_width}x{args.n_arc}.inp"
    make_mesh(out, args.n_arc, args.n_width)
    print(f"wrote {out} ({args.n_arc * args.n_width} nodes, "
          f"{(args.n_arc - 1) * (args.n_width - 1)} quads, sets end0, end1, crown)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
