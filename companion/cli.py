"""The one CLI, `swarm-companion`, with subcommands.

Each subcommand lives in its own module, registered in COMMANDS below. A command module
defines ``configure(parser)`` (add its arguments) and ``run(args) -> int`` (do the work,
return the exit status). Command modules import nothing heavy at module level (torch,
cv2, pymavlink...), so `swarm-companion --help` stays instant: heavy imports go in run().

Bad input raises companion.errors.UsageError: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from companion.errors import MissionError, UsageError
from geo.errors import GeoError

# (command, target) -> (module, one-line help). A target of None means a plain command.
COMMANDS: dict[tuple[str, str | None], tuple[str, str]] = {
    ("eval", "coverage"): ("companion.commands.eval_coverage", "Monte Carlo evaluation of coverage policies"),
    ("sim", None): ("sitl_harness.cmd_sim", "fly a whole simulated swarm mission (the default job)"),
    ("run", None): ("companion.commands.run", "run the companion service of one drone"),
    ("mission", None): ("companion.commands.mission", "operator: mission start <file> | abort | status"),
    ("plot", None): ("companion.commands.plot", "plot an episode (paper Fig. 2) or completion vs bounds"),
    ("mission-file", None): ("companion.commands.mission_file", "check a mission file, inline it, export routes to QGroundControl"),
    ("train", "detector"): ("companion.commands.train_detector", "train the building detector on generated sequences"),
    ("train", "dan"): ("companion.commands.train_dan", "train the Deep Affinity Network tracker head"),
    ("eval", "perception"): ("companion.commands.eval_perception", "MOT evaluation: detector + DAN tracker vs SORT"),
    ("train", "policy"): ("companion.commands.train_policy", "train the Double-DQN coverage policy (paper IV-C)"),
    ("reproduce", None): ("companion.commands.reproduce", "regenerate the paper's Fig. 3 and Fig. 4 into docs/figures"),
    ("harness", "autopilots"): ("sitl_harness.cmd_autopilots", "run N mock ArduCopters (MAVLink 2, UDP+TCP) until Ctrl-C"),
    ("link", None): ("companion.commands.link", "connect to an autopilot and show its telemetry and link counters"),
    ("harness", "scene"): ("sitl_harness.cmd_scene", "draw a synthetic disaster scene (PNG + ground-truth JSON)"),
    ("harness", "sequence"): ("sitl_harness.cmd_sequence", "write flown camera sequences as MOT-challenge folders"),
    ("harness", "camera"): ("sitl_harness.cmd_camera", "serve a simulated drone camera as MJPEG over HTTP until Ctrl-C"),
}

# `swarm-companion eval ...` means `eval coverage ...` unless a target is named.
DEFAULT_TARGET: dict[str, str] = {"eval": "coverage"}

_GROUP_HELP = {
    "eval": "evaluate coverage policies or the perception pipeline",
    "train": "train the coverage policy or the perception models",
    "harness": "run parts of the simulation harness standalone",
    "mission": "operator commands over the bus: start, abort, status",
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[tuple[str, str | None], object]]:
    parser = argparse.ArgumentParser(
        prog="swarm-companion",
        description="Autonomy companion for UAV swarms (DDQN coverage, DAN tracking, MAVLink, MQTT).",
    )
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR (default INFO)")
    parser.add_argument("--log-format", choices=["text", "json"], default="text")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    groups: dict[str, argparse._SubParsersAction] = {}
    modules: dict[tuple[str, str | None], object] = {}
    for (cmd, target), (modname, help_) in COMMANDS.items():
        module = importlib.import_module(modname)
        if target is None:
            p = sub.add_parser(cmd, help=help_, description=help_)
        else:
            if cmd not in groups:
                g = sub.add_parser(cmd, help=_GROUP_HELP.get(cmd, cmd))
                groups[cmd] = g.add_subparsers(dest="target", metavar="TARGET")
                groups[cmd].required = True
            p = groups[cmd].add_parser(target, help=help_, description=help_)
        module.configure(p)
        p.set_defaults(_key=(cmd, target))
        modules[(cmd, target)] = module
    return parser, modules


def _with_default_target(argv: list[str]) -> list[str]:
    targets = {t for (c, t) in COMMANDS if t is not None}
    for i, tok in enumerate(argv):
        if tok.startswith("-"):
            continue
        if tok in DEFAULT_TARGET:
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            if nxt is None or nxt not in targets and nxt not in ("-h", "--help"):
                return argv[: i + 1] + [DEFAULT_TARGET[tok]] + argv[i + 1 :]
        return argv
    return argv


def main(argv: list[str] | None = None) -> int:
    from companion.logs import setup_logging

    argv = _with_default_target(list(sys.argv[1:] if argv is None else argv))
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_level, args.log_format)
    module = modules[args._key]
    try:
        return int(module.run(args) or 0)
    except UsageError as exc:
        print(f"swarm-companion: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except GeoError as exc:  # a bad area, mission file or camera: the user's input
        print(f"swarm-companion: error: {exc}", file=sys.stderr)
        return 2
    except MissionError as exc:
        print(f"swarm-companion: mission failed: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        logging.getLogger("companion").warning("interrupted")
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
