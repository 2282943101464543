"""`vidimit record | detect | learn | evaluate | compare | inspect`.

Each subcommand lives in `vidimit/commands/<name>.py` with `add_parser(subparsers)` and
`run(args) -> int`: it parses its arguments and calls one public function of the pipeline, which it imports
inside `run` with its heavy dependencies (torch, cv2, rerun), so that `vidimit --help` and a usage error answer
at once. This module owns the one error policy: an `InputError` or a usage error is one line on stderr and
exit code 2; Ctrl-C is exit 130.
"""

from __future__ import annotations

import argparse
import sys

from vidimit import __version__
from vidimit.commands import compare, detect, evaluate, inspect, learn, record
from vidimit.errors import InputError

COMMANDS = (record, detect, learn, evaluate, compare, inspect)  # in the order `vidimit --help` lists them


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error in one line (argparse prints the whole usage block)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vidimit", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"vidimit {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        sys.stderr.write(f"vidimit {args.command}: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"\nvidimit {args.command}: interrupted; what was finished is kept\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
