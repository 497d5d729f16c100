"""A graph of coordinate frames joined by transforms.

Add edges ``ᵃT_b`` (each with a note of where it came from: a calibration, a
configuration, a user) and ask for any ``ᵃT_c``; the graph finds the path,
inverting edges where needed. Where two paths join the same frames, the
loop-closure error of the cycle is a number worth looking at:
:meth:`FrameGraph.check_consistency` reports it.

Examples
--------
>>> g = FrameGraph()
>>> g.add(Transform2D.from_xytheta(10, 0, 90, target="stage", source="camera"))
>>> g.add(Transform2D.from_scale(0.01, target="camera", source="pixel"), provenance="optics")
>>> g.get("pixel", "stage").target
'pixel'
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from calib.errors import DisconnectedFramesError, FrameError, UnknownFrameError
from calib.transform import Transform2D, compose

__all__ = ["FrameGraph", "Edge", "LoopClosure"]


@dataclass(frozen=True)
class Edge:
    """One stored transform ``target_T_source`` and where it came from."""

    transform: Transform2D
    provenance: str


@dataclass(frozen=True)
class LoopClosure:
    """How far a cycle of transforms is from the identity.

    Attributes
    ----------
    cycle : tuple of str
        The frames of the cycle, starting and ending at the same frame.
    translation : float
        Largest displacement of the probe points (target units of the first frame).
    rotation_deg : float
        Rotation of the cycle transform, degrees.
    scale_error : float
        ``|λ - 1|`` of the cycle transform.
    """

    cycle: tuple[str, ...]
    translation: float
    rotation_deg: float
    scale_error: float


class FrameGraph:
    """Frames (nodes) joined by transforms (edges), queried by frame names."""

    def __init__(self) -> None:
        self._edges: dict[tuple[str, str], Edge] = {}  # (target, source) -> edge
        self._adj: dict[str, set[str]] = {}

    # ---------------------------------------------------------------- building
    def add(
        self, transform: Transform2D, *, provenance: str = "user", replace: bool = False
    ) -> None:
        """Add the edge ``transform.target_T_transform.source``.

        Parameters
        ----------
        transform : Transform2D
            The transform; its frame names name the nodes.
        provenance : str
            Who supplied it (e.g. ``"calibration.json 2026-12-13"``, ``"config"``).
        replace : bool
            Replace an existing edge between the same two frames (either direction).

        Raises
        ------
        FrameError
            An edge between these frames exists and ``replace`` is false, or the
            transform maps a frame to itself.
        """
        a, b = transform.target, transform.source
        if a == b:
            raise FrameError(f"an edge must join two different frames, got {a}_T_{b}")
        existing = self._edges.get((a, b)) or self._edges.get((b, a))
        if existing is not None:
            if not replace:
                raise FrameError(
                    f"frames {a!r} and {b!r} are already joined (by "
                    f"{existing.transform.target}_T_{existing.transform.source}, from "
                    f"{existing.provenance}); pass replace=True to replace it"
                )
            self._edges.pop((a, b), None)
            self._edges.pop((b, a), None)
        self._edges[(a, b)] = Edge(transform, provenance)
        self._adj.setdefault(a, set()).add(b)
        self._adj.setdefault(b, set()).add(a)

    def remove(self, target: str, source: str) -> None:
        """Remove the edge joining two frames (stored in either direction)."""
        if self._edges.pop((target, source), None) is None and (
            self._edges.pop((source, target), None) is None
        ):
            raise FrameError(f"no edge joins {target!r} and {source!r}")
        self._adj[target].discard(source)
        self._adj[source].discard(target)

    # ---------------------------------------------------------------- queries
    @property
    def frames(self) -> list[str]:
        """All frame names, sorted."""
        return sorted(self._adj)

    @property
    def edges(self) -> list[Edge]:
        """All stored edges, as added."""
        return list(self._edges.values())

    def _check_known(self, frame: str) -> None:
        if frame not in self._adj:
            known = ", ".join(self.frames) or "none"
            raise UnknownFrameError(f"unknown frame {frame!r} (known frames: {known})")

    def _step(self, a: str, b: str) -> Transform2D:
        """The transform ``a_T_b`` of one edge, inverting it when stored the other way."""
        edge = self._edges.get((a, b))
        if edge is not None:
            return edge.transform
        return self._edges[(b, a)].transform.inverse()

    def path(self, target: str, source: str) -> list[str]:
        """The frames of the shortest path from ``target`` to ``source`` (inclusive)."""
        self._check_known(target)
        self._check_known(source)
        prev: dict[str, str | None] = {target: None}
        queue = deque([target])
        while queue:
            node = queue.popleft()
            if node == source:
                break
            for nxt in sorted(self._adj[node]):
                if nxt not in prev:
                    prev[nxt] = node
                    queue.append(nxt)
        if source not in prev:
            raise DisconnectedFramesError(
                f"no chain of transforms joins {target!r} and {source!r}: "
                f"{target!r} reaches {sorted(prev)}"
            )
        out = [source]
        while (p := prev[out[-1]]) is not None:
            out.append(p)
        return out[::-1]

    def get(self, target: str, source: str) -> Transform2D:
        """The transform ``target_T_source``, composed along the shortest path.

        Raises
        ------
        UnknownFrameError
            Either frame was never added.
        DisconnectedFramesError
            No path joins the two frames.
        """
        nodes = self.path(target, source)
        if len(nodes) == 1:
            return Transform2D.identity(target)
        return compose(self._step(a, b) for a, b in zip(nodes, nodes[1:], strict=False))

    def __contains__(self, frame: object) -> bool:
        return frame in self._adj

    def provenance(self, target: str, source: str) -> str:
        """Where the direct edge between two frames came from."""
        edge = self._edges.get((target, source)) or self._edges.get((source, target))
        if edge is None:
            raise FrameError(f"no edge joins {target!r} and {source!r}")
        return edge.provenance

    # ---------------------------------------------------------------- consistency
    def check_consistency(self, probe: np.ndarray | None = None) -> list[LoopClosure]:
        """Loop-closure errors of every independent cycle in the graph.

        A spanning tree is grown from each component; each edge outside the tree
        closes one cycle, whose composed transform should be the identity.

        Parameters
        ----------
        probe : ndarray, shape (N, 2), optional
            Points (in the cycle's first frame) at which the displacement is
            measured; defaults to the origin and the unit square corners.

        Returns
        -------
        list of LoopClosure
            One per independent cycle; empty for a tree.
        """
        pts = (
            np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
            if probe is None
            else np.asarray(probe, dtype=float)
        )
        parent: dict[str, str | None] = {}
        order: list[str] = []
        for root in self.frames:
            if root in parent:
                continue
            parent[root] = None
            queue = deque([root])
            while queue:
                node = queue.popleft()
                order.append(node)
                for nxt in sorted(self._adj[node]):
                    if nxt not in parent:
                        parent[nxt] = node
                        queue.append(nxt)

        def to_root(n: str) -> list[str]:
            chain = [n]
            while (p := parent[chain[-1]]) is not None:
                chain.append(p)
            return chain

        out: list[LoopClosure] = []
        for a, b in self._edges:
            if parent.get(a) == b or parent.get(b) == a:
                continue  # tree edge
            ca, cb = to_root(a), to_root(b)
            common = next(n for n in ca if n in cb)
            # cycle a -> ... -> common -> ... -> b -> a
            up = ca[: ca.index(common) + 1]
            down = cb[: cb.index(common)][::-1]
            cycle = [*up, *down, a]
            t = compose(self._step(p, q) for p, q in zip(cycle, cycle[1:], strict=False))
            disp = float(np.max(np.linalg.norm(t.apply(pts) - pts, axis=1)))
            out.append(
                LoopClosure(
                    cycle=tuple(cycle),
                    translation=disp,
                    rotation_deg=math.degrees(t.theta),
                    scale_error=abs(t.scale - 1.0),
                )
            )
        return out

    def __repr__(self) -> str:
        return f"FrameGraph(frames={self.frames}, edges={len(self._edges)})"
