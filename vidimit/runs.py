"""The run folder and atomic writes.

Everything vidimit writes goes through these helpers so that an interrupted run (Ctrl-C, a crash,
a full disk) never leaves a half-written file where a good one stood: each file is written to a
temporary name in the same folder, flushed, and renamed over the target (rename is atomic on POSIX).

The run folder's life is here too, for every kind of run (videos and state demos): `new_run_dir` (a new
one, or --force-new over an old run), `read_run_config` (what --resume continues), and the resume state:
`write_state` / `resume_state` (RUN/state.json) and `commit_checkpoint` (RUN/checkpoint/, one rename).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.errors import InputError

STATE_FILE = "state.json"  # the last completed stage of a run, written last (atomically)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it over `path`, on failure remove it.

    For writers that insist on a file name (cv2.VideoWriter, rerun). `suffix` keeps the extension
    some writers need to pick a format (defaults to the target's suffix).
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{target.name}.", suffix=(target.suffix if suffix is None else suffix), dir=target.parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; the result should look like any other file
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write `data` to `path` atomically (fsync'd temp file, then rename)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def atomic_save_npz(path: str | os.PathLike[str], **arrays: np.ndarray) -> None:
    """np.savez_compressed, atomically."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_torch_save(path: str | os.PathLike[str], obj: Any) -> None:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_npz(path: str | os.PathLike[str], required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Load an .npz into a dict, with a clear error for a missing, corrupt or incomplete file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        with np.load(p, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError, OSError, EOFError ...
        raise InputError(f"{p}: not a readable .npz file ({type(e).__name__}: {e})") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise InputError(f"{p}: missing array(s) {', '.join(missing)} (has {', '.join(sorted(out))})")
    return out


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def ensure_writable_dir(path: str | os.PathLike[str], advice: str = "choose another --out") -> Path:
    """Create folder `path` if needed and prove it can be written to (a probe file), before any real work.

    `advice` ends the one-line error: what the user can do instead.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder; {advice}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".vidimit-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputError(f"{out} is not writable ({e.strerror}); {advice}") from None
    return out


def check_output_dir(path: str | os.PathLike[str], force: bool = False) -> Path:
    """Make sure `path` can be written to: create it, or refuse a non-empty one without `force`."""
    out = Path(path)
    if out.is_dir() and any(out.iterdir()) and not force:
        raise InputError(f"{out} is not empty; choose another --out or pass --force")
    return ensure_writable_dir(out)


def load_torch_checkpoint(path: str | os.PathLike[str], fmt: str, kind: str,
                          names: Sequence[str] | None = None) -> dict[str, Any]:
    """torch.load a vidimit checkpoint dict whose "format" is `fmt`, with one-line errors naming `kind`.

    Missing, unreadable (truncated, not a torch file) and foreign checkpoints each say so, and so does one
    made for other phi components than `names` (when given; the checkpoint's own are under "names").
    Building the model from the dict stays with its stage module.
    """
    import torch

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such {kind} checkpoint")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle / zip errors, truncated files, EOFError ...
        raise InputError(f"{p}: not a readable {kind} checkpoint ({type(e).__name__})") from None
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        raise InputError(f"{p}: not a vidimit {kind} checkpoint")
    if names is not None and tuple(ck.get("names") or ()) != tuple(names):
        raise InputError(f"{p}: {kind} was fit on phi {tuple(ck.get('names') or ())}, but this data has phi "
                         f"{tuple(names)}")
    return ck


class MetricsLog:
    """Append-only `metrics.jsonl`: one JSON object per line, `{"metric": "stage/name", "step": n, "value": x}`.

    Appends are flushed line by line, so a Ctrl-C loses at most the line being written; readers skip
    a torn last line.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - lives as long as the run

    def log(self, metric: str, value: float, step: int, **extra: Any) -> None:
        if "/" not in metric:
            raise ValueError(f"metric names are 'stage/metric', got {metric!r}")
        row = {"metric": metric, "step": int(step), "value": float(value), "time": round(time.time(), 3)}
        row.update(extra)
        self._f.write(json.dumps(row, default=_json_default) + "\n")
        self._f.flush()

    def restart(self, stages: Sequence[str], step: int = 0) -> None:
        """Mark that these stages start over from `step` (refine restarts from the clone on `--resume`): readers
        asked for the last attempt drop those stages' earlier rows from that step on."""
        self.log("run/restart", 0.0, step, restart=list(stages))  # a row as any other, for readers that skip marks

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_metrics(path: str | os.PathLike[str], last_attempt: bool = False) -> dict[str, list[tuple[int, float]]]:
    """Read `metrics.jsonl` back as {metric: [(step, value), ...]}, skipping a torn last line.

    last_attempt: a curve of what the run's outcome came from, not a zig-zag between an interrupted try and the
    resumed one: at a restart mark (`MetricsLog.restart`) the named stages' rows from its step on are dropped, and
    where a metric's step goes back (a `--resume` re-runs a cycle from its checkpoint, logging those steps again)
    its rows from that step on are replaced by the new ones.
    """
    out: dict[str, list[tuple[int, float]]] = {}
    p = Path(path)
    if not p.is_file():
        return out
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if "restart" in row:  # a restart mark, not a metric
            if last_attempt:
                for m, rs in out.items():
                    if m.split("/", 1)[0] in row["restart"]:
                        rs[:] = [r for r in rs if r[0] < int(row["step"])]
            continue
        rows = out.setdefault(row["metric"], [])
        step = int(row["step"])
        if last_attempt and rows and step < rows[-1][0]:
            rows[:] = [r for r in rows if r[0] < step]
        rows.append((step, float(row["value"])))
    return out


def parse_kv(pairs: list[str] | None) -> Mapping[str, Any]:
    """Parse `K=V` flags; V is read as a Python literal where it is one (False, 3, 0.5, 'x'), else a string."""
    import ast

    out: dict[str, Any] = {}
    for item in pairs or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip() or not key.strip().isidentifier():
            raise InputError(f"bad K=V argument {item!r}: expected NAME=VALUE, e.g. render_fps=30")
        try:
            value: Any = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        out[key.strip()] = value
    return out


def format_rows(rows: Sequence[tuple[str, str]]) -> str:
    """(label, value) pairs as the two-column table every command prints its summary in."""
    w = max((len(k) for k, _ in rows), default=0)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


# ---------------------------------------------------------------------------------------------------------------
# The run folder: new, force-new, resume.


def new_run_dir(out: str | os.PathLike[str] | None, force_new: bool = False) -> Path:
    """The folder of a new run: `out`, or runs/<timestamp>. An existing non-empty folder is refused, unless
    `force_new` and it holds a vidimit run (config.json): then it is deleted first. Checked writable."""
    run = Path(out) if out else Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    if run.exists() and not run.is_dir():
        raise InputError(f"{run} exists and is not a folder; choose another --out")
    if run.is_dir() and any(run.iterdir()):
        if not force_new:
            raise InputError(f"{run} already exists; pass --resume {run} to continue it, --force-new to replace it, "
                             "or choose another --out")
        if not (run / "config.json").is_file():
            raise InputError(f"{run} is not a vidimit run folder (no config.json); --force-new will not delete it")
        shutil.rmtree(run)
    return check_output_dir(run)


def read_run_config(run: str | os.PathLike[str]) -> dict[str, Any]:
    """RUN/config.json of a run to --resume; one-line InputErrors for a folder that is not a run or a corrupt file."""
    run = Path(run)
    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise InputError(f"{run}: not a vidimit run folder (no config.json) to resume")
    try:
        d = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputError(f"{cfg_path}: corrupt run config ({type(e).__name__}: {e})") from None
    if not isinstance(d, dict):
        raise InputError(f"{cfg_path}: corrupt run config (not a JSON object)")
    return d


def read_state(run: str | os.PathLike[str]) -> dict[str, Any]:
    """RUN/state.json, or {} when there is none."""
    p = Path(run) / STATE_FILE
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{p}: unreadable resume state ({e}); start a new run with another --out") from None


def write_state(run: str | os.PathLike[str], **state: Any) -> None:
    atomic_write_json(Path(run) / STATE_FILE, state)


def commit_checkpoint(run: str | os.PathLike[str], writers: Mapping[str, Callable[[Path], None]],
                      state: dict[str, Any]) -> None:
    """RUN/checkpoint/ = {name: writer(path)} + state.json, replaced as a whole by one rename.

    The files are written to checkpoint.new/, the old checkpoint is moved to checkpoint.old/ and the new one
    renamed into place, so a Ctrl-C at any point leaves one complete checkpoint (`resume_state` finds it).
    """
    run = Path(run)
    ckpt, new, old = run / "checkpoint", run / "checkpoint.new", run / "checkpoint.old"
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir()
    for name, write in writers.items():
        write(new / name)
    atomic_write_json(new / STATE_FILE, state)
    shutil.rmtree(old, ignore_errors=True)
    if ckpt.exists():
        ckpt.rename(old)
    new.rename(ckpt)
    shutil.rmtree(old, ignore_errors=True)


def resume_state(run: str | os.PathLike[str]) -> dict[str, Any]:
    """The last completed stage: the checkpoint's own state if a cycle completed, else RUN/state.json."""
    run = Path(run)
    ckpt, old = run / "checkpoint", run / "checkpoint.old"
    if not ckpt.exists() and old.exists():  # interrupted between the two renames of a commit
        old.rename(ckpt)
    if (ckpt / STATE_FILE).is_file():
        return read_state(ckpt)
    st = read_state(run)
    return {"stage": st.get("stage", "start"), "cycle": 0, "wall_seconds": st.get("wall_seconds", 0.0)} if st else {}
