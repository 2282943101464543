"""Where a recording goes (`--rerun MODE`): the file, a native viewer we spawn or find, a gRPC server we connect
to, or a web viewer we serve; and the probes that decide it (a display, an open port, a free port).

Every live mode also writes the file (a tee), and a viewer that is not there costs one warning line and falls
back to `save`, never the run.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vidimit.errors import InputError

MODES = ("save", "spawn", "connect", "serve", "off")
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
APP_ID = "vidimit"
SPAWN_PORT = 9876
SPAWN_WAIT_S = 10.0  # how long a freshly spawned native viewer may take to listen before we fall back to save


@dataclass
class Sinks:
    """What `open_sinks` opened: the rerun sinks, the mode it achieved (a live mode may fall back to "save"), the
    gRPC URL streamed to and the web viewer's URL, if any."""

    sinks: list[Any] = field(default_factory=list)
    mode: str = "save"
    url: str | None = None
    web_url: str | None = None


def open_sinks(rr: Any, mode: str, rrd_path: Path | None, url: str | None) -> Sinks:
    """The sinks of `mode` for a recording saved to `rrd_path` (None: no file). `rr` is the rerun module."""
    files = [rr.FileSink(rrd_path)] if rrd_path is not None else []
    if mode == "save":
        return Sinks(files)
    if mode == "spawn":
        grpc = spawn_native(rrd_path)
        if grpc is None:
            return Sinks(files)
        return Sinks([rr.GrpcSink(grpc), *files], "spawn", grpc)
    if mode == "connect":
        full, host, port = parse_url(url or DEFAULT_URL)
        if not port_open(host, port):
            if not files:
                raise InputError(f"no rerun viewer listening at {full} (start one with `rerun`), and no run "
                                 "folder to save to instead")
            warn(f"no rerun viewer listening at {full}; saving to {rrd_path} instead "
                 f"(open it later with: vidimit inspect {rrd_path.parent})")
            return Sinks(files)
        return Sinks([rr.GrpcSink(full), *files], "connect", full)
    if mode == "serve":
        grpc_port = free_port(9876)
        server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port)
        web_port = free_port(9090)
        while web_port == grpc_port:  # the gRPC server binds only in set_sinks, so free_port may offer it
            web_port = free_port()
        try:
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=server.uri)
        except Exception as e:  # a viewer that cannot start must not cost the run
            if not files:
                raise InputError(f"could not serve the web viewer ({e}) and there is no run folder to save "
                                 "to instead") from None
            warn(f"could not serve the web viewer ({e}); saving to {rrd_path} instead")
            return Sinks(files)
        web_url = web_viewer_url(web_port, server.uri)
        where = f"; also saved to {rrd_path}" if rrd_path else ""
        warn(f"web viewer at {web_url} (live while this command runs{where})")
        return Sinks([server, *files], "serve", server.uri, web_url)
    raise InputError(f"unknown --rerun mode {mode!r}; choose one of {', '.join(MODES)}")


def spawn_native(rrd_path: Path | None) -> str | None:
    """Start the native viewer (or reuse one already listening on SPAWN_PORT) and return its gRPC URL; None:
    save instead (no display, or the viewer did not start), after one warning line."""
    target = rrd_path if rrd_path is not None else "nowhere"
    if not has_display():
        if rrd_path is None:
            raise InputError("--rerun spawn needs a display (no DISPLAY or WAYLAND_DISPLAY) and there is no "
                             "run folder to save to instead")
        warn(f"no display (DISPLAY/WAYLAND_DISPLAY unset), so no live viewer; saving to {target} instead "
             f"(open it later with: vidimit inspect {target.parent})")
        return None
    url = f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"
    if port_open("127.0.0.1", SPAWN_PORT, 0.3):
        return url  # a viewer is already open: stream into it
    if not display_reachable():
        # rerun listens on its port ~50 ms before it fails to open the window, so a viewer started on a display
        # that is not there can look started (and lose what is streamed to it) when the machine is busy
        warn(f"the rerun viewer did not start (the display in DISPLAY/WAYLAND_DISPLAY does not answer); saving to "
             f"{target} instead (open it later with: vidimit inspect {target.parent})")
        return None
    env = dict(os.environ, RERUN_APP_ONLY="true")
    try:
        proc = subprocess.Popen(
            [str(rerun_executable()), "--port", str(SPAWN_PORT), "--expect-data-soon", "--memory-limit", "75%"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=env, start_new_session=True,
        )
    except (OSError, InputError) as e:
        warn(f"could not start the rerun viewer ({e}); saving to {target} instead")
        return None
    deadline = time.monotonic() + SPAWN_WAIT_S
    while time.monotonic() < deadline:
        if port_open("127.0.0.1", SPAWN_PORT, 0.2) and proc.poll() is None:
            return url
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    code = proc.poll()
    why = f"it exited with code {code}" if code is not None else f"it did not listen within {SPAWN_WAIT_S:.0f} s"
    warn(f"the rerun viewer did not start ({why}); saving to {target} instead")
    if code is None:
        proc.terminate()
    return None


def has_display() -> bool:
    """True where a native window can open: macOS and Windows always; elsewhere only with X11 or Wayland."""
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def display_reachable() -> bool:
    """Whether the display that DISPLAY / WAYLAND_DISPLAY names answers: its socket accepts a connection (a local
    X server's /tmp/.X11-unix/X<n>, as a file or Linux's abstract name; TCP 6000+n for host:n; the Wayland
    socket in XDG_RUNTIME_DIR). macOS and Windows: always. A display given in a form not known here: True."""
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    wayland = os.environ.get("WAYLAND_DISPLAY")
    if wayland:
        path = wayland if os.path.isabs(wayland) else os.path.join(os.environ.get("XDG_RUNTIME_DIR", ""), wayland)
        if _unix_socket_answers(path):
            return True
    display = os.environ.get("DISPLAY", "")
    if not display:
        return False
    host, sep, rest = display.rpartition(":")
    number = rest.split(".")[0]
    if not sep or not number.isdigit():
        return True
    if host in ("", "unix"):
        path = f"/tmp/.X11-unix/X{number}"
        return _unix_socket_answers(path) or _unix_socket_answers("\0" + path)
    return port_open(host, 6000 + int(number), 0.5)


def _unix_socket_answers(path: str) -> bool:
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            s.connect(path)
            return True
    except OSError:
        return False


def rerun_executable() -> Path:
    """The viewer binary shipped in the rerun-sdk wheel (found without relying on PATH)."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        raise InputError("the rerun viewer is not installed (pip install 'rerun-sdk>=0.41,<0.42')")
    exe = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if not exe.is_file():
        raise InputError(f"the rerun viewer binary is missing at {exe}; reinstall rerun-sdk")
    return exe


def parse_url(url: str) -> tuple[str, str, int]:
    """A gRPC viewer address -> (url, host, port). Accepts a full `rerun+http://host:port/proxy` URL, host:port,
    or a bare port."""
    raw = url.strip()
    if raw.isdigit():
        raw = f"rerun+http://127.0.0.1:{raw}/proxy"
    elif "://" not in raw:
        raw = f"rerun+http://{raw}/proxy"
    parts = urllib.parse.urlsplit(raw)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise InputError(f"--rerun-url {url!r} is not a rerun gRPC address; expected e.g. {DEFAULT_URL}")
    try:
        port = parts.port or (443 if parts.scheme in ("rerun", "rerun+https") else 9876)
    except ValueError:
        raise InputError(f"--rerun-url {url!r} has a bad port; expected e.g. {DEFAULT_URL}") from None
    path = parts.path or "/proxy"
    return urllib.parse.urlunsplit((parts.scheme, parts.netloc, path, "", "")), parts.hostname, port


def port_open(host: str, port: int, timeout_s: float = 1.0) -> bool:
    """Is something accepting TCP connections there? A probe, so that `connect` never blocks ~10 s on nothing."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def free_port(preferred: int | None = None) -> int:
    """`preferred` if it is free on localhost, else any free port."""
    for p in ([preferred] if preferred else []) + [0]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise OSError("no free port on 127.0.0.1")  # pragma: no cover - bind(0) does not fail


def web_viewer_url(web_port: int, grpc_url: str) -> str:
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def warn(msg: str) -> None:
    sys.stderr.write(f"vidimit viewer: {msg}\n")
    sys.stderr.flush()


def check_writable(run_dir: Path) -> None:
    from vidimit.runs import ensure_writable_dir

    ensure_writable_dir(run_dir, "choose another --out or --rerun off")
