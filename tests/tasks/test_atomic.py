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
