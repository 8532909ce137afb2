"""Record the committed regression recording through the real services.

    python -m tests.support.make_regression        # rewrites recordings/regression/tiny_pose.mcap

The tiny simulated world (tests.mcl_fixtures, deterministic) is replayed for a few seconds under
--lockstep through `hyloc mcl --init pose`; the recording keeps the inputs (lidar/points, odom,
ground_truth) and the outputs (mcl/pose). tests/integration/test_regression.py replays the inputs
through a fresh `hyloc mcl` and compares its poses with the recorded ones. Re-run this after an
intentional change of the filter, and say so in the commit.
"""

from __future__ import annotations

import json
import signal
import sys
import tempfile
import time
from pathlib import Path

from common.geometry import matrix_to_euler
from common.nclt import NcltSession
from tests.mcl_fixtures import SIM_TEST, make_tiny_sim
from tests.support.procs import REPO, free_port, hyloc, router

OUT = REPO / "recordings" / "regression" / "tiny_pose.mcap"
SIDECAR = OUT.with_suffix(".json")
SESSION = SIM_TEST[0]
END_S = 4.0
RNG_SEED = 3
KEYS = ["hyloc/*/lidar/points", "hyloc/*/odom", "hyloc/*/ground_truth", "hyloc/*/mcl/pose"]


def start_pose(root: Path) -> list[float]:
    T = NcltSession.open(root, SESSION).T_map_base[0]
    return [*T[:3, 3].tolist(), float(matrix_to_euler(T[:3, :3])[2])]


def main() -> int:
    base = Path(tempfile.gettempdir()) / "hyloc_regression_tiny_sim"
    tiny = make_tiny_sim(base)
    pose = start_pose(tiny.root)
    port = free_port()
    r = router(port)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    rec = hyloc("record", "-o", str(OUT), "--keys", *KEYS, port=port)
    mcl = hyloc("mcl", "--map", str(tiny.map_path), "--init", "pose", "--seed", str(RNG_SEED),
                "--pose", ",".join(repr(v) for v in pose), port=port)
    try:
        rec.wait_for("recorder: recording")
        mcl.wait_for("mcl: init", timeout=120)
        rep = hyloc("replay", "nclt", "--data", str(tiny.root), "--session", SESSION, "--end", str(END_S),
                    "--lockstep", "--no-progress", port=port)
        if rep.wait(300) != 0:
            print(rep.output(), file=sys.stderr)
            return 1
        time.sleep(0.5)
        mcl.stop(signal.SIGINT)
        rec.stop(signal.SIGINT)
    finally:
        mcl.kill()
        rec.kill()
        r.stop()
    SIDECAR.write_text(json.dumps({"session": SESSION, "end_s": END_S, "rng_seed": RNG_SEED, "pose": pose,
                                   "sim": "tests.mcl_fixtures.make_tiny_sim"}, indent=2) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e6:.2f} MB) and {SIDECAR}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
