"""mrpe_dr.fsio: a failed write leaves the old file, stale temporaries of dead writers go."""

import os
import shutil

import numpy as np
import pytest
import torch

from mrpe_dr import fsio


def test_atomic_open_replaces_only_on_success(tmp_path):
    p = tmp_path / "sub" / "a.bin"
    fsio.atomic_write_bytes(p, b"old")
    with pytest.raises(RuntimeError):
        with fsio.atomic_open(p) as f:
            f.write(b"half of the new")
            raise RuntimeError("killed mid-write")
    assert p.read_bytes() == b"old"
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.bin"]  # no temporary left
    with fsio.atomic_open(p) as f:
        torch.save({"w": torch.arange(3)}, f)
    assert torch.equal(torch.load(p, weights_only=True)["w"], torch.arange(3))
    assert oct(p.stat().st_mode & 0o777) == oct(0o644)


def test_json_npz_copy_round_trip(tmp_path):
    fsio.atomic_write_json(tmp_path / "a.json", {"b": [1, 2], "a": 0.5})
    assert (tmp_path / "a.json").read_text() == '{\n "b": [\n  1,\n  2\n ],\n "a": 0.5\n}\n'
    arrays = {"x": np.arange(6, dtype=np.float32).reshape(2, 3), "k": np.int64(7)}
    fsio.atomic_write_npz(tmp_path / "a.npz", arrays)
    with np.load(tmp_path / "a.npz") as z:
        assert sorted(z.files) == ["k", "x"]
        assert np.array_equal(z["x"], arrays["x"]) and int(z["k"]) == 7
    fsio.atomic_copy(tmp_path / "a.npz", tmp_path / "c" / "b.npz")
    assert (tmp_path / "c" / "b.npz").read_bytes() == (tmp_path / "a.npz").read_bytes()


@pytest.mark.parametrize("name, pid", [("a.png.tmp123", 123), (f"x.json.tmp{os.getpid()}", os.getpid()),
                                       ("a.tmp", None), ("a.png", None), (".tmp5", None),
                                       ("a.tmp12b", None), (".a.png.x1.tmp", None)])
def test_stale_tmp_pid(name, pid):
    assert fsio.stale_tmp_pid(name) == pid


def test_remove_stale_tmp_keeps_live_writers_and_other_files(tmp_path):
    dead = 999999
    while fsio.pid_alive(dead):  # pragma: no cover - a pid this high is almost never in use
        dead += 1
    (tmp_path / "d").mkdir()
    files = {"keep.png": True, f"a.png.tmp{dead}": False, f"b.png.tmp{os.getpid()}": True,
             f"d/c.json.tmp{dead}": False, "d/keep.json": True}
    for name in files:
        (tmp_path / name).write_bytes(b"x")
    assert fsio.remove_stale_tmp(tmp_path) == 1  # this folder only
    assert not (tmp_path / f"a.png.tmp{dead}").exists() and (tmp_path / f"d/c.json.tmp{dead}").exists()
    assert fsio.remove_stale_tmp(tmp_path, recursive=True) == 1
    assert {n for n in files if (tmp_path / n).exists()} == {n for n, kept in files.items() if kept}
    assert fsio.remove_stale_tmp(tmp_path / "missing") == 0


def test_atomic_replace_dir_swaps_the_whole_folder(tmp_path):
    final = tmp_path / "models"
    final.mkdir()
    (final / "old.ply").write_text("old")
    tmp = tmp_path / ".models.tmp-abcdefgh"
    tmp.mkdir()
    (tmp / "new.ply").write_text("new")
    assert fsio.atomic_replace_dir(tmp, final) == final
    assert sorted(p.name for p in final.iterdir()) == ["new.ply"]   # nothing of the old folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["models"]  # neither tmp nor the old one
    tmp2 = tmp_path / ".models.tmp-ijklmnop"                          # and onto a missing folder
    tmp2.mkdir()
    (tmp2 / "x").write_text("x")
    shutil.rmtree(final)
    fsio.atomic_replace_dir(tmp2, final)
    assert (final / "x").read_text() == "x" and not tmp2.exists()
