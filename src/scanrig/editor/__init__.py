"""``scanrig edit``: the correspondence editor, a local web page over a scans folder.

Per expression it shows the neutral, the expression in its own UV and the expression warped into
the neutral's UV (overlay, blink, difference, zoom and pan), with both sets of landmarks, the
pins and the occlusion masks, and the build's quality overlays (flow confidence, filled
vertices), and a 3D preview of the solved shape.  Every edit (landmarks moved, added or deleted;
pins placed, moved or deleted; occlusion painted or erased on either map; undo / redo) re-solves
only that expression's correspondence and extraction (:mod:`.session`), and is written only on
save, as the edits files ``scanrig build`` reads (``<name>.edits.json``, ``<name>.landmarks.json``),
so a later plain build reproduces it.

* :mod:`.session`: :class:`EditorSession`, the per-expression state and the re-solve;
* :mod:`.server`: :class:`EditorServer`, the page's local HTTP server (the viewer's rules:
  loopback, an allow-list of paths, the ``Host`` header checked);
* ``static/``: ``index.html``, ``editor.js`` (plain ES module, 2D canvases) and ``preview3d.js``
  (the three.js preview).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..pipeline import build
from ..viewer import serve_until_interrupted
from .server import EditorServer
from .session import DEFAULT_RESOLUTION, EditorSession, ExpressionState, Solve, empty_edits

__all__ = ["DEFAULT_RESOLUTION", "EditorServer", "EditorSession", "ExpressionState", "Solve", "edit", "empty_edits",
           "rebuilder"]


def rebuilder(session: EditorSession, rig_dir, *, resolution: int | None = None):
    """A callable for :class:`EditorServer`'s rebuild: :func:`scanrig.pipeline.build` of the session's
    scans folder into ``rig_dir`` from the edits files as saved.

    ``resolution`` defaults to the rig's own (its ``rig.json``), else 1024: the editor's interactive
    resolution is only for speed.
    """
    rig_dir = Path(rig_dir)
    if resolution is None:
        try:
            resolution = int(json.loads((rig_dir / "rig.json").read_text(encoding="utf-8")).get("resolution", 1024))
        except (OSError, ValueError, AttributeError, TypeError):  # no rig yet, or not one scanrig wrote
            resolution = 1024

    def run() -> dict:
        t = time.perf_counter()
        rig = build(session.scans_dir, rig_dir, neutral=session.options.neutral, resolution=resolution)
        failed = rig.metadata.get("failed", {})
        message = (f"rig rebuilt in {time.perf_counter() - t:.1f} s at {resolution} px: {rig_dir} "
                   f"({len(rig.names)} expressions" + (f", {len(failed)} failed: {', '.join(failed)}" if failed else "")
                   + ")")
        return {"message": message, "names": rig.names, "failed": failed}

    return run


def edit(scans_dir, *, rig_dir=None, port: int = 0, open_browser: bool = True, resolution: int = DEFAULT_RESOLUTION,
         neutral: str = "neutral", block: bool = True, out=None):
    """Open the correspondence editor on ``scans_dir``.

    Parameters
    ----------
    scans_dir : path-like
        The scans folder; only ``<name>.edits.json`` / ``<name>.landmarks.json`` are written there (on save).
    rig_dir : path-like, optional
        The rig folder the page's "rebuild rig" button builds into (nothing is written there otherwise).
    port : int
        Port on 127.0.0.1 (0 = any free port).
    open_browser : bool
        Open the system's web browser on the page.
    resolution : int
        Map side of the interactive re-solves (px).
    neutral : str
        Name of the neutral scan.
    block : bool
        Serve until Ctrl-C; else return the running server (its ``session`` to close after ``stop``).
    out : file-like, optional
        Where the URL and the bad edits files found are printed (default stdout).

    Returns
    -------
    EditorServer

    Raises
    ------
    InputError
        A bad scans folder, neutral or option.
    """
    out = out or sys.stdout
    session = EditorSession(scans_dir, resolution=resolution, neutral=neutral)
    try:
        server = EditorServer(session, port=port,
                              rebuild=rebuilder(session, rig_dir) if rig_dir is not None else None).start()
    except BaseException:
        session.close()
        raise
    for st in session.expressions.values():
        if st.error:
            print(f"error: {st.error}", file=out, flush=True)
    print(f"scanrig editor: {server.url}  (Ctrl-C to stop)", file=out, flush=True)
    if not block:
        if open_browser:
            import webbrowser  # only when a page is opened

            webbrowser.open(server.url)
        return server
    try:
        serve_until_interrupted(server, url=server.url, open_browser=open_browser)
    finally:
        session.close()
    return server
