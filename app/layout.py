"""Where the one-line diagram draws each bus, computed from the topology alone.

A tidy tree drawn top-down from the reference bus (the substation): a bus's row is its
depth in a breadth-first spanning tree, leaves take consecutive columns in depth-first
order, and a parent sits over the middle of its children. A radial feeder is exactly that
tree; a meshed case keeps its other branches as chords between the placed buses. Islands
(a bus the reference cannot reach) are laid out as trees of their own to the right.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from solver.network import Network


@dataclass(frozen=True)
class Placed:
    bus: int  # the case's bus number
    x: float  # column (0 .. width - 1)
    y: int  # row: depth from the reference bus
    parent: int | None  # the bus it hangs from in the spanning tree


def one_line(net: Network) -> list[Placed]:
    """Every bus's position, in the network's bus order."""
    n = net.n_bus
    adj: list[list[int]] = [[] for _ in range(n)]
    for f, t in zip(net.branches.f.tolist(), net.branches.t.tolist(), strict=True):
        if f != t:
            adj[f].append(t)
            adj[t].append(f)
    for a in adj:
        a.sort(key=lambda j: int(net.buses.ids[j]))  # a stable drawing: by bus number
    parent = [-2] * n  # -2: not reached yet, -1: a root
    depth = [0] * n
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for start in [*np.atleast_1d(net.refs).tolist(), *range(n)]:
        if parent[start] != -2:
            continue
        parent[start] = -1
        roots.append(start)
        queue = deque([start])
        while queue:
            i = queue.popleft()
            for j in adj[i]:
                if parent[j] == -2:
                    parent[j], depth[j] = i, depth[i] + 1
                    children[i].append(j)
                    queue.append(j)
    x = [0.0] * n
    next_leaf = 0.0
    for root in roots:
        stack = [(root, False)]  # post-order without recursion (deep feeders)
        while stack:
            i, done = stack.pop()
            if not children[i]:
                x[i], next_leaf = next_leaf, next_leaf + 1
            elif done:
                x[i] = (x[children[i][0]] + x[children[i][-1]]) / 2
            else:
                stack.append((i, True))
                stack.extend((c, False) for c in reversed(children[i]))
        next_leaf += 1  # a gap between islands
    ids = net.buses.ids
    return [Placed(int(ids[i]), x[i], depth[i],
                   None if parent[i] < 0 else int(ids[parent[i]])) for i in range(n)]
