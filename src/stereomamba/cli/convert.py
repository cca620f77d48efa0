"""``stereomamba convert``: the authors' checkpoints -> our format (weights.safetensors + config.json).

    stereomamba convert --from-official ckpt.pth --layout release -o weights/release
    stereomamba convert --from-official ckpt.pth --layout paper -o weights/paper --set drop_path_rate=0.0

The conversion is strict: every official key is mapped (shapes equal) or reported as
deliberately dropped; anything else is an error naming every offending key.
"""

from __future__ import annotations

import argparse
from pathlib import Path

LAYOUT_HELP = ("paper (authors' 2025 code), release (their 2026 code; earlier 2026 names accepted too), "
               "gwcnet-g, gwcnet-gc")


def configure(parser: argparse.ArgumentParser) -> None:
    from stereomamba.models.convert import LAYOUTS

    parser.add_argument("--from-official", dest="checkpoint", required=True, metavar="CKPT",
                        help="official checkpoint: .pth/.pt/.tar (torch) or .safetensors")
    parser.add_argument("--layout", required=True, choices=sorted(LAYOUTS), help=LAYOUT_HELP)
    parser.add_argument("-o", "--out", required=True, metavar="DIR", help="output directory (our format)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="model config override, e.g. drop_path_rate=0.0 (repeatable; 'model.' prefix optional)")


def read_official(path: Path) -> dict:
    """The tensors of an official checkpoint file (torch pickle read with weights_only, or safetensors)."""
    import torch

    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except (SafetensorError, OSError, ValueError) as e:
            raise ValueError(f"{path}: not a readable safetensors file ({e})") from None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors come in many types; all mean "cannot read this file"
        raise ValueError(f"{path}: cannot be read as a torch checkpoint with weights_only=True "
                         f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None


def parse_overrides(items: list[str]) -> dict:
    from stereomamba.config import parse_override

    out = {}
    for item in items:
        key, value = parse_override(item)
        out[key.removeprefix("model.")] = value
    return out


def convert(checkpoint: Path, layout: str, overrides: dict):  # type: ignore[no-untyped-def]
    """(our model with the weights loaded, registry name, dropped official keys)."""
    from stereomamba.checkpoint import load_state_dict_strict
    from stereomamba.models.convert import _converter, strip_prefixes, unwrap_checkpoint
    from stereomamba.registry import create_model

    state = strip_prefixes(unwrap_checkpoint(read_official(checkpoint)))
    name, ours, dropped, *implied = _converter(layout)(state)
    model = create_model(name, **{**(implied[0] if implied else {}), **overrides})
    load_state_dict_strict(model, ours, source=f"{checkpoint} converted as '{layout}'")
    return model, name, dropped


def run(args: argparse.Namespace) -> int:
    from stereomamba.checkpoint import save_model

    checkpoint = Path(args.checkpoint)
    model, name, dropped = convert(checkpoint, args.layout, parse_overrides(args.overrides))
    n_params = sum(p.numel() for p in model.parameters())
    out = save_model(model, args.out, extra={
        "registry_name": name, "converted_from": {"file": checkpoint.name, "layout": args.layout},
        "dropped_official_keys": dropped})
    print(f"converted {checkpoint} ({args.layout}) -> {name}, {n_params:,} parameters, written to {out}")
    if dropped:
        print(f"dropped {len(dropped)} official key(s) the model never uses: {', '.join(dropped)}")
    return 0
