"""`orinet` command line: a thin shell over the typed function API.

Subcommands live in their own modules, each exposing `add_arguments(parser)` and `run(args) -> int`:
evaluate, estimate, score, calibrate, serve (torch-free, under `service.commands`), train (`training.cli`,
needs the `train` extra) and export (`export.cli`, needs the `train` extra).

Errors map to exit codes here, in one place: 0 ok, 2 bad usage/option, 3 bad data, 4 model,
5 calibration, 1 anything else raised on purpose.
"""

from __future__ import annotations

import argparse
import sys
from types import ModuleType

from service.commands import calibrate, estimate, evaluate, score, serve
from service.errors import CalibrationError, ConfigError, DataFormatError, ModelError, OriNetError
from service.version import package_version

COMMANDS: dict[str, tuple[ModuleType, str]] = {
    "evaluate": (evaluate, "score EuRoC sequences with baselines and models (Tables IV and V)"),
    "estimate": (estimate, "orientation of a recording without ground truth (IMU CSV, ASL folder/zip, ROS bag)"),
    "score": (score, "score an external estimate CSV against ground truth"),
    "calibrate": (calibrate, "gyro-bias calibration of a model on a segment (the GA, or the closed form)"),
    "serve": (serve, "start the web service"),
}

# Commands that need the `train` extra (torch): imported only when run, by `_torch_command`.
TORCH_COMMANDS: dict[str, str] = {
    "train": "train an OriNet model (needs the train extra: torch)",
    "export": "export a training run to ONNX + model card (needs the train extra)",
}

EXIT_CODES: dict[type[OriNetError], int] = {
    ConfigError: 2,
    DataFormatError: 3,
    ModelError: 4,
    CalibrationError: 5,
}


def _exit_code(exc: OriNetError) -> int:
    for cls, code in EXIT_CODES.items():
        if isinstance(exc, cls):
            return code
    return 1


def _torch_command(parser: argparse.ArgumentParser, name: str) -> ModuleType:
    """`training.cli` or `export.cli`; without the train extra (or outside a full checkout, as in the
    Docker image) a usage error that says what to install."""
    try:
        if name == "train":
            from training import cli as mod
        else:
            from export import cli as mod
    except ModuleNotFoundError as exc:
        parser.error(f"'{name}' needs a module that is not installed ({exc.name}); "
                     "install the extra: pip install -e '.[train]'")
    return mod


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser; each subcommand's parser has its module's `run` as the default `handler`. A torch
    command's module is imported only when `argv` runs it."""
    parser = argparse.ArgumentParser(prog="orinet", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"orinet {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (mod, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        mod.add_arguments(p)
        p.set_defaults(handler=mod.run)
    for name, help_text in TORCH_COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        if argv and argv[0] == name:
            mod = _torch_command(parser, name)
            mod.add_arguments(p)
            p.set_defaults(handler=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except OriNetError as exc:
        print(f"orinet {args.command}: error: {exc}", file=sys.stderr)
        return _exit_code(exc)


if __name__ == "__main__":
    sys.exit(main())
