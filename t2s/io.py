"""Small I/O helpers shared by every module: atomic writes."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def atomic_write(path, write) -> Path:
    """Call ``write(f)`` on a binary temporary file in ``path``'s folder, fsync, then rename
    it onto ``path``: a crash leaves the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_write`)."""
    atomic_write(path, lambda f: f.write(data))


def flatten_dict(d: dict, prefix: str = "") -> dict:
    """Nested dicts -> one level with dotted keys: ``{"a": {"b": 1}} -> {"a.b": 1}``."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_dict(v, key + "."))
        else:
            out[key] = v
    return out


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path, obj, indent: int = 2) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def state_dict_mismatch(own: dict, theirs: dict, may_lack=lambda key: False,
                        label: str = "file") -> list:
    """What keeps ``theirs`` (a loaded state dict) from loading strictly into ``own``.

    Returns message parts, empty when they match: missing keys (in ``own`` but not in
    ``theirs``, except those ``may_lack(key)`` allows), unexpected keys, and keys whose tensor
    shapes differ (``label`` names ``theirs`` in the shape report). At most five keys per part.
    """
    def few(keys):
        return ", ".join(keys[:5]) + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else "")

    missing = sorted(k for k in own if k not in theirs and not may_lack(k))
    unexpected = sorted(k for k in theirs if k not in own)
    shapes = sorted(k for k in own if k in theirs
                    and tuple(own[k].shape) != tuple(theirs[k].shape))
    parts = []
    if missing:
        parts.append(f"missing {len(missing)} keys: {few(missing)}")
    if unexpected:
        parts.append(f"unexpected {len(unexpected)} keys: {few(unexpected)}")
    if shapes:
        parts.append(f"shape mismatch in {len(shapes)} keys: " + few(
            [f"{k} {label} {tuple(theirs[k].shape)} vs model {tuple(own[k].shape)}"
             for k in shapes]))
    return parts
