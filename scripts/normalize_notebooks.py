#!/usr/bin/env python
"""Rewrite notebooks into the form JupyterLab keeps unchanged when it opens them.

On open, JupyterLab starts the notebook's kernel and writes what the kernel reports into the
notebook's metadata: ``language_info`` (the kernel_info reply: name, version, mimetype,
codemirror_mode, pygments_lexer, nbconvert_exporter, file_extension) and ``kernelspec``
(name, display_name, language of the kernel spec). Any difference from the saved file marks
the notebook modified before the reader has touched it. This script writes those two entries
as the project's kernel reports them (run it with the project's interpreter, whose ipykernel
and kernel spec JupyterLab uses), and writes the file in nbformat's canonical layout (the one
the Jupyter server writes on save). Cells, outputs and other metadata are left as they are.

    .venv/bin/python scripts/normalize_notebooks.py            # rewrite notebooks/*.ipynb
    .venv/bin/python scripts/normalize_notebooks.py --check    # exit 1 naming what would change
    .venv/bin/python scripts/normalize_notebooks.py path/to/a.ipynb ...
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_KERNEL = "python3"


def kernel_language_info() -> dict:
    """``language_info`` as the installed ipykernel reports it in its kernel_info reply."""
    from ipykernel.ipkernel import IPythonKernel
    return dict(IPythonKernel.language_info)


def kernelspec_metadata(name: str) -> dict:
    """The ``kernelspec`` entry JupyterLab writes for the kernel spec ``name``."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel
    try:
        spec = KernelSpecManager().get_kernel_spec(name)
    except NoSuchKernel:
        raise ValueError(f"kernel spec {name!r} is not installed for {sys.executable}") from None
    return {"display_name": spec.display_name, "language": spec.language, "name": name}


def expected_metadata(nb_metadata: dict) -> dict:
    """The notebook metadata with the entries JupyterLab sets on open filled in."""
    meta = dict(nb_metadata)
    name = (meta.get("kernelspec") or {}).get("name") or DEFAULT_KERNEL
    meta["kernelspec"] = kernelspec_metadata(name)
    meta["language_info"] = kernel_language_info()
    return meta


def normalized_text(path: Path) -> str:
    """The canonical text of the notebook ``path`` with the metadata JupyterLab sets on open."""
    import nbformat
    try:
        nb = nbformat.read(path, as_version=nbformat.NO_CONVERT)
    except Exception as e:  # nbformat raises several types (JSON, validation, reader)
        raise ValueError(f"{path}: not a readable notebook ({e.__class__.__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if nb.get("nbformat") != 4:
        raise ValueError(f"{path}: nbformat {nb.get('nbformat')} (only version 4 is handled)")
    nb["metadata"] = nbformat.from_dict(expected_metadata(nb.get("metadata", {})))
    text = nbformat.writes(nb, version=nbformat.NO_CONVERT)
    return text if text.endswith("\n") else text + "\n"  # as nbformat.write and the server


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("notebooks", nargs="*", type=Path,
                    help="notebook files (default: notebooks/*.ipynb of this checkout)")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 and name the notebooks that would change")
    args = ap.parse_args(argv)
    paths = args.notebooks or sorted((ROOT / "notebooks").glob("*.ipynb"))
    changed = []
    try:
        for path in paths:
            if not path.is_file():
                raise ValueError(f"{path}: no such notebook")
            text = normalized_text(path)
            if path.read_text(encoding="utf-8") != text:
                changed.append(path)
                if not args.check:
                    path.write_text(text, encoding="utf-8")
    except ValueError as e:
        print(f"normalize_notebooks: {e}", file=sys.stderr)
        return 2
    verb = "would change" if args.check else "rewrote"
    for path in changed:
        print(f"{verb} {path}")
    if args.check and changed:
        print("run: .venv/bin/python scripts/normalize_notebooks.py", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
