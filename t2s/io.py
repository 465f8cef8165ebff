"""Small I/O helpers shared by every module: atomic writes, folders under the umask.

Files and folders written here get the modes a plain ``open`` / ``mkdir`` would give them
under the process's umask (``0o666 & ~umask`` and ``0o777 & ~umask``: 0644 and 0755 under the
usual 022), not the private 0600 / 0700 of :mod:`tempfile`, so collaborators can read runs,
checkpoints and reports."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def current_umask() -> int:
    """The process's umask, read without changing it where the system says it
    (``/proc/self/status``), else by setting and restoring it."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode of a new file under the umask (0o644 under 022)."""
    return 0o666 & ~current_umask()


def folder_mode() -> int:
    """The mode of a new folder under the umask (0o755 under 022)."""
    return 0o777 & ~current_umask()


def make_temp_dir(dir, prefix: str = "tmp") -> Path:
    """:func:`tempfile.mkdtemp` in ``dir`` with the mode of a folder made by ``mkdir`` under
    the umask (tempfile's is 0700), for temporary folders that become outputs by a rename."""
    path = Path(tempfile.mkdtemp(dir=dir, prefix=prefix))
    os.chmod(path, folder_mode())
    return path


def atomic_write(path, write) -> Path:
    """Call ``write(f)`` on a binary temporary file in ``path``'s folder, fsync, then rename
    it onto ``path``: a crash leaves the old file or the new one, never half of one.  The file
    gets the mode of a new file under the umask (:func:`file_mode`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())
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
