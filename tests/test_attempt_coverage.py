"""bench/attempt_coverage.py: an attempt is covered when its window passes a training pose, near and aligned."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from bench.attempt_coverage import covered, read_outcomes


def test_covered_needs_a_training_pose_near_and_aligned() -> None:
    train_xy = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    train_yaw = np.zeros(3)  # driven along +x
    tree = cKDTree(train_xy)
    along = np.array([[9.0, 3.0], [30.0, 30.0]])
    assert covered(along, np.array([0.2, 0.0]), tree, train_yaw, 5.0, math.radians(30))
    # the same places driven the other way: near, not aligned (unless any heading counts)
    assert not covered(along, np.array([math.pi, math.pi]), tree, train_yaw, 5.0, math.radians(30))
    assert covered(along, np.array([math.pi, math.pi]), tree, train_yaw, 5.0, math.pi)
    # aligned across the +-pi seam: -179 deg against 179 deg is 2 deg
    assert covered(np.array([[0.0, 1.0]]), np.array([math.radians(-179)]), cKDTree(train_xy[:1]),
                   np.array([math.radians(179)]), 5.0, math.radians(5))
    assert not covered(np.array([[0.0, 6.0]]), np.zeros(1), tree, train_yaw, 5.0, math.pi)  # 6 m off


def test_reads_a_finished_run_and_a_journal(tmp_path: Path) -> None:
    o = {"index": 3, "session": "2012-02-12", "start": 10, "method": "gp", "success": True}
    (tmp_path / "attempts.jsonl").write_text(json.dumps(o) + "\n")
    journal = [json.dumps({"journal": 1, "fingerprint": "f"}), json.dumps({"task": 0, "spec": [3, "gp"], "outcome": o}),
               '{"task": 1, "spec": [4, "gp"], "outc']  # torn by the interruption
    (tmp_path / "attempts.partial.jsonl").write_text("\n".join(journal))
    assert read_outcomes(tmp_path / "attempts.jsonl") == [o] == read_outcomes(tmp_path / "attempts.partial.jsonl")
