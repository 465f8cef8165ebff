"""The shared I/O helpers: atomic writes keep the old file on a crash; state-dict comparison."""
import pytest
import torch

from t2s.io import atomic_write, atomic_write_json, state_dict_mismatch


def test_atomic_write_keeps_old_file_when_the_writer_fails(tmp_path):
    path = tmp_path / "r.json"
    atomic_write_json(path, {"a": 1})

    def broken(f):
        f.write(b"{half")
        raise RuntimeError("crash mid-write")

    with pytest.raises(RuntimeError):
        atomic_write(path, broken)
    assert path.read_text().startswith("{") and '"a": 1' in path.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary file left


def test_state_dict_mismatch_names_each_kind_of_difference():
    own = {"a": torch.zeros(2), "b": torch.zeros(3, 4), "bn.num_batches_tracked": torch.zeros(())}
    assert state_dict_mismatch(own, dict(own)) == []
    theirs = {"b": torch.zeros(4, 3), "c": torch.zeros(1)}
    parts = state_dict_mismatch(own, theirs, label="ckpt")
    assert parts == ["missing 2 keys: a, bn.num_batches_tracked",
                     "unexpected 1 keys: c",
                     "shape mismatch in 1 keys: b ckpt (4, 3) vs model (3, 4)"]
    # keys the caller allows to be absent are not reported
    parts = state_dict_mismatch(own, {"a": own["a"], "b": own["b"]},
                                may_lack=lambda k: k.endswith("num_batches_tracked"))
    assert parts == []
    many = {f"k{i}": torch.zeros(1) for i in range(8)}
    assert state_dict_mismatch(many, {}) == ["missing 8 keys: k0, k1, k2, k3, k4 (+3 more)"]


@pytest.fixture
def umask():
    """Set the process umask for a test, restored after it."""
    import os
    saved = os.umask(0o022)
    yield lambda mask: os.umask(mask)
    os.umask(saved)


@pytest.mark.parametrize("mask, file_mode, dir_mode", [(0o022, 0o644, 0o755),
                                                       (0o027, 0o640, 0o750),
                                                       (0o002, 0o664, 0o775)])
def test_atomic_writes_and_temp_folders_honour_the_umask(tmp_path, umask, mask, file_mode,
                                                         dir_mode):
    import os
    import stat

    from t2s.io import atomic_write_text, current_umask, make_temp_dir
    umask(mask)
    assert current_umask() == mask and os.umask(mask) == mask   # read without changing it
    atomic_write_text(tmp_path / "new.txt", "x")
    old = tmp_path / "old.txt"
    old.write_text("a")
    os.chmod(old, 0o600)
    atomic_write_text(old, "b")                                # rewritten: as a new file
    plain = tmp_path / "plain.txt"
    plain.write_text("p")                                      # what open() gives
    for p in (tmp_path / "new.txt", old):
        assert stat.S_IMODE(p.stat().st_mode) == file_mode == stat.S_IMODE(plain.stat().st_mode)
    d = make_temp_dir(tmp_path, prefix=".x.tmp-")
    assert d.parent == tmp_path and d.name.startswith(".x.tmp-")
    assert stat.S_IMODE(d.stat().st_mode) == dir_mode
