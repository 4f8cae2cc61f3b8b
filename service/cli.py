"""`orinet` command line: a thin shell over the typed function API.

Subcommands live in their own modules, each exposing `add_arguments(parser)` and `run(args) -> int`:
evaluate, score, calibrate, serve (torch-free, under `service.commands`), train (`training.cli`,
needs the `train` extra) and export (`export.cli`, needs the `train` extra).

Errors map to exit codes here, in one place: 0 ok, 2 bad usage/option, 3 bad data, 4 model,
5 calibration, 1 anything else raised on purpose.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from service.errors import CalibrationError, ConfigError, DataFormatError, ModelError, OriNetError

COMMANDS = {
    "evaluate": ("service.commands.evaluate", "score EuRoC sequences with baselines and models (Tables IV and V)"),
    "score": ("service.commands.score", "score an external estimate CSV against ground truth"),
    "calibrate": ("service.commands.calibrate", "GA gyro-bias calibration of a model on a segment"),
    "serve": ("service.commands.serve", "start the web service"),
    "train": ("training.cli", "train an OriNet model (needs the train extra: torch)"),
    "export": ("export.cli", "export a training run to ONNX + model card (needs the train extra)"),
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


def build_parser() -> tuple[argparse.ArgumentParser, dict]:
    parser = argparse.ArgumentParser(prog="orinet", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    modules = {}
    argv = sys.argv[1:]
    for name, (modname, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        # Import only the module of the command being run (train/export pull in torch).
        if argv and argv[0] == name:
            try:
                mod = importlib.import_module(modname)
            except ModuleNotFoundError as exc:
                parser.error(f"'{name}' needs a module that is not installed ({exc.name}); "
                             "install the extra: pip install -e '.[train]'")
            mod.add_arguments(p)
            modules[name] = mod
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    parser, modules = build_parser()
    args = parser.parse_args()
    try:
        return int(modules[args.command].run(args) or 0)
    except OriNetError as exc:
        print(f"orinet {args.command}: error: {exc}", file=sys.stderr)
        return _exit_code(exc)


if __name__ == "__main__":
    sys.exit(main())
