"""The vidimit CLI as a user runs it, for the tests that need a real process: a subprocess that gets Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

ENV = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1"}
VIDIMIT = [sys.executable, "-m", "vidimit.cli"]


def cli(*args: object, timeout: float = 300, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """`vidimit ARGS` to its end, its output captured (headless SDL unless `env` says otherwise)."""
    return subprocess.run([*VIDIMIT, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env=env or ENV)


def record(out: object, env_id: str, episodes: int, seed: int, max_steps: int) -> None:
    """Expert videos (and their truth/) of a built-in game into `out`, as a user records them."""
    r = cli("record", "--env", env_id, "--episodes", episodes, "--seed", seed, "--max-steps", max_steps,
            "--out", out, "--quiet")
    assert r.returncode == 0, r.stderr


def one_line_exit_2(r: subprocess.CompletedProcess) -> None:
    """Bad input as the project promises it: exit code 2 and one line on stderr, no traceback."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr


def interrupt_cli(args: Sequence[str], ready: Callable[[], bool], timeout: float = 240,
                  poll: float = 0.2, env: dict[str, str] | None = None) -> tuple[int, str]:
    """Start `vidimit ARGS`, wait until `ready()` says the moment has come, send SIGINT; -> (exit code, stderr).

    SIGINT goes back to its default in the child: a suite started in the background of a non-interactive shell
    (`make test &`) runs with SIGINT ignored, which every child inherits, and the CLI would then not see Ctrl-C.
    """
    p = subprocess.Popen([*VIDIMIT, *map(str, args)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env or ENV,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + timeout
    while time.time() < deadline and p.poll() is None:
        if ready():
            break
        time.sleep(poll)
    assert p.poll() is None, "the command ended before the test could interrupt it"
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    return p.returncode, err
