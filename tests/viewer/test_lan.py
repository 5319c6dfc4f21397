"""The viewer off loopback: a headset on the LAN, HTTPS with the self-signed certificate, wss.

The server must answer the names of this machine's interfaces and nothing else
(DNS-rebinding defence), print a warning and the URLs to open, serve HTTPS and
``wss://`` with a per-user certificate that is reused while it fits, and, in
headless Chromium, the page served over HTTPS on a non-loopback address must
be a secure context that offers WebXR (over plain HTTP it is not).
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import http.client
import json
import os
import socket
import ssl
import stat
import subprocess
import sys
import threading
import time

import pytest

from _ci import unavailable
from _browser import CHROMIUM_ARGS, chromium_path, open_viewer, sync_playwright
from scanrig.viewer import ViewerServer, announce, interface_addresses, is_loopback, viewer_certificate
from scanrig.viewer import network
from scanrig.viewer import websocket as ws


@pytest.fixture(scope="module")
def lan_address() -> str:
    """A non-loopback IPv4 address of this machine (skips where there is none; fails under CI=true)."""
    addrs = [a for a in interface_addresses() if ":" not in a]
    if not addrs:
        message = "this machine has no non-loopback IPv4 address to serve the viewer on"
        unavailable(message)
    return addrs[0]


@pytest.fixture(scope="module")
def cert_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("scanrig-config")


def _get(port: int, path: str, host: str, *, connect_to: str = "127.0.0.1", context: ssl.SSLContext | None = None):
    if context is None:
        conn = http.client.HTTPConnection(connect_to, port, timeout=10)
    else:
        conn = http.client.HTTPSConnection(connect_to, port, timeout=10, context=context)
    conn.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
    conn.putheader("Host", host)
    conn.endheaders()
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, body


def _trusting(cert) -> ssl.SSLContext:
    """A client context that trusts exactly the viewer's certificate (and checks the host name)."""
    return ssl.create_default_context(cafile=str(cert.cert_path))


# -- names ----------------------------------------------------------------------------------

def test_allowed_host_names_follow_the_bind(lan_address):
    loop = network.allowed_hosts("127.0.0.1", 8123)
    assert loop == {"127.0.0.1:8123", "localhost:8123", "[::1]:8123"}
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and not is_loopback("0.0.0.0")

    every = network.allowed_hosts("0.0.0.0", 8123)
    assert loop <= every  # loopback still works
    assert f"{lan_address}:8123" in every
    assert f"{network.host_names()[0]}:8123" in every
    assert network.host_names()[0].split(".")[0] + ".local:8123" in every
    assert "0.0.0.0:8123" not in every and "evil.example:8123" not in every
    assert all(h.endswith(":8123") for h in every)  # no port-less names off the default port

    one = network.allowed_hosts(lan_address, 443, default_port=443)
    assert {f"{lan_address}:443", lan_address} <= one
    assert "127.0.0.1:443" not in one  # loopback cannot reach a server bound to a LAN address


# -- plain HTTP on every interface ---------------------------------------------------------------

@pytest.fixture(scope="module")
def wildcard_server(grid_rig_dir):
    srv = ViewerServer(grid_rig_dir, host="0.0.0.0").start()
    yield srv
    srv.stop()


def test_wildcard_bind_answers_this_machine_and_refuses_other_hosts(wildcard_server, lan_address):
    srv = wildcard_server
    port = srv.port
    assert srv.url == f"http://127.0.0.1:{port}/"  # never http://0.0.0.0:PORT/
    status, body = _get(port, "/", f"127.0.0.1:{port}")
    assert status == 200 and b"viewer.js" in body
    assert _get(port, "/api/manifest.json", f"localhost:{port}")[0] == 200
    assert _get(port, "/api/manifest.json", f"{lan_address}:{port}", connect_to=lan_address)[0] == 200
    assert _get(port, "/", f"{network.host_names()[0]}:{port}")[0] == 200
    for foreign in ("evil.example", f"evil.example:{port}", f"0.0.0.0:{port}", f"{lan_address}.nip.io:{port}"):
        assert _get(port, "/", foreign)[0] == 403, foreign
    with pytest.raises(ConnectionError):
        ws.connect(srv.ws_url, origin="http://evil.example")
    # the path rules are the same as on loopback
    for path in ("/static/../server.py", "/static/%2e%2e/server.py", "/vendor/three/package.json", "/rig/rig.json"):
        assert _get(port, path, f"127.0.0.1:{port}")[0] == 404, path


def test_announce_warns_and_lists_the_lan_urls(wildcard_server, grid_rig_dir, lan_address, capsys):
    announce(wildcard_server)
    out, err = capsys.readouterr()
    assert f"http://127.0.0.1:{wildcard_server.port}/" in out
    assert f"http://{lan_address}:{wildcard_server.port}/" in out
    assert "0.0.0.0:" not in out
    assert "warning: the viewer is visible on the network" in err
    assert "--https" in err and f"adb reverse tcp:{wildcard_server.port}" in err
    with ViewerServer(grid_rig_dir) as local:
        assert local.lan_urls == []
        announce(local)
    out, err = capsys.readouterr()
    assert err == "" and f"http://127.0.0.1:{local.port}/" in out


# -- the certificate ----------------------------------------------------------------------------

def test_certificate_is_made_once_private_and_reused_while_it_fits(tmp_path):
    from _ci import require_module

    require_module("cryptography")
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

    where = tmp_path / "cfg" / "scanrig"
    hosts = ["localhost", "127.0.0.1", "vm.local", "192.0.2.7"]
    first = viewer_certificate(hosts, directory=where)
    assert first.created
    assert stat.S_IMODE(first.key_path.stat().st_mode) == 0o600
    assert stat.S_IMODE(where.stat().st_mode) == 0o700
    assert set(first.hosts) == set(hosts)
    pem = first.cert_path.read_bytes()
    der = ssl.PEM_cert_to_DER_cert(pem.decode("ascii"))
    assert first.sha256 == ":".join(f"{b:02X}" for b in hashlib.sha256(der).digest())
    cert = x509.load_pem_x509_certificate(pem)
    spki = cert.public_key().public_bytes(Encoding.DER, PublicFormat.SubjectPublicKeyInfo)
    assert first.spki_sha256 == base64.b64encode(hashlib.sha256(spki).digest()).decode("ascii")
    assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False

    again = viewer_certificate(["127.0.0.1", "vm.local"], directory=where)  # a subset: reused
    assert not again.created and again.sha256 == first.sha256 and again.cert_path.read_bytes() == pem

    later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=400)  # expired: replaced
    renewed = viewer_certificate(hosts, directory=where, now=later)
    assert renewed.created and renewed.sha256 != first.sha256

    moved = viewer_certificate([*hosts, "10.9.8.7"], directory=where, now=later)  # a new address: replaced
    assert moved.created and "10.9.8.7" in moved.hosts

    other = viewer_certificate(hosts, directory=tmp_path / "other")
    (where / "viewer-key.pem").write_bytes(other.key_path.read_bytes())  # key no longer matches: replaced
    os.chmod(where / "viewer-key.pem", 0o600)
    assert viewer_certificate([*hosts, "10.9.8.7"], directory=where, now=later).created


# -- HTTPS and wss on a LAN address ------------------------------------------------------------

@pytest.fixture(scope="module")
def https_server(grid_rig_dir, lan_address, cert_dir):
    from _ci import require_module

    require_module("cryptography")
    srv = ViewerServer(grid_rig_dir, host=lan_address, https=True, cert_dir=cert_dir).start()
    yield srv
    srv.stop()


def test_https_on_a_lan_address_serves_with_a_certificate_for_it(https_server, lan_address, grid_rig_dir):
    srv = https_server
    assert srv.url == f"https://{lan_address}:{srv.port}/" and srv.lan_urls == [srv.url]
    assert lan_address in srv.certificate.hosts
    ctx = _trusting(srv.certificate)  # verifies the chain *and* that the certificate names lan_address
    status, body = _get(srv.port, "/rig/rig.glb", f"{lan_address}:{srv.port}", connect_to=lan_address, context=ctx)
    assert status == 200 and body == (grid_rig_dir / "rig.glb").read_bytes()
    assert _get(srv.port, "/", "evil.example", connect_to=lan_address, context=ctx)[0] == 403
    # what the browser is shown is the certificate whose fingerprint was printed
    with socket.create_connection((lan_address, srv.port), timeout=10) as raw, \
            ctx.wrap_socket(raw, server_hostname=lan_address) as tls:
        der = tls.getpeercert(binary_form=True)
    assert ":".join(f"{b:02X}" for b in hashlib.sha256(der).digest()) == srv.certificate.sha256
    # a plain-HTTP request to the HTTPS port gets no page (and does not stop the server)
    with pytest.raises((http.client.HTTPException, ConnectionError)):
        _get(srv.port, "/", f"{lan_address}:{srv.port}", connect_to=lan_address)
    assert _get(srv.port, "/", f"{lan_address}:{srv.port}", connect_to=lan_address, context=ctx)[0] == 200


def test_a_silent_client_does_not_block_the_https_server(https_server, lan_address):
    """TLS handshakes run in each connection's thread: a connection that never speaks blocks no one."""
    srv = https_server
    with socket.create_connection((lan_address, srv.port), timeout=10) as idle:
        status, _ = _get(srv.port, "/api/manifest.json", f"{lan_address}:{srv.port}", connect_to=lan_address,
                         context=_trusting(srv.certificate))
        assert status == 200
        idle.sendall(b"\x16")  # a byte of a handshake, then nothing: still no one blocked
        assert _get(srv.port, "/", f"{lan_address}:{srv.port}", connect_to=lan_address,
                    context=_trusting(srv.certificate))[0] == 200


def test_wss_relays_weights_while_the_server_broadcasts(https_server):
    """Two wss clients and the server send at once: every message arrives whole and in order."""
    srv = https_server
    ctx = _trusting(srv.certificate)
    sender = ws.connect(srv.ws_url, ssl_context=ctx)
    listener = ws.connect(srv.ws_url.replace("wss://", "https://"), ssl_context=ctx)  # https:// means wss://
    n = 300
    try:
        for _ in range(200):  # the server registers a client just after answering its upgrade
            if srv.client_count == 2:
                break
            time.sleep(0.05)
        assert srv.client_count == 2

        def publish():
            for i in range(n):
                srv.publish_weights({"jawOpen": i / n}, frame=i)

        t = threading.Thread(target=publish)
        t.start()
        for i in range(n):
            sender.send_text(json.dumps({"type": "weights", "values": [i / n], "frame": i}))
        relayed, published = [], []
        while len(relayed) < n or len(published) < n:
            msg = json.loads(listener.receive())
            (relayed if "values" in msg else published).append(msg["frame"])
        t.join()
        assert relayed == list(range(n)) and published == list(range(n))
        # the sender got the server's broadcasts too, over the same TLS connection it sent on
        got = [json.loads(sender.receive())["frame"] for _ in range(n)]
        assert got == list(range(n))
    finally:
        sender.close()
        listener.close()
    with pytest.raises(ssl.SSLCertVerificationError):  # an unknown certificate is not trusted by default
        ws.connect(srv.ws_url, ssl_context=ssl.create_default_context())


# -- headless Chromium ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pinned_browser(https_server):
    """Chromium trusting exactly the viewer's key (SPKI pin), not every certificate."""
    with sync_playwright() as p:
        args = CHROMIUM_ARGS + [f"--ignore-certificate-errors-spki-list={https_server.certificate.spki_sha256}"]
        b = p.chromium.launch(executable_path=chromium_path(), args=args, headless=True)
        yield b
        b.close()


def test_page_over_https_on_a_lan_address_is_a_secure_context_offering_xr(pinned_browser, https_server):
    page, log = open_viewer(pinned_browser, https_server.url)
    try:
        assert page.evaluate("location.protocol") == "https:"
        assert page.evaluate("window.isSecureContext") is True
        assert page.evaluate("'xr' in navigator && typeof navigator.xr.isSessionSupported === 'function'") is True
        assert page.locator("#VRButton").count() == 1  # three.js creates it only where navigator.xr exists
        assert "NEEDS HTTPS" not in page.locator("body").inner_text()
        # live weights over wss://
        page.wait_for_function("window.scanrig.connected === true", timeout=10_000)
        n0 = page.evaluate("window.scanrig.messages")
        assert https_server.publish_weights({"jawOpen": 0.6}, frame=7) >= 1
        page.wait_for_function(f"window.scanrig.messages > {n0}", timeout=10_000)
        names = page.evaluate("window.scanrig.names")
        assert page.evaluate("window.scanrig.getWeights()")[names.index("jawOpen")] == pytest.approx(0.6, abs=1e-4)
        assert log.errors == []
    finally:
        page.close()


def test_page_over_plain_http_on_a_lan_address_is_not_secure(pinned_browser, grid_rig_dir, lan_address):
    """Why --https exists: off localhost, plain HTTP gives no WebXR."""
    with ViewerServer(grid_rig_dir, host=lan_address) as srv:
        page, log = open_viewer(pinned_browser, srv.url)
        try:
            assert page.evaluate("window.isSecureContext") is False
            assert page.evaluate("'xr' in navigator") is False
            assert page.locator("#VRButton").count() == 0
            assert "WEBXR NEEDS HTTPS" in page.locator("body").inner_text()
        finally:
            page.close()


# -- the command line -------------------------------------------------------------------------------

def test_scanrig_view_https_on_every_interface(grid_rig_dir, lan_address, tmp_path):
    """``scanrig view --host 0.0.0.0 --https``: serves the LAN over HTTPS, prints the warning, the
    headset URLs and the fingerprint of the certificate it made in $XDG_CONFIG_HOME/scanrig."""
    from _ci import require_module

    require_module("cryptography")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "xdg"))
    proc = subprocess.Popen([sys.executable, "-c", "from scanrig.cli import app; app()", "view", str(grid_rig_dir),
                             "--host", "0.0.0.0", "--https", "--port", str(port), "--no-browser"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    cert_file = tmp_path / "xdg" / "scanrig" / "viewer-cert.pem"
    try:
        status = None
        for _ in range(300):  # the command starts in a few seconds (imports); give it up to a minute
            if proc.poll() is not None:
                break
            if cert_file.is_file():
                try:
                    ctx = ssl.create_default_context(cafile=str(cert_file))
                    status = _get(port, "/", f"{lan_address}:{port}", connect_to=lan_address, context=ctx)[0]
                    break
                except (OSError, ssl.SSLError):
                    pass
            time.sleep(0.2)
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=30)
    assert status == 200, (out, err)
    cert = viewer_certificate([], directory=cert_file.parent)  # the stored one, reused
    assert not cert.created
    assert f"https://127.0.0.1:{port}/" in out and f"https://{lan_address}:{port}/" in out
    assert "0.0.0.0:" not in out
    assert cert.sha256 in out and str(cert_file) in out
    assert "warning: the viewer is visible on the network" in err
