"""t2s: multi-sensor 3D visual grounding workbench (one subcommand per module, imported when used).

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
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


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.run(args) or 0)
