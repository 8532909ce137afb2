"""Kidnapping in replay (DESIGN §6): the played sequence of a session that jumps ahead, pure.

Arrays in, arrays out: no bus, no files, no wall clock. `services/evaluate` imports it so an
in-process attempt sees exactly what `hyloc replay nclt --kidnap ...` publishes.

Terms. Source times are seconds from the session's first scan; stamps are integer ns.
- A jump (at_s, to_s) resolves on the scans to `before` (the last scan with t < at_s, the last one
  played before the jump) and `target` (the first scan with t >= to_s, the first one played after it).
  The scans before+1 .. target-1 are skipped; at least one must be.
- Segments: the played scans form contiguous runs of source scans. Segment k covers source time
  [begin_k, end_k): begin_k is its first scan's stamp, end_k the stamp of the scan the jump replaced
  (`before + 1`); the last segment ends at the last scan, inclusive.
- Output stamps: out = src - shift_k. shift_{k+1} = shift_k + (stamp[target] - stamp[before + 1]), so the
  target takes the stamp the replaced scan would have had: strictly increasing, and the interval across
  the jump is the normal scan period (stamp[before + 1] - stamp[before]).
- Odometry re-based per segment: T_odom_out = C_k · T_odom_src, C_0 = I and
  C_{k+1} = C_k · T_odom_src(before + 1) · T_odom_src(target)⁻¹, i.e. after the jump
  T_odom_out(t) = T_odom_out(replaced scan) · T_odom_src(target)⁻¹ · T_odom_src(t): across the jump the
  odometry moves by the step before → before + 1 (what the robot would have driven), and between later
  scans exactly as the source. Nothing but the scans tells a filter.
- Ground truth stays the true T_map_base of the scan played (evaluation only).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError
from common.geometry import invert_transform

IntArray = NDArray[np.int64]
F64Array = NDArray[np.float64]


@dataclass(frozen=True)
class Jump:
    """One kidnap on the scans: `before` = index of the last scan played before it, `target` = index of
    the first scan played after it (target >= before + 2)."""

    before: int
    target: int


def _rel_s(scan_stamps_ns: IntArray) -> F64Array:
    s = np.asarray(scan_stamps_ns, dtype=np.int64)
    if s.ndim != 1 or len(s) < 3 or np.any(np.diff(s) <= 0):
        raise ConfigError(f"--kidnap: expected a session of >= 3 strictly increasing scan stamps, found "
                          f"shape {s.shape}{' (not increasing)' if s.ndim == 1 and np.any(np.diff(s) <= 0) else ''}")
    return (s - s[0]) / 1e9


def resolve_jump(scan_stamps_ns: IntArray, at_s: float, to_s: float, flag: str = "--kidnap") -> Jump:
    """(at_s, to_s) in seconds from the first scan -> the Jump on the scans. ConfigError naming `flag`
    for a target not after the jump, a jump or target beyond the session, or a jump that skips no scan."""
    rel = _rel_s(scan_stamps_ns)
    what = f"{flag} {at_s:g}:{to_s:g}"
    if not to_s > at_s:
        raise ConfigError(f"{what}: the target ({to_s:g} s) must be after the jump ({at_s:g} s)")
    if not at_s > 0:
        raise ConfigError(f"{what}: the jump must come after the first scan (at > 0 s), found {at_s:g} s")
    if to_s > rel[-1]:
        raise ConfigError(f"{what}: the target is beyond the session (its last scan is at {rel[-1]:.3f} s)")
    before = int(np.searchsorted(rel, at_s, side="left")) - 1
    target = int(np.searchsorted(rel, to_s, side="left"))
    if target < before + 2:
        raise ConfigError(f"{what}: skips no scan (scans are {rel[before + 1] - rel[before]:.3f} s apart here)")
    return Jump(before, target)


def check_jumps(jumps: Sequence[Jump], n_scans: int, flag: str = "--kidnap") -> None:
    """ConfigError naming `flag` unless the jumps are in order and do not overlap: each jump comes after
    the previous target was played (before >= previous target)."""
    for a, b in itertools.pairwise(jumps):
        if b.before < a.target:
            raise ConfigError(f"{flag}: overlapping jumps: scan {a.before} -> {a.target}, then scan "
                              f"{b.before} -> {b.target} (a jump must come after the previous target)")
    for j in jumps:
        if not (j.before >= 0 and j.before + 2 <= j.target < n_scans):
            raise ConfigError(f"{flag}: jump scan {j.before} -> {j.target} outside the session's {n_scans} scans")


def plan_jumps(scan_stamps_ns: IntArray, *, at_to_s: Sequence[tuple[float, float]] = (),
               every_s: float | None = None, min_jump_s: float = 10.0,
               rng: np.random.Generator | None = None) -> tuple[Jump, ...]:
    """The jumps of a plan: explicit (at_s, to_s) pairs, and/or one every `every_s` seconds of play since
    the previous target (or the first scan), its target drawn uniformly (by `rng`) among the later scans
    at least `min_jump_s` after the jump point and before the next explicit jump. Deterministic given the
    rng's seed. ConfigError naming the flag for a bad plan (see resolve_jump, check_jumps)."""
    rel = _rel_s(scan_stamps_ns)
    n = len(rel)
    fixed = [resolve_jump(scan_stamps_ns, a, t) for a, t in sorted(at_to_s)]
    check_jumps(fixed, n)
    if every_s is None:
        return tuple(fixed)
    if not every_s > 0 or not min_jump_s >= 0:
        raise ConfigError(f"--kidnap-every {every_s:g} / --kidnap-min-jump {min_jump_s:g}: expected > 0 and >= 0")
    if rng is None:
        raise ConfigError("--kidnap-every: needs a random generator (--kidnap-seed)")
    out: list[Jump] = []
    pos = 0  # index of the scan the play is at: the first scan, or the previous target
    k = 0  # next explicit jump
    while True:
        at = rel[pos] + every_s
        nxt = fixed[k] if k < len(fixed) else None
        before = int(np.searchsorted(rel, at, side="left")) - 1
        if nxt is not None and nxt.before <= before:  # the explicit jump comes first
            out.append(nxt)
            pos, k = nxt.target, k + 1
            continue
        lo = max(before + 2, int(np.searchsorted(rel, at + min_jump_s, side="left")))
        hi = nxt.before + 1 if nxt is not None else n  # targets in [lo, hi): the next explicit jump is played
        if before >= n - 1 or lo >= hi:
            if nxt is None:
                break
            out.append(nxt)
            pos, k = nxt.target, k + 1
            continue
        target = int(rng.integers(lo, hi))
        out.append(Jump(before, target))
        pos = target
    check_jumps(out, n)
    return tuple(out)


@dataclass(frozen=True)
class PlayedSequence:
    """What a kidnapped replay plays, M scans in K = len(jumps) + 1 segments (see the module docstring).

    scan_index (M,) int64 source scan indices in play order; segment (M,) int64 the segment of each;
    stamp_ns (M,) int64 output stamps (strictly increasing); T_odom_base (M, 4, 4) re-based odometry
    (odom <- base_link); T_map_base (M, 4, 4) the source ground truth of each scan played (map <- base_link);
    begin_ns / end_ns (K,) source stamps of each segment's span [begin, end) (the last one inclusive);
    shift_ns (K,) subtracted from source stamps; C (K, 4, 4) the re-basing T_out = C_k · T_src.
    """

    scan_index: IntArray
    segment: IntArray
    stamp_ns: IntArray
    T_odom_base: F64Array
    T_map_base: F64Array
    jumps: tuple[Jump, ...]
    begin_ns: IntArray
    end_ns: IntArray
    shift_ns: IntArray
    C: F64Array
    source_first_ns: int

    def odometry(self, stamps_ns: IntArray, T_odom_base: F64Array) -> tuple[IntArray, IntArray, F64Array]:
        """Re-base and re-stamp an odometry track (e.g. the 100 Hz one): stamps_ns (N,) int64 source
        stamps, T_odom_base (N, 4, 4). Returns (index (L,) into the track of the samples played, in play
        order; their output stamps (L,); their re-based T_odom_base (L, 4, 4)). A sample is played when
        it lies in a segment's span."""
        o = np.asarray(stamps_ns, dtype=np.int64)
        K = len(self.begin_ns)
        idx: list[IntArray] = []
        seg: list[IntArray] = []
        for k in range(K):  # K is the number of jumps + 1: a short loop over vectorised masks
            upper = o <= self.end_ns[k] if k == K - 1 else o < self.end_ns[k]
            i = np.flatnonzero((o >= self.begin_ns[k]) & upper).astype(np.int64)
            idx.append(i)
            seg.append(np.full(len(i), k, dtype=np.int64))
        index, s = np.concatenate(idx), np.concatenate(seg)
        T = np.asarray(T_odom_base, dtype=np.float64)[index]
        return index, o[index] - self.shift_ns[s], self.C[s] @ T

    def events(self) -> list[dict[str, Any]]:
        """One replay/status event per jump: {"type": "kidnap", "stamp_ns": output stamp of the target,
        "from_s"/"to_s": source seconds (from the first scan) of the last scan before and of the target,
        "from_stamp_ns"/"to_stamp_ns": their source stamps, "skipped_s": sensor time skipped}."""
        out = []
        for k, j in enumerate(self.jumps):
            m = int(np.flatnonzero(self.segment == k + 1)[0])
            src_b, src_a = int(self.begin_ns[k + 1]), int(self.end_ns[k])  # the target, the scan it replaces
            from_ns = int(self.stamp_ns[m - 1] + self.shift_ns[k])
            out.append({"type": "kidnap", "stamp_ns": int(self.stamp_ns[m]),
                        "from_s": (from_ns - self.source_first_ns) / 1e9,
                        "to_s": (src_b - self.source_first_ns) / 1e9,
                        "from_stamp_ns": from_ns, "to_stamp_ns": src_b,
                        "skipped_s": (src_b - src_a) / 1e9, "from_index": j.before, "to_index": j.target})
        return out


def play_sequence(scan_stamps_ns: IntArray, T_odom_base: F64Array, T_map_base: F64Array,
                  jumps: Sequence[Jump] = ()) -> PlayedSequence:
    """The played sequence of a session's scans (stamps (N,) int64, T_odom_base and T_map_base (N, 4, 4)
    at the scan stamps) under `jumps` (plan_jumps). No jumps: the session as it is."""
    st = np.asarray(scan_stamps_ns, dtype=np.int64)
    n = len(st)
    jumps = tuple(jumps)
    check_jumps(jumps, n)
    To = np.asarray(T_odom_base, dtype=np.float64)
    starts = [0] + [j.target for j in jumps]
    stops = [j.before + 1 for j in jumps] + [n]  # exclusive scan index = the replaced scan
    K = len(starts)
    C = np.empty((K, 4, 4))
    C[0] = np.eye(4)
    shift = np.zeros(K, dtype=np.int64)
    for k, j in enumerate(jumps):
        r = j.before + 1
        C[k + 1] = C[k] @ To[r] @ invert_transform(To[j.target])
        shift[k + 1] = shift[k] + (st[j.target] - st[r])
    scan_index = np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in zip(starts, stops, strict=True)])
    segment = np.concatenate([np.full(b - a, k, dtype=np.int64)
                              for k, (a, b) in enumerate(zip(starts, stops, strict=True))])
    begin = st[starts]
    end = np.array([st[b] for b in stops[:-1]] + [st[-1]], dtype=np.int64)
    return PlayedSequence(
        scan_index=scan_index, segment=segment, stamp_ns=st[scan_index] - shift[segment],
        T_odom_base=C[segment] @ To[scan_index], T_map_base=np.asarray(T_map_base, dtype=np.float64)[scan_index],
        jumps=jumps, begin_ns=begin, end_ns=end, shift_ns=shift, C=C, source_first_ns=int(st[0]))


def kidnapped_sequence(scan_stamps_ns: IntArray, T_odom_base: F64Array, T_map_base: F64Array, *,
                       at_to_s: Sequence[tuple[float, float]] = (), every_s: float | None = None,
                       min_jump_s: float = 10.0, seed: int = 0) -> PlayedSequence:
    """What `hyloc replay nclt --kidnap ... --kidnap-every ... --kidnap-seed N` plays: plan_jumps with
    rng = numpy.random.default_rng(seed), then play_sequence. The evaluation calls this to see the same."""
    jumps = plan_jumps(scan_stamps_ns, at_to_s=at_to_s, every_s=every_s, min_jump_s=min_jump_s,
                       rng=np.random.default_rng(seed))
    return play_sequence(scan_stamps_ns, T_odom_base, T_map_base, jumps)
