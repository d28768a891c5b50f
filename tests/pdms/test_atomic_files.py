"""Atomic single-file writes: the one temporary-file-and-rename home of the three packages."""

from __future__ import annotations

import os
import stat

import pytest

from pdms.atomic_files import atomic_path, atomic_write_bytes, atomic_write_text, new_file_mode


def test_a_new_file_gets_the_umask_mode_not_mkstemps(tmp_path):
    target = tmp_path / "sub" / "scores.csv"  # the folder is made too
    atomic_write_text(target, "token,score\n")
    assert target.read_text() == "token,score\n"
    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask == new_file_mode()
    assert sorted(p.name for p in target.parent.iterdir()) == ["scores.csv"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "summary.json"
    atomic_write_bytes(target, b"old\n")
    with pytest.raises(RuntimeError, match="writer failed"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("writer failed")
    assert target.read_bytes() == b"old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_two_writers_of_one_target_never_share_a_temporary(tmp_path):
    target = tmp_path / "01_worst.png"
    with atomic_path(target) as first, atomic_path(target) as second:
        assert first != second and first.parent == second.parent == tmp_path
        assert first.suffix == second.suffix == ".png"  # savefig picks the format from the name
        first.write_text("one")
        second.write_text("two")
    # the inner block (second) renames first, the outer one last: each a whole file, nothing left behind
    assert target.read_text() == "one"
    assert [p.name for p in tmp_path.iterdir()] == ["01_worst.png"]
