import os
import subprocess
import sys
import time

import pytest

from avatarposer import atomic


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_atomic_path_replaces_the_target_only_when_complete(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic.atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    atomic.write_text(target, "new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_temporary_names_keep_the_suffix_and_name_the_writer(tmp_path):
    with atomic.atomic_path(tmp_path / "ckpt.pt") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".pt")
        assert tmp.name.startswith(f".ckpt.pt.atomic-{os.getpid()}-")
        assert atomic._TEMP_NAME.match(tmp.name)
        tmp.write_bytes(b"x")


def test_stale_temporaries_are_removed_on_the_next_write_into_the_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(atomic, "_swept", set())
    dead = tmp_path / f".ckpt.pt.atomic-{_dead_pid()}-abc123.pt"  # a writer killed mid-save
    old = tmp_path / f".log.csv.atomic-{os.getpid()}-def456.csv"  # a live pid, untouched for two hours
    fresh = tmp_path / f".a.npz.atomic-{os.getpid()}-ghi789.npz"  # a write in progress
    unrelated = tmp_path / ".ckpt.pt.backup"
    for p in (dead, old, fresh, unrelated):
        p.write_bytes(b"partial")
    two_hours_ago = time.time() - 2 * atomic.STALE_SECONDS
    os.utime(old, (two_hours_ago, two_hours_ago))
    atomic.write_text(tmp_path / "new.txt", "done")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([fresh.name, unrelated.name, "new.txt"])
    # One sweep per folder and process: later writes do not list the folder again.
    dead.write_bytes(b"partial")
    atomic.write_text(tmp_path / "new.txt", "again")
    assert dead.exists()
    assert atomic.remove_stale_temporaries(tmp_path) == [dead]


def test_write_json_is_strict_json_with_nan_as_null(tmp_path):
    import json

    import numpy as np

    from avatarposer.atomic import write_json

    path = tmp_path / "r.json"
    write_json(path, {"a": float("nan"), "b": np.float32(1.5), "c": np.arange(2), "d": (np.int64(3), float("inf"))})
    assert json.loads(path.read_text()) == {"a": None, "b": 1.5, "c": [0, 1], "d": [3, None]}
    assert "NaN" not in path.read_text()
