"""The controller's assignment x as Dask restrictions: pure functions, no cluster needed.

x maps server name -> number of tasks (paper Section 4, x = {x_1..x_K}); each of the x_k tasks on server
k becomes one Dask task that asks for one unit of the server's resource tag (``cluster/tags.py``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from . import tags


@dataclass(frozen=True)
class Placement:
    """One task pinned to one server: submit it with ``resources=placement.resources``."""

    timestamp: int
    server: str

    @property
    def tag(self) -> str:
        return tags.server_tag(self.server)

    @property
    def resources(self) -> dict[str, float]:
        return tags.task_restriction(self.server)


def placements(
    x: Mapping[str, int], timestamps: Sequence[int], capacity: Mapping[str, int] | None = None
) -> list[Placement]:
    """Pin ``timestamps`` (in order) to servers: the first x_1 to the first server of ``x``, and so on.

    Takes x (server -> task count, sum equal to ``len(timestamps)``, constraint C1 of P4) and optionally
    each server's capacity x_max; returns one ``Placement`` per timestamp. Raises ValueError when x does
    not cover the tasks exactly, names a server outside ``capacity`` or exceeds a capacity.
    """
    ts = [int(t) for t in timestamps]
    if len(set(ts)) != len(ts):
        raise ValueError(f"{timestamps=} repeat a timestamp")
    total = 0
    for name, k in x.items():
        tags.check_name(name)
        if int(k) != k or k < 0:
            raise ValueError(f"x[{name!r}]={k!r} but expected a non-negative integer")
        if capacity is not None:
            if name not in capacity:
                raise ValueError(f"x names server {name!r} that is not in the cluster ({sorted(capacity)})")
            if k > capacity[name]:
                raise ValueError(f"x[{name!r}]={k} exceeds its capacity x_max={capacity[name]}")
        total += int(k)
    if total != len(ts):
        raise ValueError(f"sum(x)={total} ({dict(x)}) but {len(ts)} tasks need a server")
    out: list[Placement] = []
    i = 0
    for name, k in x.items():
        out.extend(Placement(t, name) for t in ts[i : i + int(k)])
        i += int(k)
    return out


def assignment_of(pl: Sequence[Placement]) -> dict[str, int]:
    """The x that ``pl`` realises (server -> count), the inverse of ``placements``."""
    x: dict[str, int] = {}
    for p in pl:
        x[p.server] = x.get(p.server, 0) + 1
    return x


def unplaceable(pl: Sequence[Placement], offered: Mapping[str, float]) -> list[Placement]:
    """The placements whose resource no live worker offers (they would wait forever, dask/dask#9587)."""
    return [p for p in pl if offered.get(p.tag, 0.0) < tags.UNITS_PER_TASK]


def live_servers(offered: Mapping[str, float]) -> list[str]:
    """Server names whose reconstruction tag some live worker offers, from a tag -> quantity map."""
    out = []
    for tag, q in offered.items():
        name = tags.server_of_tag(tag)
        if name is not None and q >= tags.UNITS_PER_TASK:
            out.append(name)
    return sorted(out)
