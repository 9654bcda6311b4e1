"""The destination guard: a callback URL may not turn the service against hosts it can reach and its callers cannot.

A destination is accepted when

1. its scheme is ``https`` (``http`` too in development mode), it has a host and no user name or password;
2. its host matches one of the patterns of ``webhook_allowed_hosts`` (``fnmatch``, case-blind);
3. every address the host resolves to (an IP literal is its own address) is globally routable: not private
   (RFC 1918, unique-local), loopback, link-local (cloud metadata at 169.254.169.254), multicast, reserved,
   unspecified, shared (100.64/10), nor an IPv6 form of one (IPv4-mapped, 6to4, Teredo).

Development mode (``webhook_development_mode``) skips rule 3 and the scheme rule, so a receiver on 127.0.0.1 can
be tested; the allow-list still applies. The check runs when a URL is registered (a request's
``status_callback_urls``, a webhook endpoint) and again at every send, where the sender connects to the address
this check returned rather than resolving the name a second time: a name that resolved to a public address at
the check cannot rebind to an internal one for the connection (DNS rebinding).
"""

from __future__ import annotations

import fnmatch
import ipaddress
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from urllib.parse import urlsplit

from service.settings import Settings

__all__ = ["MAX_URL_CHARS", "Destination", "RefusedDestination", "Resolver", "check", "parse", "resolve_checked",
           "system_resolver"]

MAX_URL_CHARS = 2048

IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address

Resolver = Callable[[str, int], Sequence[str]]
"""``resolve(host, port)`` → the host's addresses as text (what :func:`system_resolver` does through DNS)."""

_DEFAULT_PORTS = {"https": 443, "http": 80}
_SHARED = ipaddress.ip_network("100.64.0.0/10")


class RefusedDestination(ValueError):
    """A callback URL the guard refuses; ``reason`` says which rule."""

    def __init__(self, url: str, reason: str) -> None:
        super().__init__(f"{url}: {reason}")
        self.url = url
        self.reason = reason


@dataclass(frozen=True)
class Destination:
    """A parsed, statically checked URL: where to connect and what to ask for."""

    url: str
    scheme: str
    host: str
    """Lower-case, without the brackets of an IPv6 literal."""
    port: int
    target: str
    """Path and query (``/`` when empty); a fragment is never sent."""

    @property
    def host_header(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return host if self.port == _DEFAULT_PORTS[self.scheme] else f"{host}:{self.port}"


def system_resolver(host: str, port: int) -> list[str]:
    """The addresses of ``host`` through the system resolver (``getaddrinfo``), in its order, without repeats."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return list(dict.fromkeys(str(info[4][0]).split("%", 1)[0] for info in infos))


def _allowed_patterns(settings: Settings) -> list[str]:
    return [p.strip().lower() for p in settings.webhook_allowed_hosts.split(",") if p.strip()]


def _refusal(address: IPAddress) -> str | None:
    """Why ``address`` may not be a destination (outside development mode), or None."""
    if isinstance(address, ipaddress.IPv6Address):
        for embedded in (address.ipv4_mapped, address.sixtofour, address.teredo[1] if address.teredo else None):
            if embedded is not None:
                return _refusal(embedded)
    for test, what in (("is_loopback", "loopback"), ("is_link_local", "link-local"), ("is_multicast", "multicast"),
                       ("is_unspecified", "unspecified"), ("is_private", "private"), ("is_reserved", "reserved")):
        if getattr(address, test):
            return what
    if isinstance(address, ipaddress.IPv4Address) and address in _SHARED:
        return "shared (carrier-grade NAT)"
    if not address.is_global:
        return "not globally routable"
    return None


def parse(url: str, settings: Settings) -> Destination:
    """Rules 1 and 2 of the module docstring (and rule 3 for an IP literal); raises :class:`RefusedDestination`."""
    if len(url) > MAX_URL_CHARS:
        raise RefusedDestination(url[:100] + "…", f"longer than {MAX_URL_CHARS} characters")
    development = settings.webhook_development_mode
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise RefusedDestination(url, f"not a valid URL ({exc})") from None
    scheme = parts.scheme.lower()
    if scheme != "https" and not (development and scheme == "http"):
        raise RefusedDestination(url, "only https:// destinations are accepted" + (
            "" if scheme != "http" else " (http:// only in development mode)"))
    if parts.username is not None or parts.password is not None:
        raise RefusedDestination(url, "a destination may not carry a user name or password")
    host = (parts.hostname or "").rstrip(".")
    if not host:
        raise RefusedDestination(url, "the URL names no host")
    patterns = _allowed_patterns(settings)
    if not any(fnmatch.fnmatchcase(host, p) for p in patterns):
        raise RefusedDestination(url, f"host {host!r} is not in the allow-list (RFF_WEBHOOK_ALLOWED_HOSTS: "
                                      f"{', '.join(patterns) or 'empty'})")
    try:
        literal: IPAddress | None = ipaddress.ip_address(host)
    except ValueError:
        literal = None
    if literal is not None and not development and (why := _refusal(literal)):
        raise RefusedDestination(url, f"address {literal} is {why}")
    target = parts.path or "/"
    if parts.query:
        target += "?" + parts.query
    return Destination(url=url, scheme=scheme, host=host, port=port or _DEFAULT_PORTS[scheme], target=target)


def resolve_checked(destination: Destination, settings: Settings, resolve: Resolver = system_resolver) -> list[str]:
    """Rule 3: the host's addresses, every one of them checked; the sender connects to these. Raises
    :class:`RefusedDestination` when the name does not resolve or any address is refused (one internal address is
    enough: which one a client would pick is not ours to guess)."""
    try:
        ipaddress.ip_address(destination.host)
        addresses: Sequence[str] = [destination.host]
    except ValueError:
        try:
            addresses = resolve(destination.host, destination.port)
        except OSError as exc:
            raise RefusedDestination(destination.url, f"host {destination.host!r} does not resolve ({exc})") from None
    if not addresses:
        raise RefusedDestination(destination.url, f"host {destination.host!r} resolves to no address")
    if not settings.webhook_development_mode:
        for text in addresses:
            why = _refusal(ipaddress.ip_address(text))
            if why:
                raise RefusedDestination(destination.url,
                                         f"host {destination.host!r} resolves to {text}, which is {why}")
    return list(addresses)


def check(url: str, settings: Settings, resolve: Resolver = system_resolver) -> tuple[Destination, list[str]]:
    """The whole guard on ``url``: the destination and the addresses to connect to."""
    destination = parse(url, settings)
    return destination, resolve_checked(destination, settings, resolve)
