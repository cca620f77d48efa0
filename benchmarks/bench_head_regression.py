"""Peak memory and time of the eval-mode disparity regression: plain (whole volume) vs row-tiled.

Each variant runs in a fresh subprocess so its peak resident memory (ru_maxrss) is its own.
Usage: ``OMP_NUM_THREADS=1 python benchmarks/bench_head_regression.py --height 544 --width 960``
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = """
import json, resource, sys, time, torch
from stereomamba.models.aggregation import regress_disparity, regress_disparity_tiled
variant, h, w, max_disp = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
torch.manual_seed(0)
logits = torch.randn(1, 1, max_disp // 4, h // 4, w // 4)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
start = time.perf_counter()
with torch.no_grad():
    out = regress_disparity(logits, max_disp, (h, w)) if variant == "plain" else \\
        regress_disparity_tiled(logits, max_disp, (h, w))
elapsed = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"seconds": elapsed, "extra_peak_mib": (peak - base) / 1024, "checksum": float(out.double().sum())}))
"""


def run(variant: str, h: int, w: int, max_disp: int) -> dict:
    res = subprocess.run([sys.executable, "-c", CHILD, variant, str(h), str(w), str(max_disp)],
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=544)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--max-disp", type=int, default=192)
    args = parser.parse_args()
    results = {v: run(v, args.height, args.width, args.max_disp) for v in ("plain", "tiled")}
    for v, r in results.items():
        print(f"{v:6s} {args.height}x{args.width} D={args.max_disp}: {r['seconds']:.3f} s, "
              f"extra peak RSS {r['extra_peak_mib']:.0f} MiB")
    diff = abs(results["plain"]["checksum"] - results["tiled"]["checksum"])
    print(f"|sum(plain) - sum(tiled)| (float64 sums) = {diff:.3g} over {args.height * args.width} pixels")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
