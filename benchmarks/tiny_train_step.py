"""Wall time of one training forward+backward of a registered model (default ``stereomamba-tiny``).

    OMP_WAIT_POLICY=PASSIVE python benchmarks/tiny_train_step.py --size 256x512 --batch 1 --repeats 5

Prints the median and the best of ``--repeats`` steps after one warm-up step (the first call
also builds the C++ scan kernel when it is not cached), split into forward and backward.
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> int:
    import torch
    from tqdm import tqdm

    from stereomamba.models.loss import disparity_loss
    from stereomamba.registry import create_model

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="stereomamba-tiny")
    parser.add_argument("--size", default="256x512", help="HxW")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--release-memory", action="store_true",
                        help="let malloc return freed blocks to the OS (the default before 2026-12-16), "
                             "to measure what stereomamba.runtime.retain_freed_memory saves")
    parser.add_argument("--split", action="store_true",
                        help="also time the features (backbone, fusion, cross branch) and the 3D head apart")
    args = parser.parse_args()
    if not args.release_memory:
        from stereomamba.runtime import retain_freed_memory

        retain_freed_memory()
    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    torch.manual_seed(0)
    model = create_model(args.model).train()
    left, right = torch.randn(args.batch, 3, h, w), torch.randn(args.batch, 3, h, w)
    gt = torch.rand(args.batch, h, w) * (model.config.max_disp - 1)
    weights = [0.5, 0.5, 0.7, 1.0][-(model.config.num_hourglasses + 1):]
    fwd, bwd = [], []
    for i in tqdm(range(args.repeats + 1), desc=f"{args.model} {args.size} batch {args.batch}", unit="step"):
        model.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        loss = disparity_loss(model(left, right), gt, model.config.max_disp, weights)
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        if i > 0:  # the first step is a warm-up
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
    total = [f + b for f, b in zip(fwd, bwd)]
    n = sum(p.numel() for p in model.parameters())
    print(f"{args.model} ({n:,} parameters) {args.size} batch {args.batch}, {args.threads} threads: "
          f"forward+backward median {statistics.median(total):.2f} s (best {min(total):.2f} s; "
          f"forward {statistics.median(fwd):.2f} s, backward {statistics.median(bwd):.2f} s)")
    if args.split and hasattr(model, "extract"):
        feats_s, head_s = split_times(model, left, right, args.repeats)
        print(f"  features forward+backward median {feats_s:.2f} s, 3D head forward+backward median {head_s:.2f} s")
    return 0


def split_times(model, left, right, repeats: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Median seconds of the StereoMamba feature part and of the head, each with its own backward."""
    import torch

    from stereomamba.models.aggregation import build_gwc_volume

    feats_t, head_t = [], []
    for _ in range(repeats):
        model.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        f = model.extract(left, right)
        (f.final_left.mean() + f.final_right.mean()).backward()
        t1 = time.perf_counter()
        with torch.no_grad():
            volume = build_gwc_volume(f.final_left, f.final_right, model.levels, model.config.num_groups)
        t2 = time.perf_counter()
        maps = model.head(volume.requires_grad_(), tuple(left.shape[-2:]))
        sum(m.mean() for m in maps).backward()
        feats_t.append(t1 - t0)
        head_t.append(time.perf_counter() - t2)
    return statistics.median(feats_t), statistics.median(head_t)


if __name__ == "__main__":
    raise SystemExit(main())
