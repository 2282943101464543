import subprocess
import sys


def _run(*args):
    return subprocess.run([sys.executable, "-m", "vidimit.cli", *args], capture_output=True, text=True, timeout=60)


def test_help_lists_commands():
    r = _run("--help")
    assert r.returncode == 0
    assert "COMMAND" in r.stdout


def test_unknown_command_is_one_line_exit_2():
    r = _run("no-such-command")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "invalid choice" in r.stderr
    assert "Traceback" not in r.stderr
