"""compose.yaml stays valid and every hyloc container runs a command line the CLI accepts.

Each hyloc service's `command` (the arguments of the image's `hyloc` entrypoint) is run here as
`hyloc <command> --dump-config` under the container's environment: the CLI parses the whole line with the
command's real argparse and config models and prints the effective configuration, so a renamed command, a
misspelt flag or a bad value fails here, not in a container. `docker-compose config -q` validates the file
itself where the binary is installed.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml  # PyYAML: in the dev extra through evo

from services.cli import COMMANDS

REPO = Path(__file__).resolve().parents[1]
HYLOC_IMAGE = "hyloc:latest"


def compose() -> dict[str, Any]:
    doc = yaml.safe_load((REPO / "compose.yaml").read_text())  # safe_load resolves the x-hyloc anchor merges
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), "compose.yaml: no services map"
    return doc


def hyloc_services() -> dict[str, dict[str, Any]]:
    return {name: svc for name, svc in compose()["services"].items() if svc.get("image") == HYLOC_IMAGE}


def dump_config(argv: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    full_env = {**os.environ, **{k: str(v) for k, v in env.items()}}
    return subprocess.run([sys.executable, "-m", "services.cli", *argv, "--dump-config"], cwd=REPO, env=full_env,
                          capture_output=True, text=True, timeout=120)


def test_compose_file_validates() -> None:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (v1) not installed; scripts/setup.sh installs it when run as root")
    r = subprocess.run([exe, "-f", str(REPO / "compose.yaml"), "config", "-q"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr


def test_the_pipeline_services_are_all_there() -> None:
    svcs = compose()["services"]
    assert "zenohd" in svcs
    commands = {name: svc["command"][:2] for name, svc in hyloc_services().items()}
    assert commands == {"recorder": ["record", "-o"], "replayer": ["replay", "nclt"], "status": ["status", "--watch"],
                        "mcl": ["mcl", "--map"], "bev": ["bev"], "gp": ["gp", "serve"]}
    for svc in hyloc_services().values():
        assert svc["environment"]["HYLOC_CONNECT"] == "tcp/zenohd:7447" and svc["depends_on"] == ["zenohd"]


@pytest.mark.parametrize("name", sorted(hyloc_services()))
def test_service_command_parses_in_the_cli(name: str) -> None:
    svc = hyloc_services()[name]
    argv = svc["command"]
    assert isinstance(argv, list) and all(isinstance(a, str) for a in argv), f"{name}: command must be a list"
    assert argv[0] in COMMANDS, f"compose.yaml service {name} runs {argv[0]!r}, not a hyloc command"
    r = dump_config(argv, svc.get("environment", {}))
    assert r.returncode == 0, f"compose.yaml service {name}: hyloc {' '.join(argv)} is refused:\n{r.stderr}"
    cfg = json.loads(r.stdout)
    assert cfg["bus"]["connect"] == ["tcp/zenohd:7447"]  # the container's environment reached the bus config
    # every path the command names is taken by the config (not silently ignored) and lies in a mounted volume
    mounts = [v.split(":")[1] for v in svc.get("volumes", [])]
    for a in argv:
        if a.startswith("/"):
            assert f'"{a}"' in r.stdout, f"{name}: {a} is not in the effective config:\n{r.stdout}"
            assert any(a.startswith(m + "/") for m in mounts), f"{name}: {a} is outside the volumes {mounts}"


def test_a_bad_command_line_is_caught_by_the_same_check() -> None:
    env = {"HYLOC_CONNECT": "tcp/zenohd:7447"}
    assert dump_config(["gp", "serve", "--modle", "/data/gp.pt"], env).returncode != 0
    assert dump_config(["mcl", "--map", "/data/ndt_map.npz", "--init", "gpp"], env).returncode != 0


def test_localisation_profile_runs_the_whole_chain_on_one_map() -> None:
    # mcl --init gp waits for gp/seed: the profile that starts it must start bev and gp serve too
    svcs = hyloc_services()
    prof = {n: s for n, s in svcs.items() if "localisation" in s.get("profiles", [])}
    assert {"bev", "gp", "mcl"} <= set(prof)
    mcl, gp = prof["mcl"]["command"], prof["gp"]["command"]
    assert mcl[mcl.index("--init") + 1] == "gp"
    # gp serve refuses a model of another world than its --map: the same map as the filter's
    assert gp[gp.index("--map") + 1] == mcl[mcl.index("--map") + 1]
