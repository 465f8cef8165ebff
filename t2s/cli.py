"""t2s: multi-sensor 3D visual grounding workbench (one subcommand per module, imported when used).

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int``. A command's
own errors are printed by :func:`main` as one ``error: ...`` line on stderr (exit 2): the
project's error types (:data:`USER_ERRORS`, among them a command's refusal of its arguments
or of an output it cannot write, :class:`t2s.commands.usage.UsageError`) and Ctrl-C
(``interrupted``, exit 130); any other exception is a bug and keeps its traceback.

Config overrides (``key=value``) may stand anywhere on the line of a command that takes them
(a module with ``OVERRIDES = "<dest>"``): those argparse leaves over are added to that list.
"""
from __future__ import annotations

import argparse
import importlib
import re
import signal
import sys

# name -> (module, one-line help). Modules are imported lazily so `--help` is instant.
COMMANDS = {
    "info": ("t2s.commands.info", "statistics of a data root (frames, sensors, Table 2 layout)"),
    "show": ("t2s.commands.show", "draw one frame: image with boxes and points beside a BEV"),
    "synth": ("t2s.commands.synth", "write the synthetic tri-sensor grounding benchmark"),
    "evaluate-kitti": ("t2s.commands.evaluate_kitti", "VoD protocol on KITTI-format folders"),
    "train": ("t2s.commands.train", "train TSFormer (or an ablation) from a config preset"),
    "evaluate": ("t2s.commands.evaluate", "evaluate a checkpoint on a split"),
    "sweep": ("t2s.commands.sweep", "run a notebook over a parameter grid with papermill"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m t2s", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == only:
            importlib.import_module(module).add_arguments(p)
    return parser


#: "module:class" of the exceptions that report bad input (a file, an option, an argument):
#: printed as one line. Looked up only in modules already imported (a command that never
#: imported a module cannot have raised its error), so the CLI stays quick to start.
USER_ERRORS = ("t2s.errors:DataError", "t2s.config:ConfigError",
               "t2s.engine.checkpoint:CheckpointError", "t2s.models.text:TextEncoderError",
               "t2s.sweep:SweepError", "t2s.commands.usage:UsageError")


def user_error_types() -> tuple:
    types = []
    for spec in USER_ERRORS:
        module, name = spec.split(":")
        typ = getattr(sys.modules.get(module), name, None)
        if isinstance(typ, type):
            types.append(typ)
    return tuple(types)


def one_line(exc: BaseException) -> str:
    """An error message on one line (the lines of a multi-line message joined by "; ")."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return "; ".join(lines) or type(exc).__name__


#: a dotted config override, ``train.lr=3e-4`` (not a path such as ``runs/a=1``)
OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*=")


def main(argv=None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("interrupted (Ctrl-C)", file=sys.stderr)
        return 128 + signal.SIGINT
    except Exception as e:
        if isinstance(e, user_error_types()):
            print(f"error: {one_line(e)}", file=sys.stderr)
            return 2
        raise


def _main(argv) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    parser = build_parser(command)
    args, extra = parser.parse_known_args(argv)
    if args.command is None:
        if extra:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        parser.print_help()
        return 0
    module = importlib.import_module(COMMANDS[args.command][0])
    dest = getattr(module, "OVERRIDES", None)
    # key=value overrides after an option (`... data.root=X --out R train.max_steps=3`):
    # argparse fills the positional list once and leaves the later ones over
    overrides = [a for a in extra if dest and OVERRIDE.match(a)]
    unknown = [a for a in extra if a not in overrides]
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if overrides:
        setattr(args, dest, list(getattr(args, dest) or []) + overrides)
    return int(module.run(args) or 0)
