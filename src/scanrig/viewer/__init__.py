"""``scanrig view``: the rig in a web browser, rendered in real time with three.js.

See :mod:`scanrig.viewer.server` for what the local server serves,
:mod:`scanrig.viewer.network` for who may reach it off loopback (a headset on
the LAN), :mod:`scanrig.viewer.tls` for its HTTPS certificate, and
``static/viewer.js`` for the rendering (morph targets, masked texture blending
on the GPU, sliders, live weights, WebXR).
"""

from __future__ import annotations

import sys

from .network import allowed_hosts, interface_addresses, is_loopback, url_host
from .server import LocalRequestHandler, RigSource, ViewerServer, find_three, serve_until_interrupted, three_file
from .tls import Certificate, config_dir, viewer_certificate

__all__ = ["Certificate", "LocalRequestHandler", "RigSource", "ViewerServer", "allowed_hosts", "announce", "config_dir",
           "find_three", "interface_addresses", "is_loopback", "serve_until_interrupted", "three_file", "url_host",
           "view", "viewer_certificate"]


def announce(server: ViewerServer, *, out=None, err=None) -> None:
    """Print where the viewer is: its local URL; off loopback a warning and the URLs a headset
    can open; with HTTPS the certificate and its SHA-256 fingerprint.

    Parameters
    ----------
    server : ViewerServer
        The started server.
    out, err : file-like, optional
        Streams for the information and the warnings (default stdout, stderr).
    """
    out = out or sys.stdout
    err = err or sys.stderr
    print(f"scanrig viewer: {server.url}  (Ctrl-C to stop)", file=out, flush=True)
    if not is_loopback(server.host):
        print(f"warning: the viewer is visible on the network (bound to {server.host}): anyone who can reach "
              f"this machine on port {server.port} can see and drive the rig", file=err, flush=True)
        for url in server.lan_urls:
            print(f"  on the network: {url}", file=out, flush=True)
        if not server.lan_urls:
            print("  (no network address of this machine was found)", file=out, flush=True)
        if not server.https:
            print("note: WebXR (Enter VR) runs only over HTTPS off this machine: add --https, or forward "
                  f"the port of a USB headset to its localhost (adb reverse tcp:{server.port} tcp:{server.port})",
                  file=err, flush=True)
    cert = server.certificate
    if cert is not None:
        state = "new" if cert.created else "reused"
        print(f"TLS certificate ({state}, self-signed, valid until {cert.not_after:%Y-%m-%d}): {cert.cert_path}",
              file=out, flush=True)
        print(f"  SHA-256 fingerprint: {cert.sha256}", file=out, flush=True)
        print("  the browser warns once about it: check that its fingerprint is this one, then proceed",
              file=out, flush=True)


def view(rig_dir, *, host: str = "127.0.0.1", port: int = 0, scans=None, open_browser: bool = True,
         block: bool = True, https: bool = False, cert_dir=None):
    """Serve RIG_DIR (or a ``.glb``) and open the browser on it.

    Parameters
    ----------
    rig_dir : path-like
        A rig folder, or a ``.glb`` (e.g. a ``puppet --record`` output, whose
        animation plays).
    host, port :
        Address to bind: loopback and any free port by default.  Another
        address (``0.0.0.0``: every interface) lets a headset on the LAN in;
        a warning and the URLs to open are printed.
    scans : path-like, optional
        The scans folder, for the side-by-side with the input scans.
    open_browser : bool
        Open the system's web browser on the page.
    block : bool
        Serve until interrupted (Ctrl-C); else return the running server.
    https : bool
        Serve HTTPS with the per-user self-signed certificate (made on first
        use, its fingerprint printed): WebXR needs it off localhost.
    cert_dir : path-like, optional
        Where that certificate is kept (default :func:`config_dir`).

    Returns
    -------
    ViewerServer
        The (stopped, when ``block``) server.
    """
    server = ViewerServer(rig_dir, host=host, port=port, scans_dir=scans, https=https, cert_dir=cert_dir).start()
    announce(server)
    if not block:
        if open_browser:
            import webbrowser  # only when a page is opened

            webbrowser.open(server.url)
        return server
    serve_until_interrupted(server, url=server.url, open_browser=open_browser)
    return server
