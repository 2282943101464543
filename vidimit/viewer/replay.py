"""Opening a run's recordings again (`vidimit inspect`): which files, in which order, in which viewer.

The viewer is a private one: its gRPC port is a free ephemeral port, never rerun's well-known 9876 (where every
`--rerun spawn` / `--rerun connect` of any process on the machine streams), so it shows the run's files and
nothing else. The rerun viewer makes the recording it loaded LAST the active one, so run.rrd is loaded last.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from vidimit.errors import InputError
from vidimit.viewer.rrd import read_rrd_summary
from vidimit.viewer.sinks import free_port, has_display, rerun_executable, web_viewer_url


def recordings_of(target: str) -> list[Path]:
    """RUN -> RUN/run.rrd first, then RUN's other recordings (run-resumed.rrd after a --resume, a standalone
    evaluate's eval.rrd or eval/run.rrd); an .rrd path -> [it]."""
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


def load_order(files: list[Path]) -> list[Path]:
    """The order the viewer loads `files` in: the run's own recording (the first) LAST, because the rerun viewer
    shows the recording it loaded last; the others (eval, resumed) are one click away in its sources panel."""
    return [*files[1:], *files[:1]]


def _serve_web(files: list[Path], port: int) -> int:
    """`rerun FILES --web-viewer` on localhost only, on free ports; runs until Ctrl-C.

    The gRPC port is a free ephemeral one, never rerun's well-known 9876: that is where every `--rerun spawn` and
    `--rerun connect` (of any vidimit or rerun process on this machine) streams, and their recordings would
    appear in this viewer beside the run's, the newest one selected.
    """
    import signal
    import subprocess
    import tempfile

    web_port = free_port(port)
    grpc_port = free_port()
    while grpc_port == web_port:
        grpc_port = free_port()
    cmd = [str(rerun_executable()), *map(str, load_order(files)), "--web-viewer", "--web-viewer-port",
           str(web_port), "--port", str(grpc_port), "--bind", "127.0.0.1"]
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
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()  # gone (and its ports closed) before inspect says so
            print("stopped", flush=True)
            return 0
        if code != 0:
            log.seek(0)
            lines = [ln for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
            sys.stderr.write(f"vidimit inspect: the rerun web viewer exited with code {code}"
                             f"{': ' + lines[-1] if lines else ''}\n")
            return 1
    return 0


def inspect_command(target: str, *, summary: bool = False, as_json: bool = False, web: bool = False,
                    port: int = 9090) -> int:
    """`vidimit inspect RUN`: open RUN's recordings (run.rrd active) in the native viewer where a display exists
    (else, or with `web`, a web viewer on localhost until Ctrl-C); `summary` prints what they hold instead.
    Returns the exit code."""
    import subprocess

    files = recordings_of(target)
    summaries = [read_rrd_summary(f) for f in files]  # also rejects a corrupt file before any viewer starts
    if summary:
        try:
            print_summary(summaries, as_json)
            sys.stdout.flush()
        except BrokenPipeError:  # `vidimit inspect RUN --summary | head`: the reader has what it wanted
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    if has_display() and not web:
        # a private gRPC port, as for the web viewer: on 9876 this viewer would also show whatever other
        # processes stream there, and rerun would hand the files to a viewer already listening there and exit
        code = subprocess.call([str(rerun_executable()), *map(str, load_order(files)), "--port", str(free_port())])
        if code == 0:
            return 0
        sys.stderr.write(f"vidimit inspect: the native viewer exited with code {code}; serving a web viewer\n")
    return _serve_web(files, port)
