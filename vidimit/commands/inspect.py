"""`vidimit inspect RUN [--summary]`: open a run's rerun recording, or say what it holds without a viewer."""

from __future__ import annotations

import argparse

DESCRIPTION = """\
Open RUN/run.rrd (and RUN's other recordings: run-resumed.rrd after a --resume, eval.rrd or eval/run.rrd from
a standalone `vidimit evaluate`) in the rerun viewer, which opens on run.rrd with the others in its sources
panel: the native viewer where a display exists, else a web viewer served on localhost whose URL is printed
(open it in a browser; Ctrl-C stops it). The viewer shows these files only. RUN may also be an .rrd file.
--summary prints the entities, their row counts and time ranges without starting any viewer. A missing or
corrupt recording: one line, exit code 2."""


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("inspect", help="open a run's rerun recording (or --summary)", description=DESCRIPTION)
    p.add_argument("run", metavar="RUN", help="a run folder (holding run.rrd) or an .rrd file")
    p.add_argument("--summary", action="store_true", help="print what the recording holds; start no viewer")
    p.add_argument("--json", action="store_true", help="with --summary: print it as JSON")
    p.add_argument("--web", action="store_true", help="serve the web viewer even where a display exists")
    p.add_argument("--port", type=int, default=9090, help="web viewer port (default 9090, or a free one if taken)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vidimit.viewer.replay import inspect_command

    return inspect_command(args.run, summary=args.summary, as_json=args.json, web=args.web, port=args.port)
