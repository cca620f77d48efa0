"""``stereomamba train CONFIG.yaml [--set key=value ...] [--out DIR] [--resume DIR]``.

Works the same under ``python -m stereomamba train`` and ``torchrun --nproc_per_node N -m stereomamba
train`` (DistributedDataParallel; the config's ``data.batch_size`` is the global batch).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", nargs="?", help="experiment YAML (e.g. configs/tiny-synthetic.yaml; a name "
                        "of the packaged configs such as tiny-synthetic, sceneflow or scared-finetune works from "
                        "any folder); optional with --resume, where the run's stored config.yaml is used")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config value, e.g. --set schedule.max_steps=100 (repeatable)")
    parser.add_argument("--out", help="new run directory (must not exist or be empty); "
                        "default runs/<config name>")
    parser.add_argument("--resume", metavar="DIR", help="continue the run in DIR exactly from its latest checkpoint")


def run(args: argparse.Namespace) -> int:
    from ..engine import Trainer, load_experiment

    if args.resume:
        if args.out and Path(args.out) != Path(args.resume):
            raise ValueError("--out and --resume name different directories; a resumed run stays in its own")
        trainer = Trainer.resume(args.resume, overrides=args.overrides, config_path=args.config)
    else:
        if not args.config:
            raise ValueError("give a config YAML (e.g. configs/tiny-synthetic.yaml) or --resume DIR")
        cfg = load_experiment(args.config, args.overrides)
        out = Path(args.out) if args.out else Path("runs") / Path(args.config).stem
        trainer = Trainer.new(cfg, out)
    summary = trainer.fit()
    if int(os.environ.get("RANK", "0")) == 0:
        print(summary_json(summary))
    return 0


def summary_json(summary: dict) -> str:  # type: ignore[type-arg]
    """The run summary as strict JSON: an infinite value (no validation yet: ``best_val_epe``) as
    the string "inf", as evaluate's summary.json writes it."""
    from stereomamba.inference.evaluation import strict_json_value

    return json.dumps(strict_json_value(summary), allow_nan=False)
