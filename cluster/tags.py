"""Resource tags: the ONE place that names the Dask resources of the edge cluster.

Dask resources are quantities, not labels: a worker that advertises ``{"recon-server-1": 10}`` runs at
most ten tasks that each ask for one unit. Every reconstruction task asks for one unit of its server's
tag; the difference detector asks for one unit of ``DD_TAG``. The inventory, the worker start-up (local
and production) and the flows all read the tags from here.
"""

from __future__ import annotations

import re

SERVER_TAG_PREFIX = "recon-"
DD_TAG = "dd"
# One unit per task: the controller's x_k tasks on server k take x_k units of its tag.
UNITS_PER_TASK = 1

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def check_name(name: str) -> str:
    """Return ``name`` if it can be a server name (and so part of a Dask resource tag), else raise."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"server name {name!r} must match {_NAME.pattern} (it becomes a Dask resource tag)")
    return name


def server_tag(name: str) -> str:
    """The Dask resource tag of reconstruction server ``name`` (e.g. ``recon-server-1``)."""
    return SERVER_TAG_PREFIX + check_name(name)


def server_of_tag(tag: str) -> str | None:
    """The server name inside a reconstruction tag, or None when ``tag`` is not one (e.g. ``dd``)."""
    return tag[len(SERVER_TAG_PREFIX) :] if tag.startswith(SERVER_TAG_PREFIX) else None


def server_resources(name: str, x_max: int) -> dict[str, float]:
    """The resources a worker of server ``name`` advertises: its capacity x_max in task units."""
    if int(x_max) < 1:
        raise ValueError(f"{x_max=} for server {name!r} but a server must run at least one task")
    return {server_tag(name): float(int(x_max) * UNITS_PER_TASK)}


def dd_resources() -> dict[str, float]:
    """The resources the difference-detector worker advertises (one DD window at a time)."""
    return {DD_TAG: 1.0}


def task_restriction(server: str) -> dict[str, float]:
    """``resources=`` for one reconstruction task pinned to ``server``."""
    return {server_tag(server): float(UNITS_PER_TASK)}


def dd_restriction() -> dict[str, float]:
    """``resources=`` for one difference-detector window."""
    return {DD_TAG: 1.0}


def resources_arg(resources: dict[str, float]) -> str:
    """The ``dask worker --resources`` spelling of ``resources`` (``"recon-server-1=10"``)."""
    return " ".join(f"{k}={v:g}" for k, v in sorted(resources.items()))
