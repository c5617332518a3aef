"""fmvla.utils.atomic_path: all or nothing, the old file survives a failed write, no temp file is left."""

from __future__ import annotations

import json

import pytest

from fmvla.utils import atomic_path, temp_path_for, write_json_atomic


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "metrics.json"
    write_json_atomic(target, {"successes": 3})
    with pytest.raises(RuntimeError, match="disk"):
        with atomic_path(target) as tmp:
            tmp.write_text('{"successes": ')  # half written, then the writer dies
            raise RuntimeError("disk full")
    assert json.loads(target.read_text()) == {"successes": 3}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_the_temp_name_is_hidden_beside_the_target_and_keeps_its_suffix(tmp_path):
    tmp = temp_path_for(tmp_path / "trial000.mp4")
    assert tmp.parent == tmp_path and tmp.name.startswith(".trial000.tmp-") and tmp.suffix == ".mp4"
    with atomic_path(tmp_path / "a.txt") as t:
        t.write_text("new")
        assert not (tmp_path / "a.txt").exists()  # nothing under the final name until the block ends
    assert (tmp_path / "a.txt").read_text() == "new"
