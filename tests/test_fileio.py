"""Atomic output files and one-line write errors (cmmvision.fileio)."""

from __future__ import annotations

import numpy as np
import pytest

from cmmvision.exceptions import InputError
from cmmvision.fileio import (
    atomic_open,
    atomic_write,
    atomic_write_image,
    check_keys,
    open_live_log,
)


def test_fileio_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "a" / "report.json"
    atomic_write(p, "first\n")
    atomic_write(p, b"second\n")
    assert p.read_text() == "second\n"
    assert sorted(x.name for x in p.parent.iterdir()) == ["report.json"]


def test_fileio_failed_write_leaves_old_file_and_no_temp(tmp_path):
    p = tmp_path / "lines.jsonl"
    atomic_write(p, "old\n")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(p) as fh:
            fh.write("half a ")
            raise RuntimeError("boom")
    assert p.read_text() == "old\n"
    assert [x.name for x in tmp_path.iterdir()] == ["lines.jsonl"]


def test_fileio_unwritable_targets_are_one_input_error(tmp_path):
    blocker = tmp_path / "plain-file"
    blocker.write_text("x")
    with pytest.raises(InputError, match=r"plain-file/sub/out\.json: --out: cannot write: "):
        atomic_write(blocker / "sub" / "out.json", "{}", where="--out")
    with pytest.raises(InputError, match=r"cannot write: .*\(expected a file name\)"):
        atomic_write(tmp_path, "{}")
    with pytest.raises(InputError, match=r"missing/out\.json: cannot write: No such file"):
        atomic_write(tmp_path / "missing" / "out.json", "{}", parents=False)
    with pytest.raises(InputError, match=r"plain-file/log\.jsonl: --log: cannot write"):
        open_live_log(blocker / "log.jsonl", where="--log")


def test_fileio_image_by_suffix_and_bad_suffix(tmp_path):
    import cv2

    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    p = atomic_write_image(tmp_path / "i.png", img)
    assert np.array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), img)
    with pytest.raises(InputError, match=r"i\.xyz: cannot encode an image as \.xyz"):
        atomic_write_image(tmp_path / "i.xyz", img)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["i.png"]


def test_fileio_live_log_is_flushed_per_line(tmp_path):
    p = tmp_path / "guard.jsonl"
    fh = open_live_log(p)
    try:
        fh.write('{"a": 1}\n')
        assert p.read_text() == '{"a": 1}\n'  # on disk before close
    finally:
        fh.close()


def test_check_keys_names_the_first_unknown_key_and_the_known_ones() -> None:
    assert check_keys({"a": 1}, {"a", "b"}, file="f.toml", where="t") == {"a": 1}
    with pytest.raises(InputError, match=r"t\.zz: unknown key 'zz' \(expected one of a, b\)"):
        check_keys({"zz": 1, "a": 2, "zzz": 3}, ("b", "a"), file="f.toml", where="t")
    with pytest.raises(InputError, match=r"^f\.toml: top: unknown key 'top'"):
        check_keys({"top": 1}, {"a"}, file="f.toml")
    with pytest.raises(InputError, match=r"t: not a table \(expected a TOML table\)"):
        check_keys([1, 2], {"a"}, file="f.toml", where="t")
