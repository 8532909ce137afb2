"""Shipping containers stacked on the slots of a container yard, and how the stacks change.

Slots lie on a regular grid (blocks of rows x bays between the aisles, services/sim/yard.py);
every container of a length class has the same dimensions. The world fixes a base layout (how
many containers stand on each slot); each session moves some of them: a share of containers is
taken off the top of their stacks and as many (plus or minus a small net change) are put on top
of others, drawn from a stream keyed on (world seed, session date). What a session sees depends
on its date only, not on which other sessions are simulated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.sim.meshes import Kind, Mesh, boxes

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
#: Purpose key of the per-session stream (the world seed and the date complete it).
_SESSION_STREAM = 0xC0A7


@dataclass
class ContainerStacks:
    """S slots, up to K containers each (REP-103 `map` frame, metres).

    xy (S, 2) slot centres; yaw (S,) rad (the container's long axis); length (S,) m; z0 (S,) ground
    under the slot; base (S,) containers on the slot in the base layout; paint (S, K) reflectivity
    of the container at each tier; offset (S, K, 2) m and turn (S, K) rad: how far from the slot's
    centre a container was set down (a few centimetres); block (S,) index of the block.
    """

    seed: int
    width: float
    height: float
    xy: F64
    yaw: F64
    length: F64
    z0: F64
    base: I64
    paint: F64
    offset: F64
    turn: F64
    block: I64
    moved_share: float
    net_change_share: float

    @property
    def max_tiers(self) -> int:
        return int(self.paint.shape[1])

    def session_state(self, date_key: int) -> tuple[I64, F64]:
        """Containers per slot (S,) on a date and the paint (S, K) of each tier (a container put
        down that day has its own paint)."""
        rng = np.random.default_rng([self.seed, _SESSION_STREAM, date_key])
        K = self.max_tiers
        tiers = self.base.copy()
        n = int(tiers.sum())
        net = rng.uniform(-self.net_change_share, self.net_change_share)
        fresh_paint = rng.uniform(40.0, 200.0, self.paint.shape)  # always drawn: streams stay aligned
        n_take = min(round(n * (self.moved_share + max(-net, 0.0))), n)
        # Take containers off: any of the n standing containers, each at most once (so a stack loses
        # at most what it holds; the chosen ones are re-counted from the top).
        owner = np.repeat(np.arange(len(tiers)), tiers)
        taken = rng.choice(n, n_take, replace=False) if n_take else np.zeros(0, np.int64)
        tiers -= np.bincount(owner[taken], minlength=len(tiers))
        # Put containers on top of stacks with room: any free tier position, each at most once.
        room = K - tiers
        free = np.repeat(np.arange(len(tiers)), room)
        n_put = min(round(n * (self.moved_share + max(net, 0.0))), len(free))
        put = rng.choice(len(free), n_put, replace=False) if n_put else np.zeros(0, np.int64)
        before = tiers.copy()
        tiers += np.bincount(free[put], minlength=len(tiers))
        k = np.arange(K)[None, :]
        new = (k >= before[:, None]) & (k < tiers[:, None])
        return tiers, np.where(new, fresh_paint, self.paint)

    def mesh(self, tiers: I64, paint: F64) -> Mesh:
        """The containers standing: one box per container, stacked from the slot's ground."""
        s, k = np.nonzero(np.arange(self.max_tiers)[None, :] < tiers[:, None])
        if len(s) == 0:
            return Mesh.empty()
        size = np.c_[self.length[s], np.full(len(s), self.width), np.full(len(s), self.height)]
        return boxes(self.xy[s] + self.offset[s, k], self.yaw[s] + self.turn[s, k], size,
                     self.z0[s] + k * self.height, Kind.CONTAINER, paint[s, k])

    def session_mesh(self, date_key: int) -> Mesh:
        return self.mesh(*self.session_state(date_key))
