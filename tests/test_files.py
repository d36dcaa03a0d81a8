"""uturn_env.files: the one home of atomic writes; a failed write keeps the old file and leaves nothing behind."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from uturn_env.files import atomic_path, write_atomic

ROOT = Path(__file__).resolve().parents[1]


def names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_write_atomic_replaces_the_file_with_the_usual_permissions(tmp_path):
    target = tmp_path / "sub" / "table.md"
    write_atomic(target, "old\n")
    write_atomic(target, b"new\n")
    assert target.read_text() == "new\n"
    assert names(target.parent) == ["table.md"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_an_error_while_writing_keeps_the_previous_file(tmp_path):
    target = tmp_path / "model.zip"
    target.write_text("previous")
    with pytest.raises(RuntimeError, match="content failed"):
        with atomic_path(target) as tmp:
            tmp.write_text("half of the new")
            raise RuntimeError("content failed")
    assert target.read_text() == "previous"
    assert names(tmp_path) == ["model.zip"]  # no temporary file left


def test_a_failed_rename_leaves_no_temporary_file(tmp_path):
    target = tmp_path / "results.md"
    target.mkdir()  # the path is taken by a folder: the rename over it fails
    (target / "inside").write_text("kept")
    with pytest.raises(OSError):
        write_atomic(target, "text")
    assert names(tmp_path) == ["results.md"] and (target / "inside").read_text() == "kept"


def test_libraries_that_add_the_extension_write_the_temporary_file_itself(tmp_path):
    target = tmp_path / "optimum.npz"
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".npz"
        np.savez(tmp, x=np.arange(3))  # np.savez appends .npz to a name without it
    assert names(tmp_path) == ["optimum.npz"]
    with np.load(target) as data:
        np.testing.assert_array_equal(data["x"], np.arange(3))


def test_write_atomic_refuses_other_content(tmp_path):
    with pytest.raises(TypeError, match="write_atomic writes str or bytes, got dict"):
        write_atomic(tmp_path / "x.json", {"a": 1})  # type: ignore[arg-type]
    assert names(tmp_path) == []


def test_atomic_writes_have_one_home():
    """Nothing but uturn_env/files.py renames temporary files into place (os.replace, mkstemp, Path.replace)."""
    pattern = re.compile(r"\bos\.replace\(|\bmkstemp\(|\bos\.rename\(|\.tmp\.\w+\"?\)\.replace\(")
    offenders = [str(path.relative_to(ROOT)) for folder in ("uturn_env", "agents", "eval")
                 for path in sorted((ROOT / folder).rglob("*.py"))
                 if path != ROOT / "uturn_env" / "files.py" and pattern.search(path.read_text())]
    assert offenders == []
