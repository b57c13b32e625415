"""`swarm-companion run --config drone.toml`: the companion service of one drone."""

from __future__ import annotations

import argparse


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", help="service configuration (TOML); defaults suit the harness")
    p.add_argument("--mission", help="mission file (overrides [drone].mission)")
    p.add_argument("--drone-id", help="this drone's id (overrides [drone].id)")
    p.add_argument(
        "--exit-when-done",
        action="store_true",
        help="exit once the mission has ended and the vehicle has landed",
    )


def run(args: argparse.Namespace) -> int:
    import asyncio
    import dataclasses
    from pathlib import Path

    from companion.config import ServiceConfig, load_config, load_mission_for
    from companion.service import Companion

    cfg = load_config(args.config) if args.config else ServiceConfig()
    if (
        args.mission or args.drone_id
    ):  # checked by DroneSection's declaration like the file's values
        drone = dataclasses.replace(
            cfg.drone, **{k: v for k, v in (("mission", args.mission), ("id", args.drone_id)) if v}
        )
        cfg = dataclasses.replace(cfg, drone=drone, base_dir=cfg.base_dir if args.config else ".")
    mission = None
    if cfg.drone.mission:  # before anything starts: the check `mission-file check --config` makes
        path = (
            Path(args.mission) if args.mission else cfg.path(cfg.drone.mission)
        )  # --mission: from here
        mission = load_mission_for(cfg, path)
    return asyncio.run(Companion(cfg, mission=mission, exit_when_done=args.exit_when_done).run())
