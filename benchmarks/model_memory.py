"""Peak memory (RSS) of one eval forward of a registered model at given sizes, on CPU.

    OMP_WAIT_POLICY=PASSIVE python benchmarks/model_memory.py --model stereomamba --size 512x960 --size 1024x1280

Each size runs in a fresh child process so that its peak resident set is its own. Printed per size:
the RSS after building the model (weights, interpreter, libraries), the peak RSS during the
forward, their difference (what the forward itself needs) and the forward's wall time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys


def measure(model_name: str, height: int, width: int, threads: int) -> dict:
    """Runs in the child: build, one no-grad eval forward, report RSS figures."""
    import resource
    import time

    import torch

    from stereomamba.registry import create_model

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = create_model(model_name).eval()
    left, right = torch.randn(1, 3, height, width), torch.randn(1, 3, height, width)
    with open("/proc/self/status") as f:
        rss_before = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 2**20
    start = time.perf_counter()
    with torch.no_grad():
        disp = model(left, right)
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB on Linux
    assert disp.shape == (1, height, width) and bool(torch.isfinite(disp).all())
    return {"model": model_name, "size": f"{height}x{width}", "rss_after_build_gib": round(rss_before, 2),
            "peak_rss_gib": round(peak, 2), "forward_gib": round(peak - rss_before, 2), "seconds": round(seconds, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="stereomamba")
    parser.add_argument("--size", action="append", default=[], help="HxW (repeatable; default 512x960, 1024x1280)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        h, w = (int(v) for v in args.child.split("x"))
        print(json.dumps(measure(args.model, h, w, args.threads)))
        return 0
    from tqdm import tqdm

    sizes = args.size or ["512x960", "1024x1280"]
    for size in tqdm(sizes, desc="sizes", unit="size"):
        proc = subprocess.run([sys.executable, __file__, "--model", args.model, "--threads", str(args.threads),
                               "--child", size], capture_output=True, text=True)
        if proc.returncode != 0:
            tqdm.write(f"{args.model} {size}: failed\n{proc.stderr.strip()[-2000:]}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        tqdm.write(f"{r['model']} {r['size']}: peak RSS {r['peak_rss_gib']} GiB (after build {r['rss_after_build_gib']} "
                   f"GiB, forward +{r['forward_gib']} GiB), forward {r['seconds']} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
