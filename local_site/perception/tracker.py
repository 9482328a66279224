"""Stable object ids across frames (seed 003 4.3: detections associated to tracks).

Per label, detections are matched to the existing tracks by least total distance within
``gate_m`` (Hungarian assignment, scipy-free: OpenCV has none, so a small exact search
over the few objects of one colour, greedy beyond ``exact_limit``). A matched track is the
mean of its detections since the object last moved (fused over the frames, issue 19: a
running mean, each detection weighing at least ``smoothing``), with the spread of those
detections (``std_m``, the measured uncertainty planning grows the object by); a detection
farther than ``jump_m`` from the track (the object was lifted, pushed) restarts the mean
there. An unmatched detection starts a new track with the next id; a track missed
``max_misses`` frames in a row is dropped. Frozen tracks (the object is being carried)
keep their position and are neither matched nor dropped.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from local_site.perception.detector import Detection


@dataclass
class Track:
    id: int
    label: str
    position_in_world_m: np.ndarray
    hits: int = 1
    misses: int = 0
    frozen: bool = False
    yaw_rad: float = 0.0
    fused: int = 1  # detections in the mean since the object last moved
    var_xy_m2: float = 0.0  # their spread about the mean, x and y summed

    @property
    def std_m(self) -> float:
        return float(np.sqrt(self.var_xy_m2 / 2.0))

    def fold(self, detection: np.ndarray, *, min_weight: float, jump_m: float) -> None:
        """Fold one detection into the running mean and spread (Welford), or restart there."""
        d = np.asarray(detection, float)
        if np.linalg.norm(d - self.position_in_world_m) > jump_m:
            self.position_in_world_m, self.fused, self.var_xy_m2 = d.copy(), 1, 0.0
            return
        self.fused += 1
        w = max(min_weight, 1.0 / self.fused)
        delta = d - self.position_in_world_m
        self.position_in_world_m = self.position_in_world_m + w * delta
        self.var_xy_m2 = (1 - w) * (self.var_xy_m2 + w * float(delta[:2] @ delta[:2]))


@dataclass
class Tracker:
    gate_m: float = 0.08
    smoothing: float = 0.05  # least weight of a new detection (the mean spans ~20 frames at most)
    jump_m: float = 0.012  # a detection this far from its track: the object moved, the mean restarts
    max_misses: int = 30
    exact_limit: int = 6
    tracks: dict[int, Track] = field(default_factory=dict)
    _next_id: int = 1

    def update(self, detections: Sequence[Detection]) -> list[Track]:
        """Fold one frame's detections in; returns the live tracks, by id."""
        by_label: dict[str, list[Detection]] = {}
        for d in detections:
            by_label.setdefault(d.label, []).append(d)
        matched: set[int] = set()
        for label, dets in by_label.items():
            tracks = [t for t in self.tracks.values() if t.label == label and not t.frozen]
            pairs = self._assign(tracks, dets)
            for ti, di in pairs:
                t, d = tracks[ti], dets[di]
                t.fold(d.position_in_world_m, min_weight=self.smoothing, jump_m=self.jump_m)
                t.hits, t.misses, t.yaw_rad = t.hits + 1, 0, d.yaw_rad
                matched.add(t.id)
            used = {di for _, di in pairs}
            for di, d in enumerate(dets):
                if di not in used:
                    track = Track(self._next_id, label, np.array(d.position_in_world_m, float), yaw_rad=d.yaw_rad)
                    self.tracks[track.id] = track
                    matched.add(track.id)
                    self._next_id += 1
        for t in list(self.tracks.values()):
            if t.id not in matched and not t.frozen:
                t.misses += 1
                if t.misses > self.max_misses:
                    del self.tracks[t.id]
        return [self.tracks[k] for k in sorted(self.tracks)]

    def freeze(self, track_id: int, frozen: bool = True) -> None:
        if track_id in self.tracks:
            self.tracks[track_id].frozen = frozen

    def _assign(self, tracks: list[Track], dets: list[Detection]) -> list[tuple[int, int]]:
        """(track index, detection index) pairs within the gate, least total distance."""
        if not tracks or not dets:
            return []
        cost = np.linalg.norm(
            np.array([t.position_in_world_m for t in tracks])[:, None, :2]
            - np.array([d.position_in_world_m for d in dets])[None, :, :2],
            axis=2,
        )
        if len(tracks) <= self.exact_limit and len(dets) <= self.exact_limit:
            best: tuple[int, float, list[tuple[int, int]]] = (0, 0.0, [])
            small, large = (tracks, dets) if len(tracks) <= len(dets) else (dets, tracks)
            for perm in itertools.permutations(range(len(large)), len(small)):
                pairs = [(i, j) if small is tracks else (j, i) for i, j in enumerate(perm)]
                pairs = [(ti, di) for ti, di in pairs if cost[ti, di] <= self.gate_m]
                total = sum(cost[ti, di] for ti, di in pairs)
                if len(pairs) > best[0] or (len(pairs) == best[0] and total < best[1]):
                    best = (len(pairs), total, pairs)
            return best[2]
        pairs, used_t, used_d = [], set(), set()
        for flat in np.argsort(cost, axis=None):
            ti, di = np.unravel_index(flat, cost.shape)
            if cost[ti, di] > self.gate_m:
                break
            if ti not in used_t and di not in used_d:
                pairs.append((int(ti), int(di)))
                used_t.add(ti)
                used_d.add(di)
        return pairs
