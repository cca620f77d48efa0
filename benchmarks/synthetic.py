"""Throughput of the procedural stereo generator on one core.

    OMP_NUM_THREADS=1 python benchmarks/synthetic.py --size 256x512 --count 100

Prints pairs/s by wall clock and by this process's CPU time, with the per-stage split, the load
average, and the goal (>= 20 /s). OpenCV and torch are held to one thread, so on an idle machine
the two rates agree; on a shared one the wall-clock rate falls and the CPU-time rate is the figure
for one core (it can still read high or low where the hypervisor's accounting is coarse).
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np
import torch

from stereomamba.data import synthetic as S
from stereomamba.inference.benchmark import device_name


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="256x512")
    parser.add_argument("--count", type=int, default=100)
    parser.add_argument("--max-disp", type=float, default=96.0)
    parser.add_argument("--clean", action="store_true", help="without the photometric stage")
    parser.add_argument("--sgbm", type=int, default=0, metavar="N",
                        help="also score OpenCV SGBM on N pairs (how hard the data is)")
    args = parser.parse_args()
    cv2.setNumThreads(1)  # one core: OpenCV would otherwise spread remap/LUT over a thread pool
    torch.set_num_threads(1)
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
    # the rate differs by 2x between CPUs of this class: always print which one it was
    print(f"{device_name(torch.device('cpu'))}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{args.count} pairs at {h}x{w}, max_disp {args.max_disp}: {args.count / wall:.1f} pairs/s wall, "
          f"{args.count / cpu:.1f} pairs/s per CPU-second (goal >= 20)")
    print("per pair: " + ", ".join(f"{k} {1000 * v / args.count:.1f} ms" for k, v in stages.items()))
    if args.sgbm:
        score_sgbm(args.sgbm, h, w, args.max_disp)


def score_sgbm(count: int, h: int, w: int, max_disp: float) -> None:
    """Bad3 / EPE of OpenCV SGBM (semi-global, 5x5 blocks) on clean and photometric pairs."""
    import cv2

    num = int(np.ceil(max_disp / 16) * 16)
    sgbm = cv2.StereoSGBM_create(0, num, 5, P1=8 * 3 * 25, P2=32 * 3 * 25, uniquenessRatio=10,
                                 speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    for photometric in (False, True):
        bad3, epe, density = [], [], []
        for i in range(count):
            pair = S.make_pair(h, w, np.random.default_rng([1, i]), max_disp, photometric=photometric)
            grey = [np.rint(v * 255).astype(np.uint8) for v in (pair.left, pair.right)]
            pred = sgbm.compute(grey[0], grey[1]).astype(np.float32) / 16.0
            ok = ~pair.occluded & (pred > 0)
            err = np.abs(pred - pair.disparity)[ok]
            bad3.append(100 * float((err > 3).mean()))
            epe.append(float(err.mean()))
            density.append(100 * float(ok.sum() / (~pair.occluded).sum()))
        print(f"SGBM on {count} {'photometric' if photometric else 'clean'} pairs (non-occluded, where SGBM "
              f"answers): Bad3 {np.mean(bad3):.1f} %, EPE {np.mean(epe):.2f} px, density {np.mean(density):.1f} %")


if __name__ == "__main__":
    main()
