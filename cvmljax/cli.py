"""The `cvml` command line: argument parsing only; each subcommand lives in cvmljax/commands/.

Every command module defines `HELP` (one line), `EXAMPLE` (a shell example for --help),
`add_arguments(parser)` and `run(args) -> int`. Modules are imported only when their command
runs, so `cvml --help` is fast and nothing here imports pyrender.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

# name -> module under cvmljax.commands (dashes become underscores)
COMMANDS = (
    "synth",
    "inspect",
    "prep",
    "train-ae",
    "encode",
    "train-heads",
    "evaluate",
    "tsne",
    "export",
    "predict",
    "track",
    "demo",
)


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _module(name: str):
    return importlib.import_module(f"cvmljax.commands.{name.replace('-', '_')}")


def available_commands() -> list[str]:
    return [
        name for name in COMMANDS if importlib.util.find_spec(f"cvmljax.commands.{name.replace('-', '_')}") is not None
    ]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cvml", description="CVML-Pose in JAX: model-free 6D pose from a single RGB crop."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in available_commands():
        if only is not None and name != only:
            # Register a bare entry so `cvml --help` lists it without importing its module.
            sub.add_parser(name, add_help=False)
            continue
        module = _module(name)
        cmd = sub.add_parser(
            name,
            help=module.HELP,
            description=module.HELP,
            epilog=f"example:\n  {module.EXAMPLE}",
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    wanted = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only=wanted if wanted in COMMANDS else None)
    if wanted not in COMMANDS:
        # `cvml --help` or a typo: build every command's help so the listing is complete.
        parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("cvml: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"cvml {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
