"""A stand-in for System 1 until the GP exists: seeds from ground truth plus Gaussian noise.

It subscribes `ground_truth` and publishes, for every scan stamp, a `PoseSeed` whose mean is the
true pose displaced by noise of `sigma_xy_m` (x, y), `sigma_z_m` and `sigma_yaw_rad`, with the
matching diagonal covariance. The noise is a function of (seed, stamp) only, so an in-process run
draws exactly the seeds a bus run publishes. For the demo and for the filter's tests ("fixed
seeds from ground truth plus 10 m noise"); never part of the real pipeline.

python -m services.demo.gt_seeder --world-id ID [--sigma-xy 10] [--sigma-z 0.5] [--sigma-yaw 0.3] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from common import topics
from common.bus import Bus, Received, add_bus_arguments
from common.cli_support import add_common_arguments, maybe_dump, resolve_bus, resolve_config, run_main
from common.config import ServiceConfig
from common.errors import ConfigError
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


class GtSeederConfig(ServiceConfig):
    """`python -m services.demo.gt_seeder`: every flag, so --dump-config shows it and --config sets it."""

    world_id: str = Field("", description="the map's world_id (the filter ignores seeds of other worlds)")
    sigma_xy_m: float = Field(10.0, ge=0, description="noise of x and y (m, 1 sigma)")
    sigma_z_m: float = Field(0.5, ge=0, description="noise of z (m, 1 sigma)")
    sigma_yaw_rad: float = Field(0.3, ge=0, description="noise of yaw (rad, 1 sigma)")
    seed: int = Field(0, description="noise seed: the noise is a function of (seed, stamp) only")

    def seeder(self) -> NoisyGroundTruth:
        if not self.world_id:
            raise ConfigError("gt_seeder: world_id (--world-id ID, the map's) is required, found none")
        return NoisyGroundTruth(self.world_id, sigma_xy_m=self.sigma_xy_m, sigma_z_m=self.sigma_z_m,
                                sigma_yaw_rad=self.sigma_yaw_rad, seed=self.seed)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.demo.gt_seeder", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world-id", help="the map's world_id (the filter ignores other worlds)")
    p.add_argument("--sigma-xy", type=float, metavar="M", help="x, y noise in m (default 10)")
    p.add_argument("--sigma-z", type=float, metavar="M", help="z noise in m (default 0.5)")
    p.add_argument("--sigma-yaw", type=float, metavar="RAD", help="yaw noise in rad (default 0.3)")
    p.add_argument("--seed", type=int, help="noise seed (default 0)")
    add_bus_arguments(p)
    add_common_arguments(p)
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(GtSeederConfig, args, {"world_id": args.world_id, "sigma_xy_m": args.sigma_xy,
                                                "sigma_z_m": args.sigma_z, "sigma_yaw_rad": args.sigma_yaw,
                                                "seed": args.seed})
    bus_cfg = resolve_bus(args)
    if maybe_dump(cfg, args, bus_cfg):
        return 0
    seeder = cfg.seeder()
    with Bus("gt_seeder", bus_cfg) as bus:
        pub = bus.publisher(bus.key(topics.GP_SEED))

        def on_gt(gt: PoseStamped, rec: Received) -> None:
            pub.publish(seeder.seed_for(gt.stamp_ns, gt.T_map_base.matrix()))

        bus.subscribe_typed(bus.key(topics.GROUND_TRUTH), PoseStamped, on_gt)
        print(f"gt_seeder: ground_truth -> gp/seed with {cfg.sigma_xy_m} m noise ({bus.endpoints()})", flush=True)
        while not bus.wait(0.2):
            pass
        print(bus.stats.summary("gt_seeder"), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
