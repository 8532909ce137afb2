"""A stand-in for System 1 until the GP exists: seeds from ground truth plus Gaussian noise.

It subscribes `ground_truth` and publishes, for every scan stamp, a `PoseSeed` whose mean is the
true pose displaced by noise of `sigma_xy_m` (x, y), `sigma_z_m` and `sigma_yaw_rad`, with the
matching diagonal covariance. The noise is a function of (seed, stamp) only, so an in-process run
draws exactly the seeds a bus run publishes. For the demo and for the filter's tests ("fixed
seeds from ground truth plus 10 m noise"); never part of the real pipeline.

python -m services.demo.gt_seeder --world-id ID [--sigma-xy 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common import topics
from common.bus import Bus, Received, add_bus_arguments, bus_config_from_args
from common.cli_support import run_main
from common.errors import DecodeError
from common.geometry import euler_to_matrix, matrix_to_quat
from common.messages import PoseSeed, PoseStamped


@dataclass(frozen=True)
class NoisyGroundTruth:
    world_id: str
    sigma_xy_m: float = 10.0
    sigma_z_m: float = 0.5
    sigma_yaw_rad: float = 0.3
    seed: int = 0

    def seed_for(self, stamp_ns: int, T_map_base: np.ndarray) -> PoseSeed:
        rng = np.random.default_rng([self.seed, stamp_ns])
        d = rng.normal(0.0, [self.sigma_xy_m, self.sigma_xy_m, self.sigma_z_m])
        dyaw = rng.normal(0.0, self.sigma_yaw_rad)
        R = euler_to_matrix(0.0, 0.0, dyaw) @ T_map_base[:3, :3]
        return PoseSeed(stamp_ns=stamp_ns, source_stamp_ns=stamp_ns, position=T_map_base[:3, 3] + d,
                        position_cov=np.diag([self.sigma_xy_m**2, self.sigma_xy_m**2, self.sigma_z_m**2]),
                        quaternion=matrix_to_quat(R), orientation_cov=np.diag([0.0225, 0.0225, 0.25]),
                        world_id=self.world_id, latency_ms=0.0)


def _main(argv: Sequence[str] | None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.demo.gt_seeder", description=__doc__)
    p.add_argument("--world-id", required=True, help="the map's world_id (the filter ignores other worlds)")
    p.add_argument("--sigma-xy", type=float, default=10.0, metavar="M")
    p.add_argument("--seed", type=int, default=0)
    add_bus_arguments(p)
    args = p.parse_args(argv)
    seeder = NoisyGroundTruth(args.world_id, sigma_xy_m=args.sigma_xy, seed=args.seed)
    with Bus("gt_seeder", bus_config_from_args(args)) as bus:
        pub = bus.publisher(bus.key(topics.GP_SEED))

        def on_gt(rec: Received) -> None:
            try:
                gt = PoseStamped.decode(rec.payload)
            except DecodeError:
                bus.stats.count_bad()
                return
            pub.publish(seeder.seed_for(gt.stamp_ns, gt.T_map_base.matrix()))

        bus.subscribe(bus.key(topics.GROUND_TRUTH), capacity=0, on_sample=on_gt)
        print(f"gt_seeder: ground_truth -> gp/seed with {args.sigma_xy} m noise ({bus.endpoints()})", flush=True)
        while not bus.wait(0.2):
            pass
        print(bus.stats.summary("gt_seeder"), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
