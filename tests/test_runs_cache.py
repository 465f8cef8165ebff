"""The prepared-sample cache (``data.cache_dir``, on in ``lite``) lives in the user's cache
folder, never in the data root: a lite-style pass over a root writes nothing under it."""
from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace

import pytest

from engine_root import make_tiny_root
from t2s.config import load_config
from t2s.data.dataset import build_dataset, cache_folder, user_cache_root


def _tree(root: Path) -> dict:
    """Every entry under ``root`` (hidden ones included) -> its size and modification time."""
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for name in dirs + files:
            p = os.path.join(dirpath, name)
            st = os.stat(p)
            out[os.path.relpath(p, root)] = (st.st_size, st.st_mtime_ns)
    return out


def test_a_relative_cache_dir_lies_in_the_user_cache_folder(tmp_path, monkeypatch):
    monkeypatch.delenv("T2S_CACHE", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    data = SimpleNamespace(root=str(tmp_path / "root"), cache_dir="samples")
    assert user_cache_root() == tmp_path / "home" / ".cache" / "t2s"
    assert cache_folder(data) == tmp_path / "home" / ".cache" / "t2s" / "samples"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_folder(data) == tmp_path / "xdg" / "t2s" / "samples"
    monkeypatch.setenv("T2S_CACHE", str(tmp_path / "mine"))
    assert cache_folder(data) == tmp_path / "mine" / "samples"
    # an absolute folder is used as it is, "" turns the cache off
    assert cache_folder(SimpleNamespace(root="r", cache_dir=str(tmp_path / "abs"))) == \
        tmp_path / "abs"
    assert cache_folder(SimpleNamespace(root="r", cache_dir="~/c")) == tmp_path / "home" / "c"
    assert cache_folder(SimpleNamespace(root="r", cache_dir="")) is None
    # the presets: lite caches (relative, so in the user's cache folder), tiny does not
    assert not Path(load_config("lite").data.cache_dir).is_absolute()
    assert load_config("lite").data.cache_dir and load_config("tiny").data.cache_dir == ""


def test_a_lite_pass_writes_nothing_into_the_data_root(tmp_path, monkeypatch):
    root = make_tiny_root(tmp_path / "root", n_train=3, n_val=1)
    monkeypatch.setenv("T2S_CACHE", str(tmp_path / "cache"))
    before = _tree(root)
    cfg = load_config("lite", [f"data.root={root}"])
    for rep in range(2):                          # the first pass writes, the second reads
        ds = build_dataset(cfg, "train", train=True)
        for i in range(len(ds)):
            ds[i]
        assert ds.cache is not None
    assert _tree(root) == before                  # nothing added, nothing rewritten
    cached = list((tmp_path / "cache" / cfg.data.cache_dir).glob("*/*.npz"))
    assert len(cached) == len(ds.ids)


def test_an_unwritable_cache_folder_leaves_samples_uncached(tmp_path, monkeypatch):
    root = make_tiny_root(tmp_path / "root", n_train=2, n_val=1)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("T2S_CACHE", str(blocker))   # mkdir under a regular file fails
    ds = build_dataset(load_config("lite", [f"data.root={root}"]), "train", train=True)
    sample = ds[0]
    assert sample["prompt"] and blocker.read_text() == "not a folder"


@pytest.mark.parametrize("preset", ["lite", "paper"])
def test_presets_never_cache_inside_the_root(preset, tmp_path, monkeypatch):
    monkeypatch.setenv("T2S_CACHE", str(tmp_path / "cache"))
    cfg = load_config(preset, [f"data.root={tmp_path / 'root'}"])
    folder = cache_folder(cfg.data)
    assert folder is None or (tmp_path / "root") not in folder.parents
