#!/usr/bin/env python
"""Open the project's notebooks in JupyterLab 4 in a headless Chromium, as a reader would.

A developer tool (not run in CI). For every notebook under ``<project>/notebooks`` it

1. opens the notebook, waits for its kernel and records whether the document is marked
   modified right after opening (the model's ``dirty`` flag and the tab's ``jp-mod-dirty``
   class), with the notebook JSON paths JupyterLab changed on open;
2. optionally (``--save-check``) saves it unchanged through JupyterLab, writes the diff of the
   file before/after to ``<out>/<notebook>.save.diff`` and puts the original bytes back;
3. runs all cells (``notebook:run-all-cells``), waits for the kernel to be idle, counts the
   rendered images (``img`` in ``.jp-OutputArea-output``) per code cell and the error outputs,
   and saves a PNG screenshot of the whole notebook to ``<out>/<notebook>.png``;
4. for ``05_explorer``, changes the explorer's widgets (frame, sensors, prompt) ``--widget-changes``
   times, waits for each redraw and checks that each redraw shows complete images (loaded,
   ``naturalWidth > 0``, not a single colour, no blank horizontal band in the figure), saving
   ``<out>/05_explorer.change-NN.png``;

then prints a table (notebook, dirty on open, cells with images, errors) and writes
``<out>/report.json``. The exit status is 1 when a notebook is dirty on open, has an error
output, or a redraw is incomplete.

JupyterLab autosave is turned off (own settings folder), and nothing is saved except by
``--save-check``, which restores the file afterwards; the notebooks write their runs under
``<project>/runs``. Prefer running it on a copy of the tree::

    git worktree add --detach /tmp/nbcheck HEAD

Setup (keep these out of the project's environment; playwright's own browser download is not
needed, Debian's chromium is driven through ``--chromium``)::

    apt-get install -y chromium
    python3 -m venv /tmp/pwvenv && /tmp/pwvenv/bin/pip install playwright pillow

Run::

    /tmp/pwvenv/bin/python scripts/browser_check_notebooks.py /tmp/nbcheck --out /tmp/nbshots \\
        --python /path/to/project/.venv/bin/python

With their default parameters the notebooks write a small synthetic root and train tiny models
on a first run (cached under ``<project>/runs``); a few minutes per notebook on two cores.
``--python`` is the interpreter that has JupyterLab and the project's dependencies (default:
``<project>/.venv/bin/python``, else this checkout's ``.venv/bin/python``); JupyterLab and the
kernels run with ``PYTHONPATH=<project>`` so the project's own ``t2s`` package is imported.
"""
from __future__ import annotations

import argparse
import base64
import difflib
import io
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent

# JupyterLab user settings for the check: no autosave (the run must not write the notebooks),
# every cell kept in the DOM (windowing would drop the off-screen cells' images), no news.
LAB_SETTINGS = {
    "@jupyterlab/docmanager-extension/plugin.jupyterlab-settings": {"autosave": False},
    "@jupyterlab/notebook-extension/tracker.jupyterlab-settings": {"windowingMode": "none"},
    "@jupyterlab/apputils-extension/notification.jupyterlab-settings": {
        "fetchNews": "false", "checkForUpdates": False},
}

# --- page-side helpers (JupyterLab exposes itself as window.jupyterapp with
# --LabApp.expose_app_in_browser) -------------------------------------------------------------

JS_HELPERS = r"""
() => {
  const app = window.jupyterapp;
  window.__nbcheck = {
    async open(path) {
      const w = await app.commands.execute('docmanager:open', {path, factory: 'Notebook'});
      await w.context.ready;
      await w.sessionContext.ready;
      const kernel = w.sessionContext.session && w.sessionContext.session.kernel;
      if (kernel) { await kernel.info; }
      app.shell.activateById(w.id);
      this.w = w;
      this.status = [];
      if (kernel) { kernel.statusChanged.connect((_, s) => this.status.push(s)); }
      return true;
    },
    kernelStatus() {
      const k = this.w.sessionContext.session && this.w.sessionContext.session.kernel;
      return k ? k.status : 'none';
    },
    dirty() {
      const w = this.w;
      const tab = [...document.querySelectorAll('#jp-main-dock-panel .lm-TabBar-tab')]
        .find(t => t.dataset.id === w.id);
      return {model: w.context.model.dirty,
              title: w.title.className.includes('jp-mod-dirty'),
              tab: tab ? tab.classList.contains('jp-mod-dirty') : null};
    },
    modelJSON() { return JSON.stringify(this.w.context.model.toJSON()); },
    async save() { await this.w.context.save(); return this.w.context.model.dirty; },
    runAll() {
      this.runDone = null;
      app.shell.activateById(this.w.id);
      app.commands.execute('notebook:run-all-cells')
        .then(ok => { this.runDone = {ok: !!ok}; })
        .catch(e => { this.runDone = {ok: false, error: String(e)}; });
    },
    busyPrompts() {
      return [...this.w.node.querySelectorAll('.jp-InputArea-prompt')]
        .filter(p => p.textContent.includes('*')).length;
    },
    cells() {
      const out = [];
      this.w.content.widgets.forEach((cell, i) => {
        if (cell.model.type !== 'code') { return; }
        const outputs = cell.model.outputs.toJSON();
        const imgs = [...cell.node.querySelectorAll('.jp-OutputArea-output img')];
        out.push({
          index: i, id: cell.model.id, execution_count: cell.model.executionCount,
          images: imgs.length,
          images_loaded: imgs.filter(im => im.complete && im.naturalWidth > 0).length,
          model_images: outputs.filter(o => o.data && o.data['image/png']).length,
          errors: outputs.filter(o => o.output_type === 'error')
                         .map(o => `${o.ename}: ${o.evalue}`.slice(0, 300)),
        });
      });
      return out;
    },
    widgetImages() {
      const box = this.w.node.querySelector('.t2s-explorer');
      if (!box) { return null; }
      const imgs = [...box.querySelectorAll('img.widget-image')];
      const text = [...box.querySelectorAll('.widget-html, .widget-label')]
        .map(o => o.textContent.trim()).filter(t => t).join(' | ');
      return {text, imgs: imgs.map(im => ({src: im.src, complete: im.complete,
                                           w: im.naturalWidth, h: im.naturalHeight}))};
    },
    async close() {
      const w = this.w;
      try { await w.sessionContext.shutdown(); } catch (e) {}
      w.context.model.dirty = false;
      w.dispose();
      this.w = null;
    },
  };
  return true;
}
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_python(project: Path) -> str:
    for cand in (project / ".venv/bin/python", HERE / ".venv/bin/python"):
        if cand.exists():
            return str(cand)
    raise SystemExit("browser_check_notebooks: no .venv/bin/python in the project or this "
                     "checkout; give --python (an interpreter with JupyterLab)")


def start_lab(project: Path, python: str, work: Path, log_path: Path):
    settings = work / "settings"
    for rel, value in LAB_SETTINGS.items():
        f = settings / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(value))
    port, token = free_port(), secrets.token_hex(16)
    env = dict(os.environ, PYTHONPATH=str(project), JUPYTERLAB_SETTINGS_DIR=str(settings),
               JUPYTERLAB_WORKSPACES_DIR=str(work / "workspaces"),
               JUPYTER_RUNTIME_DIR=str(work / "runtime"))
    env.pop("MPLBACKEND", None)  # the kernel as a user gets it (inline backend)
    cmd = [python, "-m", "jupyter", "lab", "--no-browser", "--allow-root", "--ip=127.0.0.1",
           f"--port={port}", f"--ServerApp.token={token}", f"--ServerApp.root_dir={project}",
           "--LabApp.expose_app_in_browser=True", "--ServerApp.open_browser=False"]
    log = open(log_path, "w")
    proc = subprocess.Popen(cmd, cwd=project, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 120
    while time.time() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"browser_check_notebooks: JupyterLab exited (rc {proc.returncode}); "
                             f"see {log_path}")
        try:
            urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=2)
            return proc, base, token
        except OSError:
            time.sleep(0.5)
    stop_lab(proc)
    raise SystemExit(f"browser_check_notebooks: JupyterLab did not answer in 120 s; see {log_path}")


def stop_lab(proc) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def canonical(nb: dict) -> dict:
    """A notebook's JSON with multi-line strings joined (the frontend model keeps them as one
    string) and the frontend-only cell ``metadata.trusted`` dropped (it is not saved)."""
    def join(v):
        return "".join(v) if isinstance(v, list) and all(isinstance(x, str) for x in v) else v
    nb = json.loads(json.dumps(nb))
    for cell in nb.get("cells", []):
        cell["source"] = join(cell.get("source", ""))
        cell.get("metadata", {}).pop("trusted", None)
        for o in cell.get("outputs", []):
            if "text" in o:
                o["text"] = join(o["text"])
            for k, v in (o.get("data") or {}).items():
                o["data"][k] = join(v)
    return nb


def json_changes(a, b, path="") -> list[str]:
    """The JSON paths where ``b`` differs from ``a`` (added, removed, changed)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            p = f"{path}/{k}"
            if k not in a:
                out.append(f"+ {p} = {json.dumps(b[k])[:160]}")
            elif k not in b:
                out.append(f"- {p} (was {json.dumps(a[k])[:160]})")
            else:
                out += json_changes(a[k], b[k], p)
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [c for i, (x, y) in enumerate(zip(a, b)) for c in json_changes(x, y, f"{path}/{i}")]
    if a != b:
        return [f"~ {path}: {json.dumps(a)[:120]} -> {json.dumps(b)[:160]}"]
    return []


def image_stats(png: bytes) -> dict:
    """Size, grey-level spread and blank horizontal bands of an image (PIL)."""
    from PIL import Image, ImageStat
    im = Image.open(io.BytesIO(png)).convert("RGB")
    w, h = im.size
    grey = im.convert("L")
    std = ImageStat.Stat(grey).stddev[0]
    colours = im.getcolors(maxcolors=4096)
    n_colours = len(colours) if colours is not None else 4096
    # a half-drawn figure shows as a flat band: split into 8 bands, any flat one is suspect
    # when the image as a whole has content
    bands = 8
    flat = []
    for i in range(bands):
        band = grey.crop((0, i * h // bands, w, max((i + 1) * h // bands, i * h // bands + 1)))
        if ImageStat.Stat(band).stddev[0] < 1.0:
            flat.append(i)
    return {"size": [w, h], "std": round(std, 2), "colours": n_colours, "flat_bands": flat}


def complete_image(stats: dict) -> bool:
    return (stats["size"][0] > 0 and stats["std"] >= 2.0 and stats["colours"] > 2
            and not stats["flat_bands"])


def wait_until(cond, timeout: float, interval: float = 0.5):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(interval)
    return None


def screenshot_notebook(page, path: Path) -> None:
    """The whole notebook as one PNG: the notebook's scroller shot window by window, stitched."""
    from PIL import Image
    box = page.evaluate("""() => {
      const o = window.__nbcheck.w.node.querySelector('.jp-WindowedPanel-outer');
      const r = o.getBoundingClientRect();
      return {x: r.x, y: r.y, w: r.width, h: r.height, total: o.scrollHeight};
    }""")
    w, h, total = int(box["w"]), int(box["h"]), min(int(box["total"]), 40000)
    canvas = Image.new("RGB", (w, total), "white")
    top = 0
    while True:
        at = page.evaluate("""t => {
          const o = window.__nbcheck.w.node.querySelector('.jp-WindowedPanel-outer');
          o.scrollTop = t; return o.scrollTop; }""", top)
        time.sleep(0.3)
        shot = page.screenshot(clip={"x": box["x"], "y": box["y"], "width": w, "height": h})
        canvas.paste(Image.open(io.BytesIO(shot)).convert("RGB"), (0, int(at)))
        if at + h >= total or at < top:
            break
        top = int(at) + h
    canvas.save(path)


def _plan(box, n: int) -> list[tuple[str, int | str]]:
    """``n`` widget changes, frame / sensors / frame / prompt in turn, each to a value other
    than the widget's current one (option indices for the dropdowns, text for the prompt)."""
    selects = box.locator("select")
    names = [box.locator(".widget-dropdown").nth(i).locator("label").inner_text().strip()
             for i in range(selects.count())]
    sizes = {name: selects.nth(i).locator("option").count() for i, name in enumerate(names)}
    current = {name: selects.nth(i).evaluate("s => s.selectedIndex")
               for i, name in enumerate(names)}
    prompt = box.locator("input[type=text]").first.input_value()
    prompts = ["the car on the right", "a moving cyclist", ""]
    plan, pi = [], 0
    for k in range(n):
        kind = ("frame", "sensors", "frame", "prompt")[k % 4]
        if kind == "prompt":
            value = prompts[pi % len(prompts)]
            if value == prompt:
                pi += 1
                value = prompts[pi % len(prompts)]
            pi += 1
            prompt = value
        else:
            value = current[kind] = (current[kind] + 1) % sizes[kind]
        plan.append((kind, value))
    return plan, {name: selects.nth(i) for i, name in enumerate(names)}


def explorer_changes(page, n: int, out: Path, timeout: float) -> list[dict]:
    """Change the explorer's widgets ``n`` times; each redraw checked, its images saved."""
    box = page.locator(".jp-NotebookPanel:not(.lm-mod-hidden) .t2s-explorer").first
    box.scroll_into_view_if_needed()
    plan, selects = _plan(box, n)
    prompt = box.locator("input[type=text]").first
    results = []
    for k, (kind, value) in enumerate(plan, 1):
        before = page.evaluate("() => window.__nbcheck.widgetImages()")
        n_status = page.evaluate("() => window.__nbcheck.status.length")
        t0 = time.time()
        if kind == "prompt":
            prompt.fill(value)
            prompt.press("Enter")
            shown_value = value
        else:
            selects[kind].select_option(index=value)
            shown_value = selects[kind].evaluate("s => s.options[s.selectedIndex].textContent")

        last = {"v": None, "t": time.time()}

        def settled():
            seen, kstat, now = page.evaluate(
                "n => [window.__nbcheck.status.slice(n), window.__nbcheck.kernelStatus(),"
                " window.__nbcheck.widgetImages()]", n_status)
            if "busy" not in seen or kstat != "idle" or now is None:
                return None
            key = json.dumps(now)
            if key != last["v"]:
                last["v"], last["t"] = key, time.time()
                return None
            if time.time() - last["t"] < 1.0:
                return None
            if now["imgs"] and not all(i["complete"] for i in now["imgs"]):
                return None
            return now

        now = wait_until(settled, timeout, 0.25)
        rec = {"change": k, "widget": kind, "value": shown_value,
               "seconds": round(time.time() - t0, 1)}
        if now is None:
            now = page.evaluate("() => window.__nbcheck.widgetImages()") or {"imgs": [], "text": ""}
            rec["timeout"] = True
        rec["text"] = now["text"][:200]
        rec["changed"] = before is None or [i["src"] for i in before["imgs"]] != [
            i["src"] for i in now["imgs"]]
        imgs = []
        locs = box.locator("img.widget-image")
        for i, meta in enumerate(now["imgs"]):
            info = {"natural": [meta["w"], meta["h"]]}
            if meta["src"].startswith("data:image/png;base64,"):
                data = base64.b64decode(meta["src"].split(",", 1)[1])
                (out / f"05_explorer.change-{k:02d}.img-{i}.png").write_bytes(data)
                info["data"] = image_stats(data)
            try:
                info["shown"] = image_stats(locs.nth(i).screenshot(timeout=10000))
            except Exception as e:  # noqa: BLE001 - a missing element is a finding, not a crash
                info["shown"] = None
                info["screenshot_error"] = str(e).splitlines()[0][:160]
            info["complete"] = (meta["w"] > 0 and info["shown"] is not None
                                and complete_image(info["shown"])
                                and complete_image(info.get("data", info["shown"])))
            imgs.append(info)
        rec["images"] = imgs
        rec["complete"] = bool(imgs) and all(i["complete"] for i in imgs) and not rec.get("timeout")
        try:
            box.screenshot(path=str(out / f"05_explorer.change-{k:02d}.png"), timeout=10000)
        except Exception:  # noqa: BLE001 - the per-image checks above already say what is shown
            pass
        results.append(rec)
        bad = [f"img {i}: {im['natural'][0]}x{im['natural'][1]} std {im['shown']['std']} "
               f"flat bands {im['shown']['flat_bands']}"
               for i, im in enumerate(imgs) if not im["complete"] and im["shown"]]
        print(f"  change {k:2d} {kind:7s} {shown_value!r:34.34s} {rec['seconds']:6.1f}s "
              f"{len(imgs)} images, {'complete' if rec['complete'] else 'INCOMPLETE'}"
              + ("  (timed out)" if rec.get("timeout") else "")
              + ("" if not bad else "  " + "; ".join(bad)), flush=True)
    return results


def check_notebook(page, project: Path, nb: Path, out: Path, args) -> dict:
    rel = nb.relative_to(project).as_posix()
    name = nb.stem
    original = nb.read_bytes()
    rec = {"notebook": name}
    t0 = time.time()
    page.evaluate("p => window.__nbcheck.open(p)", rel)
    wait_until(lambda: page.evaluate("() => window.__nbcheck.kernelStatus()") == "idle", 120)
    time.sleep(args.settle)
    rec["kernel_ready_s"] = round(time.time() - t0, 1)
    rec["dirty_on_open"] = page.evaluate("() => window.__nbcheck.dirty()")
    model = json.loads(page.evaluate("() => window.__nbcheck.modelJSON()"))
    rec["changed_on_open"] = json_changes(canonical(json.loads(original)), canonical(model))
    print(f"  dirty on open: {rec['dirty_on_open']}", flush=True)
    for c in rec["changed_on_open"]:
        print(f"    {c}", flush=True)
    if args.save_check:
        page.evaluate("() => window.__nbcheck.save()")
        saved = nb.read_bytes()
        diff = "".join(difflib.unified_diff(
            original.decode().splitlines(True), saved.decode().splitlines(True),
            f"{rel} (before)", f"{rel} (saved unchanged from JupyterLab)"))
        (out / f"{name}.save.diff").write_text(diff)
        (out / f"{name}.saved.ipynb").write_bytes(saved)
        rec["save_diff_lines"] = sum(1 for line in diff.splitlines()
                                     if line[:1] in "+-" and line[:3] not in ("+++", "---"))
        nb.write_bytes(original)
    if not args.no_run:
        t1 = time.time()
        page.evaluate("() => window.__nbcheck.runAll()")
        time.sleep(2)

        def finished():
            st = page.evaluate("() => [window.__nbcheck.runDone, window.__nbcheck.kernelStatus(),"
                               " window.__nbcheck.busyPrompts()]")
            return st[0] is not None and st[1] == "idle" and st[2] == 0

        done = wait_until(finished, args.run_timeout, 1.0)
        rec["run_s"] = round(time.time() - t1, 1)
        rec["run_timeout"] = not done
        # images: wait until the rendered ones are loaded
        wait_until(lambda: all(c["images"] == c["images_loaded"] for c in
                               page.evaluate("() => window.__nbcheck.cells()")), 30)
        rec["cells"] = page.evaluate("() => window.__nbcheck.cells()")
        print(f"  ran in {rec['run_s']} s" + (" (timed out)" if rec["run_timeout"] else "")
              + "; images per code cell: "
              + " ".join(f"{c['id']}:{c['images']}" for c in rec["cells"]), flush=True)
        screenshot_notebook(page, out / f"{name}.png")
        if name.startswith("05_explorer") and args.widget_changes and not rec["run_timeout"]:
            rec["widget_changes"] = explorer_changes(page, args.widget_changes, out,
                                                     args.redraw_timeout)
    page.evaluate("() => window.__nbcheck.close()")
    if nb.read_bytes() != original:
        rec["file_changed_on_disk"] = True
    return rec


def problems(rec: dict) -> list[str]:
    """What a reader would notice: modified on open, error outputs, unfinished run, redraws
    that are not complete."""
    out = []
    d = rec["dirty_on_open"]
    if d["model"] or d["tab"]:
        out.append("modified on open")
    for c in rec.get("cells", []):
        out += [f"{c['id']}: {e}" for e in c["errors"]]
    if rec.get("run_timeout"):
        out.append(f"run did not finish in {rec['run_s']} s")
    bad = [str(c["change"]) for c in rec.get("widget_changes", []) if not c["complete"]]
    if bad:
        out.append(f"incomplete redraws after changes {', '.join(bad)}")
    return out


def summary_row(rec: dict) -> list[str]:
    d = rec["dirty_on_open"]
    dirty = "yes" if d["model"] or d["tab"] else "no"
    if "cells" not in rec:
        return [rec["notebook"], dirty, "-", "-", "-"]
    cells = rec["cells"]
    with_img = [f"{c['id']}:{c['images']}" for c in cells if c["images"]]
    errors = [f"{c['id']}: {e}" for c in cells for e in c["errors"]]
    if rec.get("run_timeout"):
        errors.append(f"run did not finish in {rec['run_s']} s")
    redraws = "-"
    if "widget_changes" in rec:
        ch = rec["widget_changes"]
        redraws = f"{sum(c['complete'] for c in ch)}/{len(ch)} complete"
        bad = [str(c["change"]) for c in ch if not c["complete"]]
        if bad:
            redraws += f" (incomplete: {','.join(bad)})"
    return [rec["notebook"], dirty, f"{len(with_img)}/{len(cells)} " + " ".join(with_img),
            "; ".join(errors) or "none", redraws]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("project", type=Path, help="project folder (holds t2s/ and notebooks/)")
    ap.add_argument("--out", type=Path, help="folder for screenshots and report.json "
                    "(default: <project>/runs/browser_check)")
    ap.add_argument("--python", help="interpreter with JupyterLab (default: <project>/.venv)")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    ap.add_argument("--notebooks", nargs="*", help="notebook names or stems (default: all)")
    ap.add_argument("--no-run", action="store_true", help="only open the notebooks (dirty check)")
    ap.add_argument("--save-check", action="store_true",
                    help="save each notebook unchanged from JupyterLab, diff, restore the file")
    ap.add_argument("--widget-changes", type=int, default=11)
    ap.add_argument("--run-timeout", type=float, default=900.0, help="seconds per notebook")
    ap.add_argument("--redraw-timeout", type=float, default=120.0)
    ap.add_argument("--settle", type=float, default=3.0,
                    help="seconds to wait after the kernel is idle before reading dirty")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=1800,
                    help="browser window height (the explorer's images must fit in it)")
    args = ap.parse_args(argv)

    project = args.project.resolve()
    if not (project / "t2s").is_dir() or not (project / "notebooks").is_dir():
        ap.error(f"{project}: not a project folder (no t2s/ or notebooks/)")
    if not Path(args.chromium).exists():
        ap.error(f"--chromium {args.chromium}: no such file (apt-get install -y chromium)")
    nbs = sorted((project / "notebooks").glob("*.ipynb"))
    if args.notebooks:
        want = {Path(n).stem for n in args.notebooks}
        nbs = [n for n in nbs if n.stem in want]
        if not nbs:
            ap.error(f"--notebooks: none of {sorted(want)} in {project / 'notebooks'}")
    out = (args.out or project / "runs" / "browser_check").resolve()
    out.mkdir(parents=True, exist_ok=True)
    python = args.python or default_python(project)

    from playwright.sync_api import sync_playwright

    work = Path(tempfile.mkdtemp(prefix="nbcheck-lab-"))
    proc, base, token = start_lab(project, python, work, out / "jupyterlab.log")
    records = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, headless=True,
                                         args=["--no-sandbox", "--disable-gpu"])
            try:
                page = browser.new_page(viewport={"width": args.width, "height": args.height})
                page.goto(f"{base}/lab?reset&token={token}", timeout=120000)
                page.wait_for_function("() => window.jupyterapp && window.jupyterapp.commands",
                                       timeout=120000)
                page.evaluate("() => window.jupyterapp.restored")
                page.evaluate(JS_HELPERS)
                for nb in nbs:
                    print(f"{nb.name} ...", flush=True)
                    rec = check_notebook(page, project, nb, out, args)
                    records.append(rec)
            finally:
                browser.close()
    finally:
        stop_lab(proc)
        shutil.rmtree(work, ignore_errors=True)

    (out / "report.json").write_text(json.dumps(records, indent=1))
    rows = [["notebook", "dirty on open", "cells with images (id:count)", "errors", "redraws"]]
    rows += [summary_row(r) for r in records]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for i, r in enumerate(rows):
        print(" | ".join(c.ljust(w) for c, w in zip(r, widths)))
        if i == 0:
            print("-+-".join("-" * w for w in widths))
    print(f"screenshots and report.json in {out}")
    bad = any(problems(r) for r in records)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
