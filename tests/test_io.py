"""lpjax.io: atomic writes, staged output folders, pickle-free loading."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

from lpjax import io as lio


class Boom(Exception):
    pass


def test_atomic_write_replaces_and_keeps_old_on_failure(tmp_path):
    f = tmp_path / "result.json"
    lio.atomic_write_json(f, {"a": 1})
    assert json.loads(f.read_text()) == {"a": 1}
    # an interruption half-way through the write: the old content stays, no temp left
    with pytest.raises(Boom):
        with lio.atomic_writer(f, "w") as h:
            h.write('{"a": 2, "trunc')
            raise Boom
    assert json.loads(f.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_keyboard_interrupt_leaves_no_truncated_file(tmp_path):
    f = tmp_path / "new.json"
    with pytest.raises(KeyboardInterrupt):
        with lio.atomic_writer(f, "w") as h:
            h.write("{")
            raise KeyboardInterrupt
    assert not f.exists()
    assert list(tmp_path.iterdir()) == []


def test_written_files_get_ordinary_permissions(tmp_path):
    f = lio.atomic_write_text(tmp_path / "a.txt", "x")
    umask = os.umask(0o022)
    os.umask(umask)
    assert (f.stat().st_mode & 0o777) == (0o666 & ~umask)


def test_json_safe_converts_numpy_and_non_finite():
    obj = {
        "a": np.float64(1.5),
        "b": np.arange(3),
        "c": [np.nan, np.inf, 2.0],
        "d": np.array([[1.0, np.nan]]),
        "e": (np.bool_(True), None, "s"),
    }
    out = lio.json_safe(obj)
    assert out == {
        "a": 1.5,
        "b": [0, 1, 2],
        "c": [None, None, 2.0],
        "d": [[1.0, None]],
        "e": [True, None, "s"],
    }
    # strict JSON: the written file parses with a parser that rejects NaN
    text = json.dumps(out, allow_nan=False)
    assert json.loads(text) == out
    with pytest.raises(TypeError, match="cannot convert"):
        lio.json_safe({"x": object()})


def test_atomic_savez_roundtrip_and_refuses_objects(tmp_path):
    f = tmp_path / "t.npz"
    lio.atomic_savez(f, t=np.linspace(0, 1, 5), q=np.eye(4))
    d = lio.load_npz(f)
    np.testing.assert_array_equal(d["t"], np.linspace(0, 1, 5))
    np.testing.assert_array_equal(d["q"], np.eye(4))
    with pytest.raises(TypeError, match="dtype object"):
        lio.atomic_savez(tmp_path / "o.npz", x=np.array([{"a": 1}], dtype=object))
    assert not (tmp_path / "o.npz").exists()


def test_load_npz_refuses_pickle(tmp_path):
    f = tmp_path / "evil.npz"
    np.savez(f, x=np.array([{"run": "code"}], dtype=object))
    with pytest.raises(lio.InputError, match="pickle"):
        lio.load_npz(f)
    g = tmp_path / "evil.npy"
    np.save(g, np.array([{"run": "code"}], dtype=object), allow_pickle=True)
    with pytest.raises(lio.InputError, match="pickle"):
        lio.load_npy(g)


def test_load_npy_refuses_a_raw_pickle(tmp_path):
    f = tmp_path / "raw.npy"
    f.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(lio.InputError, match=r"raw\.npy"):
        lio.load_npy(f)


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "not a readable"),
        (b"PK\x03\x04garbage", "not a readable"),
        (b"\x93NUMPY\x01\x00trunc", "single .npy array"),
        (b"\x80\x04\x95pickle", "not a zip file"),
    ],
)
def test_load_npz_garbage(tmp_path, content, match):
    f = tmp_path / "g.npz"
    f.write_bytes(content)
    with pytest.raises(lio.InputError, match=match):
        lio.load_npz(f)


def test_load_missing_files(tmp_path):
    with pytest.raises(lio.InputError, match="no such file"):
        lio.load_npz(tmp_path / "nope.npz")
    with pytest.raises(lio.InputError, match="not a regular file"):
        lio.load_npy(tmp_path)


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([rng.normal(size=(n, 3)), q], axis=1)


def test_load_poses_npy_and_csv_agree(tmp_path):
    p = _poses(5)
    np.save(tmp_path / "p.npy", p)
    lines = ["# poses for lpjax check", "x,y,z,qw,qx,qy,qz"]
    lines += [",".join(f"{v:.17g}" for v in row) for row in p]
    (tmp_path / "p.csv").write_text("\n".join(lines) + "\n")
    a = lio.load_poses(tmp_path / "p.npy")
    b = lio.load_poses(tmp_path / "p.csv")
    np.testing.assert_allclose(a, p, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b, p, rtol=0, atol=1e-15)
    # whitespace-separated works as well
    (tmp_path / "s.csv").write_text("\n".join(" ".join(str(v) for v in row) for row in p))
    np.testing.assert_allclose(lio.load_poses(tmp_path / "s.csv"), p, atol=1e-12)


@pytest.mark.parametrize(
    "rows, match",
    [
        ([[0, 0, 0, 1, 0, 0]], r"shape \(N, 7\)"),
        ([[0, 0, 0, 2, 0, 0, 0]], "row 0: quaternion"),
        ([[0, 0, 0, 1, 0, 0, 0], [np.nan, 0, 0, 1, 0, 0, 0]], "row 1: non-finite"),
        ([[0, 0, 0, 0, 0, 0, 0]], "unit norm"),
    ],
)
def test_load_poses_rejects(tmp_path, rows, match):
    f = tmp_path / "p.npy"
    np.save(f, np.asarray(rows, dtype=float))
    with pytest.raises(lio.InputError, match=match):
        lio.load_poses(f)


def test_load_poses_bad_files(tmp_path):
    (tmp_path / "p.txt").write_text("1 2 3")
    with pytest.raises(lio.InputError, match=r"\.npy or \.csv"):
        lio.load_poses(tmp_path / "p.txt")
    (tmp_path / "bad.csv").write_text("0,0,0,1,0,0,0\n0,0,zero,1,0,0,0\n")
    with pytest.raises(lio.InputError, match="bad.csv: .*could not convert string .zero."):
        lio.load_poses(tmp_path / "bad.csv")
    (tmp_path / "ragged.csv").write_text("0,0,0,1,0,0,0\n0,0,0,1,0,0\n")
    with pytest.raises(lio.InputError, match="number of columns changed"):
        lio.load_poses(tmp_path / "ragged.csv")
    (tmp_path / "empty.csv").write_text("# nothing\n")
    with pytest.raises(lio.InputError, match="no data rows"):
        lio.load_poses(tmp_path / "empty.csv")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(lio.InputError, match="UTF-8"):
        lio.load_poses(tmp_path / "bin.csv")
    np.save(tmp_path / "s.npy", np.array(["a"] * 7).reshape(1, 7))
    with pytest.raises(lio.InputError, match="numeric"):
        lio.load_poses(tmp_path / "s.npy")


def test_staged_dir_swaps_whole_folder(tmp_path):
    out = tmp_path / "out"
    with lio.staged_dir(out) as d:
        (d / "a.txt").write_text("1")
        (d / "old-only.txt").write_text("x")
    assert (out / lio.MARKER).is_file()
    with lio.staged_dir(out) as d:
        (d / "a.txt").write_text("2")
    # the second run's folder replaced the first: no stale file from run 1
    assert sorted(p.name for p in out.iterdir() if p.name != lio.MARKER) == ["a.txt"]
    assert (out / "a.txt").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_staged_dir_interrupted_keeps_previous_run(tmp_path):
    out = tmp_path / "out"
    with lio.staged_dir(out) as d:
        (d / "result.json").write_text('{"run": 1}')
    with pytest.raises(Boom):
        with lio.staged_dir(out) as d:
            (d / "result.json").write_text('{"run": 2, "trunc')
            raise Boom
    assert json.loads((out / "result.json").read_text()) == {"run": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_staged_dir_refuses_foreign_folders(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("precious")
    with pytest.raises(lio.InputError, match="not written by lpjax"):
        with lio.staged_dir(home):
            pass
    assert (home / "thesis.tex").read_text() == "precious"
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(lio.InputError, match="is a file"):
        with lio.staged_dir(f):
            pass
    # an empty folder is fine, and a missing parent is created
    (tmp_path / "empty").mkdir()
    with lio.staged_dir(tmp_path / "empty") as d:
        (d / "x").write_text("1")
    with lio.staged_dir(tmp_path / "a" / "b") as d:
        (d / "x").write_text("1")
    assert (tmp_path / "a" / "b" / "x").is_file()


def test_atomic_path_for_writers_that_open_files(tmp_path):
    target = tmp_path / "anim.gif"
    with lio.atomic_path(target) as tmp:
        assert tmp.suffix == ".gif" and tmp.parent == tmp_path
        tmp.write_bytes(b"GIF89a")
    assert target.read_bytes() == b"GIF89a"
    with pytest.raises(Boom):
        with lio.atomic_path(target) as tmp:
            tmp.write_bytes(b"partial")
            raise Boom
    assert target.read_bytes() == b"GIF89a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim.gif"]


def test_read_json_errors(tmp_path):
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(lio.InputError, match="bad.json: not valid JSON"):
        lio.read_json(tmp_path / "bad.json")
    with pytest.raises(lio.InputError, match="no such file"):
        lio.read_json(tmp_path / "missing.json")
