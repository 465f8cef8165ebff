"""Output folders of the commands that a failed run leaves as it found them.

* :func:`staged_output` (``evaluate``): the command writes into a temporary sibling of its
  output folder; on success each entry written there (``pred/``, ``report.json`` ...)
  replaces the entry of that name in the output folder, on failure the temporary folder is
  removed, so neither a new folder nor a half-written report is left behind.  Entries of
  the output folder that the run does not write are kept (``--out`` may be any folder).
* :func:`removing_on_failure` (``train``, ``synth``): the command writes in place; on failure
  what this run added at the top of the folder (the folder itself when the run created it)
  is removed, unless ``keep(folder)`` says it holds something worth keeping (a checkpoint,
  finished frames to resume from).

Both act on any exception, KeyboardInterrupt included, and re-raise it.  Under ``torchrun``
only rank 0 removes anything.

* :func:`check_writable` (every command with an output): refuses, before any work, an output
  that cannot be written -- a folder wanted where a file is, a parent that is a regular file,
  a first existing folder this process may not write into (read-only folder or file system)
  -- with a one-line :class:`~t2s.commands.usage.UsageError`.
"""
from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from ..io import make_temp_dir
from .usage import UsageError


def _missing_parents(path: Path) -> list:
    """``path`` and its parents that do not exist yet, deepest first."""
    out = []
    for p in [path, *path.parents]:
        if p.exists():
            break
        out.append(p)
    return out


def check_writable(path, what: str, folder: bool) -> Path:
    """``path`` when it can be written as a folder (``folder``) or a file; else UsageError.

    ``what`` names the option in the message (``--out``, ``--json``, ``OUT``).  Nothing is
    created; an existing folder or file is fine (a file is replaced atomically beside itself).
    """
    p = Path(path)
    if str(path) == "":
        raise UsageError(f"{what}: empty path")
    if p.is_dir():
        if not folder:
            raise UsageError(f"{what} {p}: is a folder; give a file name")
        base = p
    else:
        if p.exists() or p.is_symlink():
            if folder:
                raise UsageError(f"{what} {p}: is a file, not a folder; give a folder")
        base = p.absolute().parent
    for anc in [base, *base.parents]:
        if anc.is_dir():
            break
        if anc.exists() or anc.is_symlink():
            raise UsageError(f"{what} {p}: cannot be created, {anc} is a file, not a folder")
    else:  # pragma: no cover - the root folder exists
        return p
    if not os.access(anc, os.W_OK | os.X_OK):
        raise UsageError(f"{what} {p}: cannot write into {anc} (permission denied or a "
                         f"read-only file system)")
    return p


def _remove_empty(dirs) -> None:
    for d in dirs:  # deepest first
        try:
            d.rmdir()
        except OSError:
            break


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _is_main_rank() -> bool:
    return int(os.environ.get("RANK", "0") or 0) == 0


class Staging:
    """``path``: the temporary folder to write into; ``out``: where its entries go on success
    (may be set inside the ``with`` block, to a folder beside the first one)."""

    def __init__(self, path: Path, out: Path):
        self.path, self.out = path, out


@contextmanager
def staged_output(out):
    """Yield a :class:`Staging` beside ``out``; move its entries into ``staging.out`` on success."""
    out = Path(out)
    created = _missing_parents(out.parent)
    out.parent.mkdir(parents=True, exist_ok=True)
    st = Staging(make_temp_dir(out.parent, prefix=f".{out.name}.tmp-"), out)   # umask modes
    try:
        yield st
    except BaseException:
        shutil.rmtree(st.path, ignore_errors=True)
        _remove_empty(created)
        raise
    commit_staged(st.path, st.out)


def commit_staged(tmp, out) -> None:
    """Move the entries of ``tmp`` into ``out`` (replacing same-named ones), remove ``tmp``."""
    tmp, out = Path(tmp), Path(out)
    if not out.exists():
        os.replace(tmp, out)
        return
    for entry in sorted(tmp.iterdir()):
        target = out / entry.name
        old = None
        if target.exists() or target.is_symlink():
            old = tmp.with_name(f"{tmp.name}.old-{entry.name}")
            os.replace(target, old)
        os.replace(entry, target)
        if old is not None:
            _remove(old)
    shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def removing_on_failure(out, keep=None):
    """On an exception, remove what this run added to ``out`` unless ``keep(out)``."""
    out = Path(out)
    created = _missing_parents(out)
    before = None if created else {p.name for p in out.iterdir()} if out.is_dir() else set()
    try:
        yield out
    except BaseException:
        if _is_main_rank() and out.is_dir() and not (keep is not None and keep(out)):
            if created:
                shutil.rmtree(out, ignore_errors=True)
                _remove_empty(created[1:])
            else:
                for p in list(out.iterdir()):
                    if p.name not in before:
                        _remove(p)
        raise
