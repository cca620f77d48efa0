"""Entry point of the ``stereomamba`` console command.

Each subcommand lives in ``stereomamba/cli/<name>.py`` and defines ``configure(parser)`` and
``run(args) -> int``. Modules are imported only when their subcommand runs, so ``--help``
and ``doctor`` stay fast. A subcommand whose module does not exist yet says so and exits 2.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
from collections.abc import Iterator, Sequence

# name -> (one-line help, example)
COMMANDS: dict[str, tuple[str, str]] = {
    "predict": ("predict disparity (and depth, point clouds) for pairs, folders or video",
                "stereomamba predict left.png right.png --model default --out pred/"),
    "evaluate": ("evaluate a model on a dataset under a named protocol",
                 "stereomamba evaluate --model default --dataset middlebury --root DIR --out eval/"),
    "train": ("train or fine-tune from a YAML config",
              "stereomamba train configs/tiny-synthetic.yaml --out runs/tiny"),
    "benchmark": ("measure latency / FPS / peak memory of models side by side",
                  "stereomamba benchmark --model stereomamba-tiny --model sgbm --size 256x512"),
    "export": ("export a model to ONNX", "stereomamba export --model default --format onnx --size 256x512 -o m.onnx"),
    "convert": ("convert the authors' checkpoints to our format",
                "stereomamba convert --from-official ckpt.pth --layout release -o weights/"),
    "data": ("dataset tools: SCARED / StereoMIS preparation, synthetic pairs, list generation",
             "stereomamba data scared-prepare RAW OUT"),
    "demo": ("run the bundled model on a procedural stereo pair", "stereomamba demo --out demo_output"),
    "models": ("list registered models with parameters and input constraints", "stereomamba models"),
    "doctor": ("print versions, device, threads and the active scan backend", "stereomamba doctor"),
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports a wrong argument as one line and exits 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _load(name: str):  # type: ignore[no-untyped-def]
    try:
        return importlib.import_module(f"stereomamba.cli.{name}")
    except ModuleNotFoundError as e:
        if e.name == f"stereomamba.cli.{name}":
            return None
        raise


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    from stereomamba import __version__

    parser = _Parser(prog="stereomamba", description="StereoMamba stereo disparity toolkit.",
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"stereomamba {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (help_text, example) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=f"{help_text}.\n\nexample:\n  {example}",
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        # only the chosen subcommand's module is imported (keeps start-up fast)
        if only == name:
            module = _load(name)
            if module is not None:
                module.configure(p)
            else:
                p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


@contextlib.contextmanager
def _one_line_warnings(command: str) -> Iterator[None]:
    """Warnings as one line naming the command, not Python's file:line plus the source line,
    which tell a command-line user nothing (STEREOMAMBA_DEBUG=1 keeps Python's format)."""
    import os
    import warnings

    previous = warnings.formatwarning
    if not os.environ.get("STEREOMAMBA_DEBUG"):
        def formatted(message, category, filename, lineno, line=None):  # type: ignore[no-untyped-def]
            return f"stereomamba {command}: warning: {message}\n"

        warnings.formatwarning = formatted
    try:
        yield
    finally:
        warnings.formatwarning = previous


def _library_errors() -> tuple[type[BaseException], ...]:
    """Error types of libraries already loaded that reach users with a readable message (OpenCV's
    cv2.error on values it cannot handle); loaded ones only, to keep the CLI's start fast."""
    cv2 = sys.modules.get("cv2")
    return (cv2.error,) if cv2 is not None and isinstance(getattr(cv2, "error", None), type) else ()


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in argv if a in COMMANDS), None)
    parser = build_parser(only=chosen)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = _load(args.command)
    if module is None:
        sys.stderr.write(f"stereomamba {args.command}: not implemented yet in this version\n")
        return 2
    try:
        with _one_line_warnings(args.command):
            return int(module.run(args) or 0)
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return 130
    except (ValueError, KeyError, OSError, RuntimeError, *_library_errors()) as e:  # OSError: files
        # user-facing errors: one clear line, no traceback (set STEREOMAMBA_DEBUG=1 for one)
        import os

        if os.environ.get("STEREOMAMBA_DEBUG"):
            raise
        msg = str(e).strip("'\"") if isinstance(e, KeyError) else str(e)
        action = getattr(args, "action", None)  # e.g. "data scared-prepare"
        where = f"{args.command} {action}" if isinstance(action, str) and action else args.command
        sys.stderr.write(f"stereomamba {where}: error: {msg}\n")
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
