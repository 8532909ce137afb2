"""Key expressions (DESIGN §4): the only place key strings are written.

Every data key lives under `hyloc/<robot>/`. Liveliness tokens live under the verbatim chunk
`hyloc/@alive/<robot>/<service>`: a `@` chunk matches only itself, so `hyloc/**` (what the recorder
subscribes to) never picks up liveliness.
"""

from __future__ import annotations

import re

from common.errors import ConfigError

ROOT = "hyloc"
DEFAULT_ROBOT = "robot0"
ALL_KEYS = f"{ROOT}/**"

LIDAR_POINTS = "lidar/points"
ODOM = "odom"
GROUND_TRUTH = "ground_truth"
BEV = "bev"
GP_SEED = "gp/seed"
MCL_POSE = "mcl/pose"
MCL_PARTICLES = "mcl/particles"
TF_MAP_ODOM = "tf/map_odom"
REPLAY_STATUS = "replay/status"
MCL_RESET = "mcl/reset"

#: suffix -> the schema published on it (queryables excluded)
SCHEMA_OF: dict[str, str] = {
    LIDAR_POINTS: "PointCloud", ODOM: "Odometry", GROUND_TRUTH: "PoseStamped", BEV: "BevImage",
    GP_SEED: "PoseSeed", MCL_POSE: "PoseEstimate", MCL_PARTICLES: "ParticleSet",
    TF_MAP_ODOM: "Transform", REPLAY_STATUS: "ReplayStatus",
}

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_name(name: str, what: str) -> str:
    """A robot or service name must be one plain key chunk (no '/', '*', '@', '$', '?', '#')."""
    if not _NAME.match(name):
        raise ConfigError(f"{what}: expected letters, digits, '_' or '-', found {name!r}")
    return name


def prefix(robot: str = DEFAULT_ROBOT) -> str:
    return f"{ROOT}/{check_name(robot, 'robot')}"


def key(suffix: str, robot: str = DEFAULT_ROBOT) -> str:
    """`key(LIDAR_POINTS)` -> `hyloc/robot0/lidar/points`."""
    return f"{prefix(robot)}/{suffix}"


def suffix_of(full_key: str) -> tuple[str, str] | None:
    """`hyloc/robot0/lidar/points` -> ("robot0", "lidar/points"); None for keys outside hyloc/<robot>/."""
    parts = full_key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or parts[1].startswith("@"):
        return None
    return parts[1], parts[2]


def alive_key(service: str, robot: str = DEFAULT_ROBOT) -> str:
    """Liveliness token of a service: `hyloc/@alive/<robot>/<service>`."""
    return f"{ROOT}/@alive/{check_name(robot, 'robot')}/{check_name(service, 'service')}"


ALIVE_ALL = f"{ROOT}/@alive/**"
INFO_ALL = f"{ROOT}/@info/**"


def info_key(service: str, robot: str = DEFAULT_ROBOT) -> str:
    """Queryable of a service's self-description (keys it publishes and subscribes, counters):
    `hyloc/@info/<robot>/<service>`."""
    return f"{ROOT}/@info/{check_name(robot, 'robot')}/{check_name(service, 'service')}"


def parse_alive_key(k: str) -> tuple[str, str] | None:
    """`hyloc/@alive/robot0/mcl` -> ("robot0", "mcl")."""
    parts = k.split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[1] != "@alive":
        return None
    return parts[2], parts[3]


def key_matches(expr: str, k: str) -> bool:
    """Does key expression `expr` match the concrete key `k`? `*` is one chunk, `**` any number
    (zero included); other chunks match literally. (The subset of Zenoh's rules replay filters need.)"""
    return _match(expr.split("/"), k.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    head = e[0]
    if head == "**":  # any number of chunks, but never a verbatim '@' chunk (Zenoh)
        for i in range(len(k) + 1):
            if _match(e[1:], k[i:]):
                return True
            if i < len(k) and k[i].startswith("@"):
                return False
        return False
    if not k:
        return False
    if head == "*":
        return not k[0].startswith("@") and _match(e[1:], k[1:])
    return head == k[0] and _match(e[1:], k[1:])
