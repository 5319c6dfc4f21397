"""``scanrig view``: the rig in a web browser, rendered in real time with three.js.

See :mod:`scanrig.viewer.server` for what the local server serves and
``static/viewer.js`` for the rendering (morph targets, masked texture blending
on the GPU, sliders, live weights, WebXR).
"""

from __future__ import annotations

import time

from .server import RigSource, ViewerServer, find_three

__all__ = ["RigSource", "ViewerServer", "find_three", "view"]


def view(rig_dir, *, host: str = "127.0.0.1", port: int = 0, scans=None, open_browser: bool = True,
         block: bool = True):
    """Serve RIG_DIR (or a ``.glb``) and open the browser on it.

    Parameters
    ----------
    rig_dir : path-like
        A rig folder, or a ``.glb`` (e.g. a ``puppet --record`` output, whose
        animation plays).
    host, port :
        Address to bind: loopback and any free port by default.
    scans : path-like, optional
        The scans folder, for the side-by-side with the input scans.
    open_browser : bool
        Open the system's web browser on the page.
    block : bool
        Serve until interrupted (Ctrl-C); else return the running server.

    Returns
    -------
    ViewerServer
        The (stopped, when ``block``) server.
    """
    import webbrowser

    server = ViewerServer(rig_dir, host=host, port=port, scans_dir=scans).start()
    print(f"scanrig viewer: {server.url}  (Ctrl-C to stop)", flush=True)
    if open_browser:
        webbrowser.open(server.url)
    if not block:
        return server
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return server
