"""tasks.atomic: the one helper every atomic write in tasks/ goes through."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from edgerecon.tasks.atomic import atomic_path, write_bytes_atomic, write_image_atomic, write_json_atomic


def _mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_private_by_default_and_umask_mode_when_shared(tmp_path):
    umask = os.umask(0o022)
    try:
        private = write_bytes_atomic(tmp_path / "a.bin", b"x")
        shared = write_bytes_atomic(tmp_path / "b.bin", b"y", durable=False, private=False)
    finally:
        os.umask(umask)
    assert (_mode(private), _mode(shared)) == (0o600, 0o644)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.bin"]  # no temporary left


def test_json_keeps_the_format_asked_for(tmp_path):
    p = write_json_atomic(
        tmp_path / "d" / "x.json",
        {"a": np.float32(1.5)},
        indent=None,
        default=lambda o: o.item(),
        newline=False,
    )
    assert p.read_text() == '{"a": 1.5}'
    written = write_json_atomic(tmp_path / "y.json", {"p": tmp_path})
    assert json.loads(written.read_text()) == {"p": str(tmp_path)}


def test_atomic_path_keeps_the_suffix_and_leaves_the_old_file_on_failure(tmp_path):
    target = tmp_path / "cloud.npz"
    with atomic_path(target) as tmp:
        assert tmp.name.startswith(".") and tmp.suffix == ".npz" and not tmp.exists()
        np.savez(tmp, xyz=np.zeros((2, 3)))
    assert np.load(target)["xyz"].shape == (2, 3)
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("writer died")
    assert np.load(target)["xyz"].shape == (2, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["cloud.npz"]


def test_image_is_encoded_by_its_suffix(tmp_path):
    import cv2

    img = np.arange(48, dtype=np.uint8).reshape(4, 4, 3)
    p = write_image_atomic(tmp_path / "f.png", img)
    assert np.array_equal(cv2.imread(str(p)), img)
    with pytest.raises(ValueError):
        write_image_atomic(tmp_path / "f.nosuchformat", img)


def test_publish_dir_replaces_an_older_directory_whole(tmp_path):
    from edgerecon.tasks.atomic import publish_dir

    final = tmp_path / "out" / "task"
    for version in ("old", "new"):
        tmp = tmp_path / f".task.tmp-{version}"
        tmp.mkdir()
        (tmp / "record.json").write_text(version)
        assert publish_dir(tmp, final) == final and not tmp.exists()
    assert (final / "record.json").read_text() == "new"
    assert sorted(p.name for p in final.parent.iterdir()) == ["task"]  # the old one renamed aside is gone


@pytest.mark.parametrize("theirs_complete", [True, False])
def test_publish_dir_keeps_a_concurrent_complete_result_else_raises(tmp_path, monkeypatch, theirs_complete):
    """Another process publishes the same folder between publish_dir's two renames (made to happen by
    wrapping os.replace): a complete result of theirs is kept and ours dropped; an incomplete one is an
    error, never silently kept."""
    from pathlib import Path

    from edgerecon.tasks import atomic

    final, tmp = tmp_path / "task", tmp_path / ".task.tmp"
    tmp.mkdir()
    (tmp / "record.json").write_text("mine")
    real_replace = os.replace

    def racing(src, dst):
        if Path(src) == tmp and not final.exists():
            final.mkdir()
            if theirs_complete:
                (final / "record.json").write_text("theirs")
            raise OSError(39, "Directory not empty", str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", racing)
    complete = lambda d: (d / "record.json").is_file()  # noqa: E731
    if theirs_complete:
        atomic.publish_dir(tmp, final, complete=complete)
        assert (final / "record.json").read_text() == "theirs" and not tmp.exists()
    else:
        with pytest.raises(OSError, match="not empty"):
            atomic.publish_dir(tmp, final, complete=complete)
        assert (tmp / "record.json").read_text() == "mine"  # ours is left for the caller to clean up
