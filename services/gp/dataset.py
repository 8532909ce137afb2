"""(BEV, pose) training frames from NCLT sessions, real or simulated, with a disk cache (DESIGN §7 gp).

Each session's scans go through the bev service's own `BevAccumulator` (the k newest scans
superimposed in the current base_link by odometry: the very images `hyloc bev` publishes), paired with
the ground-truth T_map_base at the scan's stamp. A session's frames are cached as one .npz (uint8
images) named by a key over the renderer config, the world_id, the date and the frame stride, so a
change of any of them renders afresh and an unchanged one loads in a second.

`PairDataset` serves training pairs (anchor, partner k in [1, max_pair_gap] frames apart in the same
session), each randomly cropped and turned with the matching pose change. Its randomness is a pure
function of (seed, stage, epoch, index): any process of a DDP run, and a resumed run, draws the same
augmentations for the same frame.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from common.errors import DatasetError
from common.geometry import matrix_to_quat
from services.gp.augment import crop_rotate, moved_pose, random_view

CACHE_VERSION = 1


@dataclass
class FrameSet:
    """N frames: images (N, S, S) u8 BEVs at res_m m/px, T_map_base (N, 4, 4) f8 ground truth,
    stamps_ns (N,) i8, session (N,) index into `dates`, index (N,) the scan's index in its session."""

    images: NDArray[np.uint8]
    T_map_base: NDArray[np.float64]
    stamps_ns: NDArray[np.int64]
    session: NDArray[np.int64]
    index: NDArray[np.int64]
    dates: list[str]
    res_m: float

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def subset(self, idx: NDArray[np.int64]) -> FrameSet:
        return FrameSet(self.images[idx], self.T_map_base[idx], self.stamps_ns[idx], self.session[idx],
                        self.index[idx], self.dates, self.res_m)

    @staticmethod
    def concat(parts: Sequence[FrameSet]) -> FrameSet:
        if not parts:
            raise DatasetError("no frames: every session was empty")
        dates = [d for p in parts for d in p.dates]
        offsets = np.cumsum([0] + [len(p.dates) for p in parts[:-1]])
        return FrameSet(np.concatenate([p.images for p in parts]), np.concatenate([p.T_map_base for p in parts]),
                        np.concatenate([p.stamps_ns for p in parts]),
                        np.concatenate([p.session + o for p, o in zip(parts, offsets, strict=True)]),
                        np.concatenate([p.index for p in parts]), dates, parts[0].res_m)


def split_train_val(frames: FrameSet, val_every: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Every val_every-th frame of each session (from the (val_every // 2)-th) is held out for validation."""
    pos = np.zeros(len(frames), np.int64)
    for s in np.unique(frames.session):
        m = frames.session == s
        pos[m] = np.arange(int(m.sum()))
    val = (pos % val_every) == (val_every // 2)
    return np.flatnonzero(~val), np.flatnonzero(val)


def centre_crop(images: NDArray[np.uint8], crop_px: int) -> NDArray[np.uint8]:
    """(N, S, S) -> (N, crop, crop) around the robot: the inference view (S - crop must be even)."""
    s = images.shape[-1]
    if (s - crop_px) % 2 or crop_px > s:
        raise DatasetError(f"crop of {crop_px} px cannot be centred in a {s} px BEV (expected S - crop even >= 0)")
    a = (s - crop_px) // 2
    out: NDArray[np.uint8] = images[..., a:a + crop_px, a:a + crop_px]
    return out


def pose_targets(T: NDArray[np.float64]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(N, 4, 4) T_map_base -> positions (N, 3) and xyzw quaternions (N, 4), float32."""
    return T[:, :3, 3].astype(np.float32), matrix_to_quat(T[:, :3, :3]).reshape(-1, 4).astype(np.float32)


class PairDataset(Dataset[tuple[torch.Tensor, ...]]):
    """Training pairs over frames[train_idx]: item i = (img_a, p_a, q_a, img_b, p_b, q_b), augmented.

    Images (1, crop, crop) u8; p (3,) f4 metres in map; q (4,) f4 xyzw. The partner of frame i is the
    training frame k in [1, max_gap] positions before it in the same session (after it at a session's
    start; the frame itself in a session of one frame).
    """

    def __init__(self, frames: FrameSet, train_idx: NDArray[np.int64], crop_px: int, max_gap: int,
                 max_rotation_rad: float, seed: int, reverse_probability: float = 0.0) -> None:
        self.frames, self.idx = frames, np.asarray(train_idx, np.int64)
        self.crop_px, self.max_gap, self.max_rot, self.seed = crop_px, max_gap, max_rotation_rad, seed
        self.reverse_p = reverse_probability
        self.sess = frames.session[self.idx]
        self.stage, self.epoch = 1, 0

    def set_epoch(self, stage: int, epoch: int) -> None:
        self.stage, self.epoch = stage, epoch

    def __len__(self) -> int:
        return int(self.idx.shape[0])

    def _partner(self, i: int, rng: np.random.Generator) -> int:
        k = int(rng.integers(1, self.max_gap + 1))
        for j in (i - k, i + k):
            if 0 <= j < len(self.idx) and self.sess[j] == self.sess[i]:
                return j
        return i

    def _view(self, j: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f = int(self.idx[j])
        img = self.frames.images[f]
        offset, angle = random_view(rng, img.shape[0], self.crop_px, self.frames.res_m, self.max_rot,
                                    self.reverse_p)
        crop = crop_rotate(img, self.frames.res_m, self.crop_px, offset, angle)
        T = moved_pose(self.frames.T_map_base[f], offset, angle)
        p, q = pose_targets(T[None])
        return torch.from_numpy(crop[None]), torch.from_numpy(p[0]), torch.from_numpy(q[0])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        rng = np.random.default_rng([self.seed, self.stage, self.epoch, i])
        j = self._partner(i, rng)
        return (*self._view(i, rng), *self._view(j, rng))


# --------------------------------------------------------------------------------- building from NCLT


def cache_key(bev_cfg_json: str, world: str, date: str, stride: int) -> str:
    blob = json.dumps({"v": CACHE_VERSION, "bev": json.loads(bev_cfg_json), "world_id": world, "date": date,
                       "stride": stride}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _render_session(root: Path, date: str, bev_cfg: object, stride: int,
                    progress: Callable[[int], None] | None) -> FrameSet:
    from common.rosbag_session import open_session
    from services.bev.core import BevAccumulator  # the one renderer (DESIGN §2: training may import cores)

    session = open_session(root, date)  # an NCLT root or a bag root
    acc = BevAccumulator(bev_cfg)  # type: ignore[arg-type]
    keep = list(range(0, len(session), stride))
    keep_set = set(keep)
    images = np.zeros((len(keep), acc.cfg.pixels, acc.cfg.pixels), np.uint8)
    n = 0
    for scan in session.iter_scans():
        res = acc.update(scan.stamp_ns, scan.points_base, scan.T_odom_base)
        if scan.index in keep_set:
            images[n] = res.image
            n += 1
        if progress is not None:
            progress(1)
    idx = np.asarray(keep, np.int64)
    return FrameSet(images, session.T_map_base[idx], session.stamps_ns[idx], np.zeros(len(keep), np.int64),
                    idx, [date], float(acc.cfg.resolution_m))


def load_session_frames(root: Path, date: str, bev_cfg: object, world: str, stride: int, cache_dir: Path | None,
                        progress: Callable[[int], None] | None = None) -> FrameSet:
    """One session's frames, from the cache when its key matches, else rendered (and cached)."""
    cfg_json = bev_cfg.model_dump_json()  # type: ignore[attr-defined]
    path = None
    if cache_dir is not None:
        path = cache_dir / f"{date}-{cache_key(cfg_json, world, date, stride)}.npz"
        if path.is_file():
            try:
                with np.load(path) as z:
                    return FrameSet(z["images"], z["T_map_base"], z["stamps_ns"], np.zeros(len(z["index"]), np.int64),
                                    z["index"], [date], float(z["res_m"]))
            except (OSError, KeyError, ValueError):
                pass  # a broken cache entry is rendered again and replaced
    fs = _render_session(root, date, bev_cfg, stride, progress)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
        np.savez_compressed(tmp, images=fs.images, T_map_base=fs.T_map_base, stamps_ns=fs.stamps_ns, index=fs.index,
                            res_m=np.float64(fs.res_m), bev_config=np.array(cfg_json))
        os.replace(tmp, path)
    return fs


def build_frames(root: str | os.PathLike[str], dates: Sequence[str], bev_cfg: object, world: str, stride: int = 1,
                 cache_dir: str | os.PathLike[str] | None = None, progress: bool = False) -> FrameSet:
    """Frames of `dates` under NCLT root `root`, in date order (DatasetError naming what is missing)."""
    r = Path(root)
    bar = None
    if progress:
        from common.progress import progress_bar
        bar = progress_bar(desc="BEV frames", unit="scan")
    parts = [load_session_frames(r, d, bev_cfg, world, stride, Path(cache_dir) if cache_dir else None,
                                 bar.update if bar is not None else None) for d in dates]
    if bar is not None:
        bar.close()
    return FrameSet.concat(parts)
