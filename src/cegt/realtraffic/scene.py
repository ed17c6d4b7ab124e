"""A CommonRoad lanelet network mapped onto the engine's multi-lane road (docs/real-traffic.md).

The road's longitudinal coordinate s is the arc length along one reference centre line: the
longest chain of successor lanelets (ties: the rightmost). A point is mapped to (s, d) by its
nearest foot on that polyline: s the arc length to the foot, d the signed lateral offset (left
positive). Chains of successor lanelets are the lanes; each lane's offset is the median d of its
centre vertices, and lanes are numbered 0, 1, ... from the rightmost offset (lanes beside each
other by left/right adjacency have offsets about one lane width apart; chains at the same
offset, one after the other, are one lane). The lane width is the median lanelet width.

What is refused, in one line naming it: an intersection, a lanelet with several successors or
predecessors (a fork or a join), a neighbour running the other way (opposite traffic), a chain
heading against the reference, a closed loop, a network without lanelets. Lanes that begin or
end (on-ramps, slip roads) are accepted: the engine's lanes run the road's whole length (limits
in docs/real-traffic.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .extra import SceneError


@dataclass(frozen=True)
class Road:
    """The mapping of one lanelet network: the reference polyline and the lanes' offsets."""

    reference: np.ndarray  # (k + 1, 2) m, the reference centre line, driving direction
    arc: np.ndarray  # (k + 1,) m, arc length at each vertex (arc[0] = 0)
    offsets: np.ndarray  # (lanes,) m, each lane's lateral offset from the reference, rightmost first
    lane_width: float  # m, median lanelet width
    lanes_of: dict[int, int]  # lanelet id -> lane
    reference_ids: tuple[int, ...]  # lanelet ids of the reference chain

    @property
    def n_lanes(self) -> int:
        return len(self.offsets)

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, d, heading of the road) of points (m, 2): each point's nearest foot on the
        reference (segments extended at both ends, so points before or after it get s < 0 or
        s > length)."""
        return project(self.reference, self.arc, np.asarray(points, dtype=float).reshape(-1, 2))

    def lane(self, d: np.ndarray) -> np.ndarray:
        """The lane whose offset is nearest to each lateral offset d."""
        return np.abs(np.asarray(d)[..., None] - self.offsets).argmin(axis=-1).astype(np.int64)

    def lateral(self, y: np.ndarray, engine_width: float) -> np.ndarray:
        """The offset d of an engine lateral position y (lane k's centre is k * engine_width):
        lane offsets interpolated in between (a lane change), extended linearly beyond."""
        k = np.asarray(y, dtype=float) / engine_width
        lanes = np.arange(self.n_lanes)
        if self.n_lanes == 1:
            return self.offsets[0] + k * engine_width
        inside = np.interp(k, lanes, self.offsets)
        low = self.offsets[0] + (k - 0) * (self.offsets[1] - self.offsets[0])
        high = self.offsets[-1] + (k - lanes[-1]) * (self.offsets[-1] - self.offsets[-2])
        return np.where(k < 0, low, np.where(k > lanes[-1], high, inside))

    def world(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (m, 2) and road headings at arc length s and offset d (the inverse of
        `project` wherever the foot lies inside a segment)."""
        s = np.asarray(s, dtype=float).reshape(-1)
        d = np.asarray(d, dtype=float).reshape(-1)
        seg = np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, len(self.arc) - 2)
        a, b = self.reference[seg], self.reference[seg + 1]
        length = self.arc[seg + 1] - self.arc[seg]
        u = (b - a) / length[:, None]
        normal = np.stack([-u[:, 1], u[:, 0]], axis=1)
        foot = a + u * (s - self.arc[seg])[:, None]
        return foot + normal * d[:, None], np.arctan2(u[:, 1], u[:, 0])


def project(reference: np.ndarray, arc: np.ndarray, points: np.ndarray):
    """(s, d, heading) of each point on the polyline `reference` (module docstring)."""
    a, b = reference[:-1], reference[1:]
    seg_len = arc[1:] - arc[:-1]
    u = (b - a) / seg_len[:, None]  # (k, 2) unit directions
    rel = points[:, None, :] - a[None, :, :]  # (m, k, 2)
    t = np.einsum("mkj,kj->mk", rel, u)
    k = len(seg_len)
    lo = np.where(np.arange(k) == 0, -np.inf, 0.0)  # the first segment extends backwards,
    hi = np.where(np.arange(k) == k - 1, np.inf, seg_len)  # the last one forwards
    tc = np.clip(t, lo, hi)
    foot = a[None] + tc[..., None] * u[None]
    dist = np.linalg.norm(points[:, None, :] - foot, axis=2)
    best = dist.argmin(axis=1)
    rows = np.arange(len(points))
    tb = tc[rows, best]
    ub = u[best]
    rb = rel[rows, best]
    d = ub[:, 0] * rb[:, 1] - ub[:, 1] * rb[:, 0]
    return arc[best] + tb, d, np.arctan2(ub[:, 1], ub[:, 0])


def _polyline(points: np.ndarray) -> np.ndarray:
    """The vertices without repeats (zero-length segments)."""
    points = np.asarray(points, dtype=float)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
    return points[keep]


def _arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _width(lanelet) -> float:
    left, right = np.asarray(lanelet.left_vertices), np.asarray(lanelet.right_vertices)
    if len(left) == len(right):
        return float(np.median(np.linalg.norm(left - right, axis=1)))
    centre = np.asarray(lanelet.center_vertices)
    _, d, _ = project(_polyline(right), _arc(_polyline(right)), centre)
    return float(2 * np.median(np.abs(d)))


def _chains(lanelets: dict, where: str) -> list[list[int]]:
    """The successor chains of the network (start lanelets: no predecessor inside it)."""
    for lid, lanelet in lanelets.items():
        succ = [s for s in lanelet.successor if s in lanelets]
        pred = [p for p in lanelet.predecessor if p in lanelets]
        if len(succ) > 1:
            raise SceneError(f"{where}: not a highway road: lanelet {lid} forks into "
                             f"{', '.join(map(str, succ))} (a junction or exit)")
        if len(pred) > 1:
            raise SceneError(f"{where}: not a highway road: lanelets {', '.join(map(str, pred))} "
                             f"join into lanelet {lid} (a junction)")
        for side in ("left", "right"):
            other = getattr(lanelet, f"adj_{side}")
            same = getattr(lanelet, f"adj_{side}_same_direction")
            if other is not None and other in lanelets and same is False:
                raise SceneError(f"{where}: not a one-directional road: lanelet {lid}'s {side} "
                                 f"neighbour {other} runs the other way (opposite traffic)")
    starts = [lid for lid, ll in lanelets.items()
              if not [p for p in ll.predecessor if p in lanelets]]
    chains, seen = [], set()
    for lid in starts:
        chain = [lid]
        while True:
            nxt = [s for s in lanelets[chain[-1]].successor if s in lanelets]
            if not nxt or nxt[0] in seen or nxt[0] in chain:
                break
            chain.append(nxt[0])
        seen.update(chain)
        chains.append(chain)
    loose = sorted(set(lanelets) - seen)
    if loose:
        raise SceneError(f"{where}: not a highway road: lanelets {', '.join(map(str, loose[:5]))} "
                         "form a closed loop")
    return chains


def map_network(network, where: str) -> Road:
    """The Road of a CommonRoad LaneletNetwork, or SceneError naming what was found."""
    lanelets = {ll.lanelet_id: ll for ll in network.lanelets}
    if not lanelets:
        raise SceneError(f"{where}: the lanelet network is empty (no road)")
    intersections = list(getattr(network, "intersections", []) or [])
    if intersections:
        raise SceneError(f"{where}: not a highway road: {len(intersections)} intersection(s) "
                         f"(e.g. id {intersections[0].intersection_id}); only one-directional "
                         "multi-lane roads are supported")
    chains = _chains(lanelets, where)
    lines = [_polyline(np.concatenate([np.asarray(lanelets[i].center_vertices) for i in chain]))
             for chain in chains]
    lengths = [_arc(line)[-1] for line in lines]
    # The reference: the longest chain; among chains within 1 % of it, the rightmost.
    longest = max(lengths)
    candidates = [k for k, length in enumerate(lengths) if length >= 0.99 * longest]
    ref = lines[candidates[0]]
    arc = _arc(ref)
    if len(candidates) > 1:
        sides = [np.median(project(ref, arc, lines[k])[1]) for k in candidates]
        pick = candidates[int(np.argmin(sides))]
        ref, arc = lines[pick], _arc(lines[pick])
    else:
        pick = candidates[0]
    if arc[-1] <= 0:
        raise SceneError(f"{where}: the reference lanelet chain has zero length")
    width = float(np.median([_width(ll) for ll in lanelets.values()]))
    offsets, headings = [], []
    for line in lines:
        _, d, road_heading = project(ref, arc, line)
        offsets.append(float(np.median(d)))
        direction = np.diff(line, axis=0)
        own = np.arctan2(direction[:, 1], direction[:, 0])
        turn = np.angle(np.exp(1j * (own - road_heading[:-1])))
        headings.append(float(np.median(np.abs(turn))))
    for k, turn in enumerate(headings):
        if turn > np.pi / 2:
            raise SceneError(f"{where}: not a one-directional road: lanelets "
                             f"{', '.join(map(str, chains[k]))} run against lanelet "
                             f"{chains[pick][0]} (opposite traffic)")
    # Chains at the same offset (within half a lane) are one lane, numbered from the rightmost.
    order = np.argsort(offsets, kind="stable")
    lane_of_chain, centres = {}, []
    for k in order:
        if centres and abs(offsets[k] - centres[-1][-1]) < 0.5 * width:
            centres[-1].append(offsets[k])
        else:
            centres.append([offsets[k]])
        lane_of_chain[k] = len(centres) - 1
    lanes_of = {lid: lane_of_chain[k] for k, chain in enumerate(chains) for lid in chain}
    return Road(reference=ref, arc=arc, offsets=np.array([np.mean(c) for c in centres]),
                lane_width=width, lanes_of=lanes_of, reference_ids=tuple(chains[pick]))
