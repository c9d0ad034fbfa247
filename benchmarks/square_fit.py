"""The square check's reader (gen.core.squarefit.read_square): time per fine crop.

The baseline, measured in the same run on the same crops, is the reader with ``math.erf``
applied element by element (the implementation before 12-24) where the defocus coverage
needs the error function; the current one is vectorised (Abramowitz and Stegun 7.1.26). Both
must read the same displacement (printed: the largest difference, tag sides). Also timed:
the fit with the side searched (``sides=SIDE_STEPS``, not the check's default) and with the
clipped pixels left out.

Crops: 160 px over 2 tag sides (the README checkpoint's fine view), drawn from tag36h11's own
cells (tests/test_tagplane.py's ``_drawn_pair``: a matte or drowned ink, noise 0.01), the
square up to 4 px from the tag's centre.

Usage: .venv/bin/python benchmarks/square_fit.py [--crops 20] [--repeats 3]
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--crops", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3, help="passes over the crops, alternating the readers")
    args = ap.parse_args()

    from test_tagplane import _drawn_pair

    from gen.core import squarefit as sf
    from gen.core.tagimage import tag_pattern

    S, span = 160, 2.0
    paper = tag_pattern("tag36h11", 3, span, S).paper
    rng = np.random.default_rng(0)
    crops = [_drawn_pair(paper, tuple(rng.uniform(-1, 1, 2)), tuple(S / 2 + rng.uniform(-4, 4, 2)),
                         float(rng.choice([0.0, 1.0])), 0.01, rng, side=S / span) for _ in range(args.crops)]
    vectorised = sf._erf
    per_element = np.vectorize(math.erf, otypes=[np.float64])

    def side_search(x6):
        dI, luma = sf.added_difference(x6)
        return sf.fit_square(dI, luma, paper, S / span, sf.readable(x6[..., :3]), sides=sf.SIDE_STEPS)

    times = {"math.erf (baseline)": [], "vectorised erf": [], "side searched, clipped left out": []}
    reads = {k: [] for k in times}
    for _ in range(args.repeats):
        for name, erf, fn in (("math.erf (baseline)", per_element, None), ("vectorised erf", vectorised, None),
                              ("side searched, clipped left out", vectorised, side_search)):
            sf._erf = erf
            t0 = time.perf_counter()
            out = [sf.read_square(x6, paper, span, 1.0) if fn is None else fn(x6).displacement(S, span)
                   for x6 in crops]
            times[name].append((time.perf_counter() - t0) / len(crops))
            reads[name] = out
    sf._erf = vectorised
    base = min(times["math.erf (baseline)"])
    diff = max(float(np.abs(a - b).max()) for a, b in zip(reads["math.erf (baseline)"], reads["vectorised erf"]))
    print(f"square fit, {args.crops} crops of {S} px, best of {args.repeats} passes (ms per crop):")
    for name, ts in times.items():
        print(f"  {name:34s} {1e3 * min(ts):7.1f} ms   ratio to baseline {min(ts) / base:.2f}")
    print(f"  largest reading difference, vectorised vs math.erf: {diff:.2e} tag sides")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
