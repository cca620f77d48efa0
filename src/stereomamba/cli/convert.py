"""``stereomamba convert``: the authors' checkpoints -> our format (weights.safetensors + config.json).

    stereomamba convert --from-official ckpt.pth --layout release -o weights/release
    stereomamba convert --from-official ckpt.pth --layout paper -o weights/paper --set drop_path_rate=0.0

The conversion is strict: every official key is mapped (shapes equal) or reported as
deliberately dropped; anything else is an error naming every offending key.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

LAYOUT_HELP = ("paper (authors' 2025 code), release (their 2026 code; earlier 2026 names accepted too), "
               "gwcnet-g, gwcnet-gc")


def configure(parser: argparse.ArgumentParser) -> None:
    from stereomamba.models.convert import LAYOUTS

    parser.add_argument("--from-official", dest="checkpoint", required=True, metavar="CKPT",
                        help="official checkpoint: .pth/.pt/.tar (torch) or .safetensors")
    parser.add_argument("--layout", required=True, choices=sorted(LAYOUTS), help=LAYOUT_HELP)
    parser.add_argument("-o", "--out", required=True, metavar="DIR", help="output directory (our format)")
    parser.add_argument("--trust-checkpoint", action="store_true",
                        help="unpickle a .pth with weights_only=False (runs code inside the file: trusted files only)")
    parser.add_argument("--force", action="store_true", help="write into a non-empty -o directory")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="model config override, e.g. drop_path_rate=0.0 (repeatable; 'model.' prefix optional)")


def _safe_globals() -> list:  # type: ignore[type-arg]
    """Harmless classes research checkpoints carry beside the tensors (training args, numpy
    scalars and arrays), under numpy 2's module names and, where torch takes ``(object, name)``
    pairs, under numpy 1's too (``numpy.core.multiarray``: checkpoints pickled before 2024)."""
    import argparse as _argparse

    import numpy as np

    try:  # numpy >= 1.26 (and 2.x) names the module numpy._core
        from numpy._core.multiarray import _reconstruct, scalar
    except ImportError:  # numpy 1.23-1.25
        from numpy.core.multiarray import _reconstruct, scalar  # type: ignore[no-redef]

    allowed: list = [_argparse.Namespace, np.dtype, np.ndarray, scalar, _reconstruct]  # type: ignore[type-arg]
    allowed += [type(np.dtype(t)) for t in ("float64", "float32", "int64", "int32", "bool")]
    if _safe_globals_take_names():
        allowed += [(scalar, "numpy.core.multiarray.scalar"), (_reconstruct, "numpy.core.multiarray._reconstruct")]
    return allowed


def _safe_globals_take_names() -> bool:
    """Whether this torch's safe_globals take ``(object, "module.name")`` pairs (2.6 and later)."""
    import inspect

    import torch

    return "tuple" in str(inspect.signature(torch.serialization.add_safe_globals)).lower()


# what a pickle can call that no checkpoint needs: a file that does is not to be trusted
_DANGEROUS_MODULES = ("os", "posix", "nt", "subprocess", "sys", "shutil", "socket", "pty", "runpy", "importlib",
                      "ctypes", "pickle", "marshal", "webbrowser", "code", "commands", "timeit", "multiprocessing",
                      "asyncio", "pydoc", "platform", "io", "urllib", "http")  # io.open truncates files
# (getattr and functools.partial stay out: torch <= 2.3 pickled a OneCycleLR state with getattr,
# and whole-model pickles hold partials; on their own they cannot run code)
_DANGEROUS_CALLABLES = {"eval", "exec", "compile", "setattr", "delattr", "__import__", "open", "globals", "locals",
                        "vars", "input", "breakpoint", "execfile", "apply", "operator.methodcaller"}


def _is_dangerous(name: str) -> bool:
    module, _, attr = name.rpartition(".")
    if module in ("", "builtins", "__builtin__"):  # torch's message drops the "builtins." prefix
        return attr in _DANGEROUS_CALLABLES
    return name in _DANGEROUS_CALLABLES or module.split(".")[0] in _DANGEROUS_MODULES


_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING", "STRING"}


def pickled_globals(path: Path) -> list[str]:
    """Every ``module.name`` a torch checkpoint's pickles would import, read without running them
    (a zip archive's ``*.pkl`` entries, or the legacy format's leading pickles)."""
    import io
    import pickletools
    import zipfile

    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            streams = [archive.read(n) for n in archive.namelist() if n.endswith(".pkl")]
    else:
        streams = [path.read_bytes()]
    names: list[str] = []
    for data in streams:
        stream = io.BytesIO(data)
        for _ in range(8):  # the legacy format is a few pickles in a row, then raw storage bytes
            strings: list[str] = []
            try:
                for op, arg, _pos in pickletools.genops(stream):
                    if op.name == "GLOBAL":
                        names.append(str(arg).replace(" ", "."))
                    elif op.name in _STRING_OPS:
                        strings.append(arg if isinstance(arg, str) else arg.decode("latin-1"))
                    elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                        names.append(f"{strings[-2]}.{strings[-1]}")
            except Exception:  # raw bytes or a damaged stream: what was read so far
                break
            if stream.tell() >= len(data):
                break
    return names


def _refusal(path: Path, error: Exception) -> ValueError:
    """Why the safe unpickler refused ``path``, and whether --trust-checkpoint could help."""
    import zipfile
    import zlib

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error))
    with open(path, "rb") as f:
        head = f.read(4)
    is_zip = zipfile.is_zipfile(path)
    if head.startswith(b"PK") and not is_zip:
        return ValueError(f"{path}: a truncated or damaged zip archive (an incomplete download?)")
    if not is_zip and head[:1] != b"\x80":
        return ValueError(f"{path}: not a torch checkpoint (neither torch.save's zip archive nor a pickle; a "
                          "safetensors file needs the .safetensors suffix)")
    # every import the file would make, not only the first one the safe unpickler stopped at
    try:
        dangerous = [n for n in pickled_globals(path) if _is_dangerous(n)]
    except (zipfile.BadZipFile, zlib.error, NotImplementedError, EOFError, OSError) as e:
        return ValueError(f"{path}: a damaged zip archive ({type(e).__name__}: {e}; an incomplete download?)")
    if dangerous:
        return ValueError(f"{path}: refused: unpickling it would call {dangerous[0]}, which no checkpoint needs; the "
                          "file may run code on your machine. Do not use --trust-checkpoint on it; ask its source "
                          "for a plain state dict or safetensors")
    match = re.search(r"(?i)unsupported global:?\s*(?:GLOBAL\s+)?([\w.]+)", text)
    if match is None:
        detail = text.splitlines()[0] if text else type(error).__name__
        return ValueError(f"{path}: cannot be read as a torch checkpoint ({type(error).__name__}: {detail})")
    name = match.group(1)
    return ValueError(f"{path}: holds a {name} object, which the safe unpickler (weights_only=True) does not "
                      "create. If the file comes from a source you trust, --trust-checkpoint reads it with "
                      "weights_only=False")


def read_official(path: Path, trust: bool = False) -> dict:
    """The contents of an official checkpoint file: a torch pickle read with ``weights_only``
    (plus a few harmless classes) unless ``trust``, or a safetensors file."""
    import warnings

    import torch

    if path.is_dir():
        raise IsADirectoryError(f"--from-official {path}: is a folder; give the checkpoint file")
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except (SafetensorError, OSError, ValueError) as e:
            raise ValueError(f"{path}: not a readable safetensors file ({e})") from None
    if trust:
        warnings.warn(f"{path}: unpickled with weights_only=False (--trust-checkpoint): this runs any code the "
                      "file holds; do it only for files from a source you trust", stacklevel=2)
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # pickle errors come in many types
            raise ValueError(f"{path}: cannot be read as a torch checkpoint ({type(e).__name__}: {e})") from None
    try:
        with torch.serialization.safe_globals(_safe_globals()), warnings.catch_warnings():
            # torch's own note on old pickle protocols ("please file an issue") is not the user's to act on
            warnings.filterwarnings("ignore", message=".*pickle protocol.*")
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors come in many types; all mean "cannot read this file"
        raise _refusal(path, e) from None


def parse_overrides(items: list[str]) -> dict:
    from stereomamba.config import parse_override

    out = {}
    for item in items:
        key, value = parse_override(item)
        out[key.removeprefix("model.")] = value
    return out


def convert(checkpoint: Path, layout: str, overrides: dict, trust: bool = False):  # type: ignore[no-untyped-def]
    """(our model with the weights loaded, registry name, dropped official keys)."""
    from stereomamba.models.convert import convert_official
    from stereomamba.registry import model_config

    done = convert_official(read_official(checkpoint, trust), layout, source=str(checkpoint), **overrides)
    _warn_changed_forward(model_config(done.name, **done.layout_settings), done.model.config, layout)
    return done.model, done.name, done.dropped


# settings a converted model may change and still compute what the authors' weights were
# trained for: stochastic depth only acts in training, the cost volume's range is a choice, and
# the cross-attention's chunk size only splits its scan (the same output)
_FREE_OVERRIDES = {"drop_path_rate", "max_disp", "cross_chunk_size"}


def _warn_changed_forward(layout_config, config, layout: str) -> None:  # type: ignore[no-untyped-def]
    """A --set that changes the forward of weights trained with the layout's settings loads
    (the shapes fit) but no longer computes the authors' outputs: said, not refused."""
    import dataclasses
    import warnings

    changed = [f"{f.name}={getattr(config, f.name)!r} (the layout's: {getattr(layout_config, f.name)!r})"
               for f in dataclasses.fields(config)
               if f.name not in _FREE_OVERRIDES and getattr(config, f.name) != getattr(layout_config, f.name)]
    if changed:
        warnings.warn(f"--set {'; '.join(changed)}: the weights of layout '{layout}' were trained with the layout's "
                      "value, so this model will not reproduce the authors' outputs", stacklevel=3)


def run(args: argparse.Namespace) -> int:
    from stereomamba.checkpoint import save_model

    checkpoint = Path(args.checkpoint)
    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():  # found now, not after the conversion
        raise ValueError(f"-o {out_dir} is a file; it must be a folder (for weights.safetensors + config.json)")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not args.force:
        raise FileExistsError(f"-o {out_dir} is not empty: its files would be mixed with the converted model's "
                              "(choose an empty directory, or --force)")
    model, name, dropped = convert(checkpoint, args.layout, parse_overrides(args.overrides), args.trust_checkpoint)
    n_params = sum(p.numel() for p in model.parameters())
    out = save_model(model, args.out, extra={
        "registry_name": name, "converted_from": {"file": checkpoint.name, "layout": args.layout},
        "dropped_official_keys": dropped})
    print(f"converted {checkpoint} ({args.layout}) -> {name}, {n_params:,} parameters, written to {out}")
    if dropped:
        print(f"dropped {len(dropped)} official key(s) the model never uses: {', '.join(dropped)}")
    return 0
