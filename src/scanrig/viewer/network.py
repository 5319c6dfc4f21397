"""Which addresses and names reach the viewer: loopback or not, this machine's interfaces, allowed ``Host`` names.

The viewer binds loopback by default.  Bound to another address (a LAN
address, or ``0.0.0.0`` / ``::`` for every interface) it is reachable from the
network, e.g. by a VR headset, and the ``Host`` header check that keeps web
pages from reaching it through DNS rebinding must allow the names that name
this machine, and only those:

* loopback bind: ``localhost``, ``127.0.0.1``, ``[::1]`` and the bound name;
* a given address or name: it, the addresses a name resolves to, and the
  machine's host name (``socket.gethostname()``, its ``.local`` mDNS name and
  its fully qualified name);
* ``0.0.0.0`` / ``::``: the loopback names, every address of this machine
  (:func:`interface_addresses`) and the host names.

Everything is found with the standard library: the host name's own addresses
(``getaddrinfo``) and the source address the kernel picks for the default
route (a UDP ``connect``, which sends no packet).
"""

from __future__ import annotations

import ipaddress
import socket

__all__ = ["allowed_hosts", "host_names", "interface_addresses", "is_loopback", "is_wildcard", "server_names",
           "url_host"]

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
#: Destinations of the UDP ``connect`` that asks the kernel which address the default route leaves
#: from: documentation addresses (RFC 5737, RFC 3849), never contacted (a UDP connect sends nothing).
_ROUTE_PROBES = ((socket.AF_INET, "198.51.100.1"), (socket.AF_INET6, "2001:db8::1"))


def _ip(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(host.strip("[]").split("%")[0])
    except ValueError:
        return None


def is_wildcard(host: str) -> bool:
    """Whether ``host`` binds every interface (``""``, ``0.0.0.0``, ``::``)."""
    ip = _ip(host) if host else None
    return host == "" or (ip is not None and ip.is_unspecified)


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the server on this machine only.

    ``localhost``, loopback addresses, and names that resolve to loopback
    addresses only (``/etc/hosts`` often maps the host name so).
    """
    if host.lower() == "localhost":
        return True
    if is_wildcard(host):
        return False
    ip = _ip(host)
    if ip is not None:
        return ip.is_loopback
    resolved = _resolve(host)
    return bool(resolved) and all(_ip(a).is_loopback for a in resolved)


def _resolve(name: str) -> list[str]:
    """The addresses ``name`` resolves to (none when it does not resolve)."""
    try:
        infos = socket.getaddrinfo(name, None, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError):
        return []
    return list(dict.fromkeys(str(info[4][0]).split("%")[0] for info in infos))


def host_names() -> list[str]:
    """This machine's names: the host name, its ``.local`` (mDNS) name and its fully qualified name."""
    name = socket.gethostname().lower()
    names = [name, name.split(".")[0] + ".local"]
    try:
        names.append(socket.getfqdn().lower())
    except OSError:
        pass
    return [n for n in dict.fromkeys(names) if n and n != "localhost"]


def interface_addresses() -> list[str]:
    """This machine's non-loopback addresses (IPv4 first): where a device on the LAN can reach it.

    The addresses the host name resolves to, and for each of IPv4 and IPv6 the
    source address of the default route (a UDP socket ``connect``: no packet
    is sent).  IPv6 link-local addresses are left out (they need a zone to be
    used in a URL).
    """
    found = [a for n in host_names()[:1] for a in _resolve(n)]
    for family, probe in _ROUTE_PROBES:
        try:
            with socket.socket(family, socket.SOCK_DGRAM) as s:
                s.connect((probe, 9))
                found.append(str(s.getsockname()[0]).split("%")[0])
        except OSError:  # no route for this family
            continue
    out = []
    for a in dict.fromkeys(found):
        ip = _ip(a)
        if ip is None or ip.is_loopback or ip.is_unspecified or (ip.version == 6 and ip.is_link_local):
            continue
        out.append(str(ip))
    return sorted(out, key=lambda a: (_ip(a).version, a))


def url_host(host: str) -> str:
    """``host`` as it appears in a URL or a ``Host`` header (IPv6 addresses in brackets)."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def server_names(host: str) -> list[str]:
    """The names and addresses (bare, lower case) that name a server bound to ``host``.

    See the module docstring for what each kind of bind allows; these are also the subject
    alternative names of the viewer's TLS certificate.
    """
    host = host.lower().strip("[]")
    if is_loopback(host):
        names = [host, *LOOPBACK_NAMES]
    elif is_wildcard(host):
        names = [*LOOPBACK_NAMES, *interface_addresses(), *host_names()]
    else:
        names = [host, *_resolve(host), *host_names()]
    return list(dict.fromkeys(names))


def allowed_hosts(host: str, port: int, *, default_port: int = 80) -> frozenset[str]:
    """The ``Host`` header values a server bound to ``host:port`` answers (lower case).

    Parameters
    ----------
    host : str
        The bound address or name (:func:`server_names` says what each allows).
    port : int
        The bound port; a header without a port is allowed only when this is
        ``default_port`` (80 for HTTP, 443 for HTTPS).
    default_port : int
        The scheme's default port.
    """
    out = set()
    for n in server_names(host):
        n = url_host(n)
        out.add(f"{n}:{port}")
        if port == default_port:
            out.add(n)
    return frozenset(out)
