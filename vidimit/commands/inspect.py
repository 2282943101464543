"""`vidimit inspect RUN [--summary]`: open a run's rerun recording, or say what it holds without a viewer."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DESCRIPTION = """\
Open RUN/run.rrd (and RUN's other recordings: run-resumed.rrd after a --resume, eval.rrd or eval/run.rrd from
a standalone `vidimit evaluate`) in the rerun viewer: the native
viewer where a display exists, else a web viewer served on localhost whose URL is printed (open it in a browser;
Ctrl-C stops it). RUN may also be an .rrd file. --summary prints the entities, their row counts and time ranges
without starting any viewer. A missing or corrupt recording: one line, exit code 2."""


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("inspect", help="open a run's rerun recording (or --summary)", description=DESCRIPTION)
    p.add_argument("run", metavar="RUN", help="a run folder (holding run.rrd) or an .rrd file")
    p.add_argument("--summary", action="store_true", help="print what the recording holds; start no viewer")
    p.add_argument("--json", action="store_true", help="with --summary: print it as JSON")
    p.add_argument("--web", action="store_true", help="serve the web viewer even where a display exists")
    p.add_argument("--port", type=int, default=9090, help="web viewer port (default 9090, or a free one if taken)")
    p.set_defaults(func=run)


def recordings_of(target: str) -> list[Path]:
    """RUN -> RUN/run.rrd first, then RUN's other recordings (run-resumed.rrd after a --resume, a standalone
    evaluate's eval.rrd or eval/run.rrd); an .rrd path -> [it]."""
    from vidimit.errors import InputError

    p = Path(target)
    if p.is_dir():
        files = sorted((f for f in [*p.glob("*.rrd"), *(p / "eval").glob("*.rrd")]
                        if f.is_file() and not f.name.startswith(".")),
                       key=lambda f: (f.parent != p, f.name != "run.rrd", str(f)))
        if not files:
            raise InputError(f"{p}/run.rrd: no such recording (the run was made with --rerun off, or is not a run "
                             "folder); `vidimit learn ... --rerun save` writes one")
        return files
    if p.suffix == ".rrd" or p.is_file():
        if not p.is_file():
            raise InputError(f"{p}: no such recording")
        return [p]
    raise InputError(f"{p}: no such run folder or .rrd file")


def _fmt_range(lo: int, hi: int) -> str:
    return f"{lo}" if lo == hi else f"{lo}..{hi}"


def print_summary(summaries: list, as_json: bool) -> None:
    if as_json:
        out = [{
            "path": str(s.path), "bytes": s.n_bytes, "recording_ids": s.recording_ids, "has_footer": s.has_footer,
            "blueprint_views": s.blueprint_views, "log_time_s": round(s.log_time_s, 3),
            "entities": {k: {"rows": e.rows, "static_rows": e.static_rows,
                             "timelines": {t: list(r) for t, r in (e.timelines or {}).items()}}
                         for k, e in s.entities.items()},
        } for s in summaries]
        print(json.dumps(out, indent=2))
        return
    for s in summaries:
        footer = "" if s.has_footer else "; no footer (the run was interrupted: what was flushed is kept)"
        print(f"{s.path}: {s.n_bytes / 1e6:.1f} MB, recording {', '.join(s.recording_ids)}, logged over "
              f"{s.log_time_s:.1f} s{footer}")
        bp = f"{len(s.blueprint_views)} views/containers" if s.blueprint_views else "none stored"
        print(f"blueprint: {bp}")
        width = max([len(k) for k in s.entities] + [6])
        print(f"  {'entity':<{width}}  {'rows':>7}  time range")
        for k, e in s.entities.items():
            if k.startswith("/__"):
                continue  # rerun's own recording properties
            ranges = ", ".join(f"{t} {_fmt_range(*r)}" for t, r in sorted((e.timelines or {}).items()))
            if not ranges:
                ranges = "static" if e.static_rows else "-"
            print(f"  {k:<{width}}  {e.rows:>7}  {ranges}")


def _serve_web(files: list[Path], port: int) -> int:
    """`rerun FILES --web-viewer` on localhost only, on free ports; runs until Ctrl-C."""
    import signal
    import subprocess
    import tempfile

    from vidimit.viewer import free_port, rerun_executable, web_viewer_url

    web_port = free_port(port)
    grpc_port = free_port(9876 if web_port != 9876 else None)
    cmd = [str(rerun_executable()), *map(str, files), "--web-viewer", "--web-viewer-port", str(web_port),
           "--port", str(grpc_port), "--bind", "127.0.0.1"]
    url = web_viewer_url(web_port, f"rerun+http://127.0.0.1:{grpc_port}/proxy")
    def _stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)  # a `kill` of inspect must not leave the server running
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log)
        print(f"serving {', '.join(map(str, files))} at {url}  (open it in a browser; Ctrl-C stops)", flush=True)
        try:
            code = proc.wait()
        except KeyboardInterrupt:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
            print("stopped", flush=True)
            return 0
        if code != 0:
            log.seek(0)
            lines = [ln for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
            sys.stderr.write(f"vidimit inspect: the rerun web viewer exited with code {code}"
                             f"{': ' + lines[-1] if lines else ''}\n")
            return 1
    return 0


def run(args: argparse.Namespace) -> int:
    import subprocess

    from vidimit.viewer import has_display, read_rrd_summary, rerun_executable

    files = recordings_of(args.run)
    summaries = [read_rrd_summary(f) for f in files]  # also rejects a corrupt file before any viewer starts
    if args.summary:
        try:
            print_summary(summaries, args.json)
            sys.stdout.flush()
        except BrokenPipeError:  # `vidimit inspect RUN --summary | head`: the reader has what it wanted
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    if has_display() and not args.web:
        code = subprocess.call([str(rerun_executable()), *map(str, files)])
        if code == 0:
            return 0
        sys.stderr.write(f"vidimit inspect: the native viewer exited with code {code}; serving a web viewer\n")
    return _serve_web(files, args.port)
