"""Atomic writes: all or nothing, permissions kept."""

from __future__ import annotations

import os
import stat

import pytest

from plant.fileio import atomic_directory, atomic_write_bytes, atomic_write_text


def test_write_replaces_and_leaves_no_temp(tmp_path) -> None:
    target = tmp_path / "sub" / "a.txt"
    atomic_write_text(target, "one\n")
    atomic_write_text(target, "two\r\n")
    assert target.read_bytes() == b"two\r\n"
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.txt"]
    assert stat.S_IMODE(target.stat().st_mode) == 0o644


def test_existing_mode_is_kept(tmp_path) -> None:
    target = tmp_path / "a.bin"
    target.write_bytes(b"x")
    os.chmod(target, 0o600)
    atomic_write_bytes(target, b"y")
    assert stat.S_IMODE(target.stat().st_mode) == 0o600


def test_failure_keeps_old_file(tmp_path, monkeypatch) -> None:
    target = tmp_path / "a.txt"
    target.write_text("old")

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(target, "new")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_directory_swapped_only_on_success(tmp_path) -> None:
    target = tmp_path / "result"
    with atomic_directory(target) as d:
        (d / "x.json").write_text("1")
    assert (target / "x.json").read_text() == "1"
    with pytest.raises(RuntimeError), atomic_directory(target) as d:
        (d / "x.json").write_text("2")
        raise RuntimeError("stage failed")
    assert (target / "x.json").read_text() == "1"
    assert [p.name for p in tmp_path.iterdir()] == ["result"]
    with atomic_directory(target) as d:
        (d / "y.json").write_text("3")
    assert sorted(p.name for p in target.iterdir()) == ["y.json"]
