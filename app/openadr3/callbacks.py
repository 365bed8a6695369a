"""The OpenADR callback policy: which webhook addresses the VTN may call (``refusal``).
Checked when a subscription is created or replaced (``app.openadr3.vtn``) and again at each
delivery (``app.openadr3.notify``)."""

from __future__ import annotations

import ipaddress
import socket
from urllib.parse import urlsplit


def refusal(url: str, private_ok: bool) -> str | None:
    """Why the VTN must not call ``url`` (None: it may): a host that does not resolve, or,
    unless ``private_ok``, one with a loopback, private, link-local or reserved address
    (checked again at each delivery, so a name that later points inside is refused too)."""
    host = urlsplit(url).hostname
    if not host:
        return "the callback URL has no host"
    try:
        infos = socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP)
    except (socket.gaierror, UnicodeError):
        return f"the callback host {host!r} does not resolve"
    if private_ok:
        return None
    for info in infos:
        ip = ipaddress.ip_address(info[4][0].split("%")[0])
        if not ip.is_global or ip.is_multicast:
            return (f"the callback host {host!r} is at {ip}, an address inside a private "
                    "network (DEMPC_WEBHOOK_PRIVATE_NETWORKS allows these)")
    return None
