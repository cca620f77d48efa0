"""``stereomamba models``: the registry as a table."""

from __future__ import annotations

import argparse
import warnings


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("pattern", nargs="?", default="*", help="glob over model names (default: all)")


def run(args: argparse.Namespace) -> int:
    from stereomamba.registry import create_model, get_entry, list_models

    names = list_models(args.pattern)
    if not names:  # a name asked for and not found is a failed lookup, as anywhere else
        raise ValueError("no registered models" + ("" if args.pattern == "*" else f" match {args.pattern!r}") +
                         f"; registered: {', '.join(list_models())}")
    rows = [("name", "parameters", "input", "max_disp", "weights", "description")]
    for name in names:
        entry = get_entry(name)
        with warnings.catch_warnings():  # counting parameters: "randomly initialised" is beside the point
            warnings.simplefilter("ignore", UserWarning)
            n_params = sum(p.numel() for p in create_model(name).parameters())
        rows.append((name, f"{n_params:,}", _input_constraint(entry),
                     str(entry.default_config.max_disp), "bundled" if entry.pretrained_dir else "-",
                     entry.description))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[-1])
    return 0


def _input_constraint(entry) -> str:  # type: ignore[no-untyped-def]
    """What sizes the model takes, as the predictor enforces them."""
    from stereomamba.inference.predictor import MIN_NETWORK_SIDE

    cfg = entry.default_config
    if cfg.architecture == "sgbm":
        from stereomamba.models.sgbm import searched_range

        return f"width > {searched_range(cfg):g} (its search range)"
    return f"HxW >= {MIN_NETWORK_SIDE} a side (padded to x{entry.size_multiple})"
