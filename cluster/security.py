"""Closed by default: which addresses the cluster may listen on or connect to, and the checks on them.

Every listener binds loopback unless the operator names another interface. Plain ``tcp://`` (no
authentication, no encryption: a distributed client that reaches a worker runs code on it) is accepted
on loopback only; elsewhere it needs the operator's explicit ``allow_insecure``: the inventory's
``[scheduler] allow_insecure = true``, the ``--allow-insecure`` flag of ``edgerecon cluster
scheduler|worker``, or ``EDGERECON_ALLOW_INSECURE=1`` in the environment of a served flow. ``tls://``
with the inventory's ``[tls]`` certificates (mutual TLS) is the production path.

Nothing here sends traffic or resolves a name: a host is loopback when it is ``localhost`` or an
IP literal in 127.0.0.0/8 or ``::1``; any other name counts as a network address.
"""

from __future__ import annotations

import ipaddress
import logging
import os
from pathlib import Path

from edgerecon.models.errors import EdgereconError

logger = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
# The operator's switches (see the module docstring); one name each, documented in infra/README.md.
ALLOW_INSECURE_ENV = "EDGERECON_ALLOW_INSECURE"
OUT_ROOT_ENV = "EDGERECON_OUT_ROOT"
SCHEMES = ("tcp", "tls")


class InsecureAddressError(EdgereconError, ValueError):
    """An address the cluster would listen on or connect to is not allowed; carries it and why."""

    def __init__(self, message: str, *, address: str, what: str) -> None:
        self.address = address
        self.what = what
        super().__init__(f"{what} {address!r}: {message}")


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and IP literals of the loopback networks (no name is resolved)."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def split_address(address: str, what: str = "address") -> tuple[str, str, int | None]:
    """``(scheme, host, port)`` of a distributed address ``[scheme://]host[:port]`` (scheme tcp if absent)."""
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in SCHEMES:
        raise InsecureAddressError(
            f"scheme {scheme!r} is not one of {SCHEMES} (use tls://HOST:PORT)", address=address, what=what
        )
    if rest.startswith("["):  # [::1]:8786
        host, _, tail = rest[1:].partition("]")
        port_s = tail.removeprefix(":")
    elif rest.count(":") == 1:
        host, _, port_s = rest.partition(":")
    else:
        host, port_s = rest, ""
    if not host:
        raise InsecureAddressError("has no host (expected SCHEME://HOST:PORT)", address=address, what=what)
    if port_s and not (port_s.isdigit() and 0 <= int(port_s) <= 65535):
        raise InsecureAddressError(f"port {port_s!r} is not a number in 0..65535", address=address, what=what)
    return scheme, host, int(port_s) if port_s else None


def insecure_allowed_by_env() -> bool:
    """The operator's ``EDGERECON_ALLOW_INSECURE=1`` (also ``true``/``yes``) in this process's environment."""
    return os.environ.get(ALLOW_INSECURE_ENV, "").strip().lower() in ("1", "true", "yes")


def check_address(address: str, *, allow_insecure: bool = False, what: str = "scheduler address") -> str:
    """Return ``address`` if plain tcp:// stays on loopback, it is tls://, or ``allow_insecure``; else raise.

    An allowed insecure address is logged as a warning, so the opening shows in the run's log.
    """
    scheme, host, _ = split_address(address, what)
    if scheme == "tls" or is_loopback(host):
        return address
    if not allow_insecure:
        raise InsecureAddressError(
            "plain tcp:// on a network address lets anyone who reaches it run code on the workers; use "
            "tls:// with the inventory's [tls] certificates, or allow it explicitly ([scheduler] "
            f"allow_insecure = true in the inventory, --allow-insecure, or {ALLOW_INSECURE_ENV}=1)",
            address=address,
            what=what,
        )
    logger.warning(
        "%s %s is plain tcp:// on a network address (allowed by the operator's allow_insecure):"
        " no authentication, no encryption",
        what,
        address,
    )
    return address


def check_listen_host(host: str, *, tls: bool, allow_insecure: bool = False, what: str = "scheduler") -> str:
    """Return ``host`` for a listener: loopback always; another interface with TLS or ``allow_insecure``.

    A non-loopback listener is logged (warning), naming the interface.
    """
    if is_loopback(host):
        return host
    if not tls and not allow_insecure:
        raise InsecureAddressError(
            "a plain tcp:// listener on a network interface lets anyone who reaches it run code on the "
            "workers; add [tls] certificates to the inventory, listen on 127.0.0.1, or pass --allow-insecure",
            address=host,
            what=f"{what} listen host",
        )
    logger.warning(
        "%s listens on %s (%s), not loopback: reachable from the network",
        what,
        host,
        "TLS" if tls else "plain tcp allowed by --allow-insecure / allow_insecure",
    )
    return host


def out_root() -> Path | None:
    """The operator's ``EDGERECON_OUT_ROOT`` (resolved), or None when no root is configured."""
    root = os.environ.get(OUT_ROOT_ENV, "").strip()
    return Path(root).expanduser().resolve() if root else None


def check_out(out: str | Path, root: Path | None = None) -> Path:
    """``out`` resolved; when an output root is configured (``root`` or ``EDGERECON_OUT_ROOT``) it must lie
    inside it (after resolving ``..`` and symbolic links), else ``InsecureAddressError``."""
    resolved = Path(out).expanduser().resolve()
    root = root if root is not None else out_root()
    if root is not None and not resolved.is_relative_to(root.resolve()):
        raise InsecureAddressError(
            f"resolves to {resolved}, outside the operator's output root {root} "
            f"({OUT_ROOT_ENV}); choose a folder under it",
            address=str(out),
            what="output folder",
        )
    return resolved


def check_flow_parameters(*, scheduler: str | None, out: str | Path, tls: bool) -> Path:
    """Validate the parameters of one session-flow run that a caller of the Prefect API chooses.

    ``scheduler``: None, loopback, or tls:// (only when the inventory has ``[tls]``: ``tls`` True, so the
    client verifies the scheduler against the box's CA); plain tcp:// elsewhere only with the operator's
    ``EDGERECON_ALLOW_INSECURE=1``. ``out``: inside ``EDGERECON_OUT_ROOT`` when that is set. Returns ``out``
    resolved; raises ``InsecureAddressError`` naming the parameter.
    """
    if scheduler is not None:
        scheme, _, _ = split_address(scheduler, "flow parameter scheduler")
        if scheme == "tls" and not tls:
            raise InsecureAddressError(
                "is tls:// but the inventory has no [tls] certificates to verify it with",
                address=scheduler,
                what="flow parameter scheduler",
            )
        check_address(scheduler, allow_insecure=insecure_allowed_by_env(), what="flow parameter scheduler")
    return check_out(out)
