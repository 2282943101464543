import json
import os

import numpy as np
import pytest

from vidimit.errors import InputError
from vidimit.runs import (
    MetricsLog,
    atomic_path,
    atomic_save_npz,
    atomic_write_json,
    check_output_dir,
    load_npz,
    parse_kv,
    read_metrics,
)


def test_atomic_write_keeps_old_file_when_writer_fails(tmp_path):
    target = tmp_path / "summary.json"
    atomic_write_json(target, {"a": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash mid-write")
    assert json.loads(target.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # no temp file left behind


def test_atomic_file_has_normal_permissions(tmp_path):
    target = tmp_path / "x.json"
    atomic_write_json(target, [1])
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_npz_round_trip_and_errors(tmp_path):
    p = tmp_path / "t.npz"
    atomic_save_npz(p, actions=np.arange(5), pos_px=np.zeros((6, 2), np.float32))
    d = load_npz(p, required=("actions", "pos_px"))
    assert d["actions"].tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(InputError, match="missing array"):
        load_npz(p, required=("rewards",))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable"):
        load_npz(tmp_path / "bad.npz")
    with pytest.raises(InputError, match="no such file"):
        load_npz(tmp_path / "missing.npz")


def test_check_output_dir(tmp_path):
    out = check_output_dir(tmp_path / "new")
    assert out.is_dir()
    (out / "f").write_text("x")
    with pytest.raises(InputError, match="not empty"):
        check_output_dir(out)
    assert check_output_dir(out, force=True) == out
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        check_output_dir(tmp_path / "file")


def test_check_output_dir_unwritable(tmp_path):
    # A folder under a plain file can never be created, even as root (chmod does not stop root).
    (tmp_path / "plain").write_text("x")
    with pytest.raises(InputError, match="not writable"):
        check_output_dir(tmp_path / "plain" / "sub")


def test_metrics_log_round_trip_skips_torn_line(tmp_path):
    p = tmp_path / "metrics.jsonl"
    with MetricsLog(p) as m:
        m.log("policy/loss", 0.5, step=1)
        m.log("policy/loss", 0.25, step=2)
        with pytest.raises(ValueError):
            m.log("loss", 1.0, step=3)
    with open(p, "a") as f:
        f.write('{"metric": "policy/lo')  # a Ctrl-C mid-line
    assert read_metrics(p) == {"policy/loss": [(1, 0.5), (2, 0.25)]}


def test_read_metrics_last_attempt_keeps_the_resumed_curve_only(tmp_path):
    p = tmp_path / "metrics.jsonl"
    with MetricsLog(p) as m:
        for step, v in [(10, 1.0), (20, 2.0), (30, 3.0), (20, 2.5), (30, 3.5), (40, 4.5)]:  # a resume at step 20
            m.log("refine/mean_length", v, step=step)
        m.log("policy/loss", 0.5, step=5)
        m.restart(["refine"])  # refine starts over from the clone: all its rows go, other stages' stay
        m.log("refine/mean_length", 9.0, step=15)
    assert read_metrics(p)["refine/mean_length"][3] == (20, 2.5)  # as written, by default (no restart row)
    assert len(read_metrics(p)["refine/mean_length"]) == 7
    got = read_metrics(p, last_attempt=True)
    assert got == {"refine/mean_length": [(15, 9.0)], "policy/loss": [(5, 0.5)]}
    m = MetricsLog(p)
    m.log("refine/mean_length", 9.5, step=25)
    m.close()
    assert read_metrics(p, last_attempt=True)["refine/mean_length"] == [(15, 9.0), (25, 9.5)]


def test_a_step_that_goes_back_replaces_that_metrics_later_rows(tmp_path):
    p = tmp_path / "metrics.jsonl"
    with MetricsLog(p) as m:
        for step, v in [(10, 1.0), (20, 2.0), (30, 3.0), (20, 2.5), (30, 3.5), (40, 4.5)]:  # a resume at step 20
            m.log("explorer/return", v, step=step)
    assert read_metrics(p, last_attempt=True)["explorer/return"] == [(10, 1.0), (20, 2.5), (30, 3.5), (40, 4.5)]


def test_parse_kv_literals():
    assert parse_kv(["a=3", "b=0.5", "c=False", "d=hello", "e='x y'"]) == {
        "a": 3, "b": 0.5, "c": False, "d": "hello", "e": "x y"}
    for bad in ["novalue", "=3", "a b=1"]:
        with pytest.raises(InputError, match="K=V"):
            parse_kv([bad])


def test_load_torch_checkpoint_errors(tmp_path):
    from vidimit.runs import atomic_torch_save, load_torch_checkpoint

    atomic_torch_save(tmp_path / "a.pt", {"format": "vidimit-x-1", "w": [1, 2]})
    assert load_torch_checkpoint(tmp_path / "a.pt", "vidimit-x-1", "x")["w"] == [1, 2]
    with pytest.raises(InputError, match="not a vidimit y checkpoint"):
        load_torch_checkpoint(tmp_path / "a.pt", "vidimit-y-1", "y")
    (tmp_path / "cut.pt").write_bytes((tmp_path / "a.pt").read_bytes()[:40])
    with pytest.raises(InputError, match="not a readable x checkpoint"):
        load_torch_checkpoint(tmp_path / "cut.pt", "vidimit-x-1", "x")
    with pytest.raises(InputError, match="no such x checkpoint"):
        load_torch_checkpoint(tmp_path / "none.pt", "vidimit-x-1", "x")
    atomic_torch_save(tmp_path / "n.pt", {"format": "vidimit-x-1", "names": ["x", "y", "vx", "vy"]})
    assert load_torch_checkpoint(tmp_path / "n.pt", "vidimit-x-1", "x", names=("x", "y", "vx", "vy"))
    want = r"x was fit on phi \('x', 'y', 'vx', 'vy'\), but this data has phi \('x', 'y'\)"
    with pytest.raises(InputError, match=want):
        load_torch_checkpoint(tmp_path / "n.pt", "vidimit-x-1", "x", names=("x", "y"))
