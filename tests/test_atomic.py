"""The one atomic-write helper: old-or-new content, no temp litter, full disks named."""

import errno
import os
from pathlib import Path

import pytest

from pvi_pipeline.atomic import replacing, write_json_atomic


def test_replace_keeps_old_content_until_the_new_is_complete(tmp_path):
    target = tmp_path / "sub" / "a.json"
    write_json_atomic(target, {"v": 1})
    with pytest.raises(ValueError), replacing(target) as tmp:
        tmp.write_text('{"v": 2')  # half written, then the writer fails
        raise ValueError("boom")
    assert target.read_text() == '{\n  "v": 1\n}' and os.listdir(target.parent) == ["a.json"]


def test_a_full_disk_on_write_names_the_target(tmp_path, monkeypatch):
    target = tmp_path / "b.json"
    write_json_atomic(target, {"v": 1})

    def full(self, *args, **kwargs):  # write() and flush() raise ENOSPC without a file name
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(OSError, match="No space left on device") as err:
        write_json_atomic(target, {"v": 2})
    assert err.value.filename == str(target) and err.value.errno == errno.ENOSPC
    monkeypatch.undo()
    assert target.read_text() == '{\n  "v": 1\n}' and os.listdir(tmp_path) == ["b.json"]


def test_temp_names_differ_per_call_and_are_hidden(tmp_path):
    names = set()
    for _ in range(3):
        with replacing(tmp_path / "c.txt") as tmp:
            names.add(tmp.name)
            tmp.write_text("x")
    assert len(names) == 3 and all(n.startswith(".c.txt.") and n.endswith(".tmp") for n in names)
