"""Throughput of the procedural stereo generator on one core.

    OMP_NUM_THREADS=1 python benchmarks/synthetic.py --size 256x512 --count 100

Prints pairs/s by wall clock and by this process's CPU time (the latter is what one core can do
when the machine is shared), with the per-stage split, the load average, and the goal (>= 20 /s).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from stereomamba.data import synthetic as S


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="256x512")
    parser.add_argument("--count", type=int, default=100)
    parser.add_argument("--max-disp", type=float, default=96.0)
    parser.add_argument("--clean", action="store_true", help="without the photometric stage")
    args = parser.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    t0 = time.perf_counter()
    bank = S.texture_bank(0)
    print(f"texture bank (built once per process): {time.perf_counter() - t0:.2f} s")
    stages = dict.fromkeys(("scene", "left view", "right view", "occlusion", "photometric"), 0.0)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for i in range(args.count):
        rng = np.random.default_rng([0, i])
        t = time.process_time()

        def lap(key: str) -> None:
            nonlocal t
            now = time.process_time()
            stages[key] += now - t
            t = now

        scene = S.random_scene(rng, h, w, 1.0, args.max_disp, "mixed")
        lap("scene")
        left, disp, ids = S._render_view(scene, bank, h, w, right=False)
        lap("left view")
        right, _, _ = S._render_view(scene, bank, h, w, right=True)
        lap("right view")
        S._occlusion(scene, disp, ids)
        lap("occlusion")
        if not args.clean:
            S._photometric(left, right, disp, rng)
        lap("photometric")
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(f"{platform.processor() or platform.machine()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{args.count} pairs at {h}x{w}, max_disp {args.max_disp}: {args.count / wall:.1f} pairs/s wall, "
          f"{args.count / cpu:.1f} pairs/s per CPU-second (goal >= 20)")
    print("per pair: " + ", ".join(f"{k} {1000 * v / args.count:.1f} ms" for k, v in stages.items()))


if __name__ == "__main__":
    main()
