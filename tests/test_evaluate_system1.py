"""Table I and Fig. 4 figures (services.evaluate.system1) against slow, obvious per-frame references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.geometry import euler_to_matrix, make_transform, matrix_to_quat
from services.evaluate.system1 import BIN_EDGES, frame_errors, table1, table1_markdown


def random_problem(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    T = np.stack([make_transform(euler_to_matrix(*rng.normal(0, [0.05, 0.05, 2.0])), rng.uniform(-300, 300, 3))
                  for _ in range(n)])
    pos = T[:, :3, 3] + rng.standard_cauchy((n, 3)).clip(-50, 50)  # heavy tails, as System 1 has
    R_err = np.stack([euler_to_matrix(*rng.normal(0, 0.05, 3)) for _ in range(n)])
    quat = matrix_to_quat(T[:, :3, :3] @ R_err) * rng.uniform(0.5, 2.0, (n, 1))  # not normalised on purpose
    var = rng.exponential(8.0, (n, 3))
    sessions = rng.choice(["2012-02-12", "2012-04-29", "2012-05-11"], n)
    return pos, quat, T, sessions, var


def test_frame_errors_equal_a_per_frame_reference() -> None:
    pos, quat, T, _, _ = random_problem(200, 0)
    trans, rot = frame_errors(pos, quat, T)
    for i in range(len(T)):
        assert trans[i] == pytest.approx(math.dist(pos[i], T[i, :3, 3]), abs=1e-9)
        q = quat[i] / np.linalg.norm(quat[i])
        x, y, z, w = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        cos = (np.trace(R.T @ T[i, :3, :3]) - 1) / 2
        assert rot[i] == pytest.approx(math.degrees(math.acos(min(1.0, max(-1.0, cos)))), abs=1e-6)


def test_table1_per_session_overall_and_bins_equal_a_slow_reference() -> None:
    pos, quat, T, sessions, var = random_problem(500, 1)
    doc = table1(pos, quat, T, sessions, var)
    trans, rot = frame_errors(pos, quat, T)
    for d in set(sessions):
        rows = [i for i in range(len(T)) if sessions[i] == d]
        s = doc["sessions"][d]
        assert s["frames"] == len(rows)
        assert s["median_trans_m"] == pytest.approx(float(np.median([trans[i] for i in rows])))
        assert s["mean_rot_deg"] == pytest.approx(sum(rot[i] for i in rows) / len(rows))
        assert s["within_5m"] == pytest.approx(sum(trans[i] < 5.0 for i in rows) / len(rows))
    assert doc["overall"]["frames"] == 500
    assert sum(b["frames"] for b in doc["bins"]) == 500 and len(doc["bins"]) == 11
    for b, lo, hi in zip(doc["bins"], BIN_EDGES[:-1], BIN_EDGES[1:], strict=True):
        inside = [i for i in range(500) if lo <= math.sqrt(sum(v * v for v in var[i])) < hi]
        assert b["frames"] == len(inside)
        if inside:
            assert b["median_trans_m"] == pytest.approx(float(np.median([trans[i] for i in inside])))
    md = table1_markdown(doc, paper={"median_trans_m": 2.18, "median_rot_deg": 3.65, "mean_trans_m": 16.55,
                                     "mean_rot_deg": 9.99})
    assert "| overall | 500 |" in md and "paper (NCLT)" in md and ">= 50" in md


def test_latent_quartiles_equal_a_slow_reference() -> None:
    pos, quat, T, sessions, var = random_problem(403, 3)
    latent = var * np.random.default_rng(4).uniform(0.1, 1.0, size=var.shape)
    doc = table1(pos, quat, T, sessions, var, latent)
    trans, _ = frame_errors(pos, quat, T)
    mag = [math.sqrt(sum(v * v for v in row)) for row in latent]
    ranked = sorted(range(403), key=lambda i: mag[i])
    sizes = [101, 101, 101, 100]  # numpy's array_split: the first parts take the remainder
    start = 0
    assert [q["frames"] for q in doc["latent_quartiles"]] == sizes
    for q, n in zip(doc["latent_quartiles"], sizes, strict=True):
        rows = ranked[start:start + n]
        start += n
        assert q["lo_m2"] == pytest.approx(mag[rows[0]]) and q["hi_m2"] == pytest.approx(mag[rows[-1]])
        assert q["median_trans_m"] == pytest.approx(float(np.median([trans[i] for i in rows])))
        assert q["within_5m"] == pytest.approx(sum(trans[i] < 5.0 for i in rows) / n)
    assert "Fig. 4 by rank" in table1_markdown(doc)
    assert table1(pos, quat, T, sessions, var)["latent_quartiles"] == []


def test_perfect_predictions_score_zero_and_mismatched_inputs_are_refused() -> None:
    _, _, T, sessions, var = random_problem(20, 2)
    doc = table1(T[:, :3, 3], matrix_to_quat(T[:, :3, :3]), T, sessions, var)
    assert doc["overall"]["median_trans_m"] == pytest.approx(0.0, abs=1e-9)
    assert doc["overall"]["mean_rot_deg"] == pytest.approx(0.0, abs=1e-4)
    assert doc["overall"]["within_5m"] == 1.0
    with pytest.raises(ValueError, match="session per frame"):
        table1(T[:, :3, 3], matrix_to_quat(T[:, :3, :3]), T, sessions[:5])
