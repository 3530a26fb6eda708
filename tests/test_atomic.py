"""cvmljax.core.atomic: whole files or nothing, readable modes, one writer per kind of file."""

from __future__ import annotations

import json
import os
import stat

import cv2
import numpy as np
import pytest

from cvmljax.core import atomic
from cvmljax.data import shards


def test_each_writer_round_trips(tmp_path):
    atomic.write_bytes(tmp_path / "a" / "b.bin", b"\x00\x01")  # parents created
    assert (tmp_path / "a" / "b.bin").read_bytes() == b"\x00\x01"
    atomic.write_json(tmp_path / "c.json", {"b": 1, "a": [1.5]})
    assert (tmp_path / "c.json").read_text() == '{\n "a": [\n  1.5\n ],\n "b": 1\n}\n'
    atomic.write_npz(tmp_path / "d.npz", {"x": np.arange(3), "y": [[1.0, 2.0]]})
    with np.load(tmp_path / "d.npz", allow_pickle=False) as z:
        assert z["x"].tolist() == [0, 1, 2] and z["y"].shape == (1, 2)
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200  # red
    atomic.write_png(tmp_path / "e.png", rgb)
    assert cv2.imread(str(tmp_path / "e.png"))[0, 0].tolist() == [0, 0, 200]  # BGR on disk
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "c.json", "d.npz", "e.png"]  # no temporaries


def test_mode_follows_the_umask_not_mkstemp(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic.write_text(tmp_path / "x.txt", "hi")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = atomic.write_json(tmp_path / "x.json", {"v": 1})

    def broken(f):
        f.write(b'{"v": ')
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError, match="mid-write"):
        atomic.write_with(path, broken)
    assert json.loads(path.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
    with pytest.raises(TypeError, match="dtype object"):
        atomic.write_npz(tmp_path / "o.npz", {"o": np.array([{}], dtype=object)})
    with pytest.raises(ValueError, match="uint8"):
        atomic.write_png(tmp_path / "f.png", np.zeros((2, 2, 3), np.float32))
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_named_temporary_overwrites_a_dead_writers_leftover(tmp_path):
    path = tmp_path / "shard_00000.json"
    leftover = tmp_path / shards.tmp_name(path)
    leftover.write_text("half")  # as left by a killed process with this pid
    atomic.write_json(path, {"count": 2}, tmp_name=shards.tmp_name(path))
    assert json.loads(path.read_text()) == {"count": 2} and not leftover.exists()
