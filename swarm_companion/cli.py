"""The one CLI, `swarm-companion`, with subcommands.

Each subcommand lives in its own module under swarm_companion/commands/, registered in
COMMANDS below. A command module defines ``configure(parser)`` (add its arguments) and
``run(args) -> int`` (do the work, return the exit status). Only the module of the command
being run is imported, so `swarm-companion --help` is instant and `swarm-companion run`
on a drone loads what a drone needs, not the simulator or the training code.

Each layer raises its own error types for bad input (geo.GeoError, world.WorldError,
models.ModelError, companion ConfigError, sitl_harness HarnessError, this package's
UsageError); this is the one place that turns them into one line and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# (command, target) -> (module, one-line help). A target of None means a plain command.
COMMANDS: dict[tuple[str, str | None], tuple[str, str]] = {
    ("eval", "coverage"): (
        "swarm_companion.commands.eval_coverage",
        "Monte Carlo evaluation of coverage policies",
    ),
    ("sim", None): (
        "swarm_companion.commands.sim",
        "fly a whole simulated swarm mission (the default job)",
    ),
    ("run", None): ("swarm_companion.commands.run", "run the companion service of one drone"),
    ("mission", None): (
        "swarm_companion.commands.mission",
        "operator: mission start <file> | abort | status",
    ),
    ("operator", None): (
        "swarm_companion.commands.operator",
        "operator: the swarm on a live map in the browser (--web), or a finished run (--replay)",
    ),
    ("plot", None): (
        "swarm_companion.commands.plot",
        "plot an episode (paper Fig. 2) or completion vs bounds",
    ),
    ("mission-file", None): (
        "swarm_companion.commands.mission_file",
        "check a mission file, inline it, export routes to QGroundControl",
    ),
    ("train", "detector"): (
        "swarm_companion.commands.train_detector",
        "train the building detector on generated sequences",
    ),
    ("train", "dan"): (
        "swarm_companion.commands.train_dan",
        "train the Deep Affinity Network tracker head",
    ),
    ("eval", "perception"): (
        "swarm_companion.commands.eval_perception",
        "MOT evaluation: detector + DAN tracker vs SORT",
    ),
    ("eval", "detector"): (
        "swarm_companion.commands.eval_detector",
        "score the building detector on labelled images (IoU 0.5, centre-in-polygon, damaged recall/precision, overlay)",
    ),
    ("train", "policy"): (
        "swarm_companion.commands.train_policy",
        "train the Double-DQN coverage policy (paper IV-C)",
    ),
    ("reproduce", None): (
        "swarm_companion.commands.reproduce",
        "regenerate the paper's Fig. 3 and Fig. 4 into docs/figures",
    ),
    ("harness", "autopilots"): (
        "swarm_companion.commands.harness_autopilots",
        "run N mock ArduCopters (MAVLink 2, UDP+TCP) until Ctrl-C",
    ),
    ("link", None): (
        "swarm_companion.commands.link",
        "connect to an autopilot and show its telemetry and link counters",
    ),
    ("harness", "scene"): (
        "swarm_companion.commands.harness_scene",
        "draw a synthetic disaster scene (PNG + ground-truth JSON)",
    ),
    ("harness", "sequence"): (
        "swarm_companion.commands.harness_sequence",
        "write flown camera sequences as MOT-challenge folders",
    ),
    ("harness", "camera"): (
        "swarm_companion.commands.harness_camera",
        "serve a simulated drone camera as MJPEG over HTTP until Ctrl-C",
    ),
}

# Optional dependencies (pyproject.toml extras): the drone's install has none of them.
OPTIONAL: dict[str, str] = {
    "amqtt": "sim",
    "matplotlib": "sim",
    "mavsdk": "mavsdk",
    "motmetrics": "eval",
    "gymnasium": "rl",
    "pettingzoo": "rl",
}

# `swarm-companion eval ...` means `eval coverage ...` unless a target is named.
DEFAULT_TARGET: dict[str, str] = {"eval": "coverage"}

_GROUP_HELP = {
    "eval": "evaluate coverage policies or the perception pipeline",
    "train": "train the coverage policy or the perception models",
    "harness": "run parts of the simulation harness standalone",
    "mission": "operator commands over the bus: start, abort, status",
}


def build_parser(
    only: tuple[str, str | None] | None = None,
) -> tuple[argparse.ArgumentParser, dict[tuple[str, str | None], object]]:
    """The parser; the command modules are imported and configured only for ``only``
    (every command when None). The others are listed with their one-line help."""
    parser = argparse.ArgumentParser(
        prog="swarm-companion",
        description="Autonomy companion for UAV swarms (DDQN coverage, DAN tracking, MAVLink, MQTT).",
    )
    parser.add_argument(
        "--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR (default INFO)"
    )
    parser.add_argument("--log-format", choices=["text", "json"], default="text")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    groups: dict[str, argparse._SubParsersAction] = {}
    modules: dict[tuple[str, str | None], object] = {}
    for key, (modname, help_) in COMMANDS.items():
        cmd, target = key
        if target is None:
            p = sub.add_parser(cmd, help=help_, description=help_)
        else:
            if cmd not in groups:
                g = sub.add_parser(cmd, help=_GROUP_HELP.get(cmd, cmd))
                groups[cmd] = g.add_subparsers(dest="target", metavar="TARGET")
                groups[cmd].required = True
            p = groups[cmd].add_parser(target, help=help_, description=help_)
        p.set_defaults(_key=key)
        if only is None or key == only:
            module = importlib.import_module(modname)
            module.configure(p)
            modules[key] = module
    return parser, modules


def _selected(argv: list[str]) -> tuple[str, str | None] | None:
    """The (command, target) that ``argv`` names, if any, without importing anything."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--log-level")
    pre.add_argument("--log-format")
    try:
        _, rest = pre.parse_known_args(argv)
    except SystemExit:
        return None
    words = [w for w in rest if not w.startswith("-")][:2]
    for n in (2, 1):
        key = (words[0], words[1] if n == 2 and len(words) > 1 else None) if words else None
        if key in COMMANDS:
            return key
    return None


def _input_error(exc: BaseException) -> bool:
    """True for the layers' bad-input errors (each layer's module is loaded if it raised)."""
    from companion.errors import ConfigError
    from geo.errors import GeoError
    from models.errors import ModelError
    from sitl_harness.errors import HarnessError
    from swarm_companion.errors import UsageError
    from world.errors import WorldError

    return isinstance(
        exc, (UsageError, ConfigError, GeoError, WorldError, ModelError, HarnessError)
    )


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
    parser, modules = build_parser(_selected(argv) or ("", None))
    args = parser.parse_args(argv)
    setup_logging(args.log_level, args.log_format)
    module = modules[args._key]
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        logging.getLogger("companion").warning("interrupted")
        return 130
    except BrokenPipeError:
        return 0
    except ModuleNotFoundError as exc:
        extra = OPTIONAL.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise
        print(
            f"swarm-companion: error: this command needs {exc.name}, an optional dependency: "
            f"pip install 'swarm-companion[{extra}]'",
            file=sys.stderr,
        )
        return 1
    except Exception as exc:
        from companion.errors import MissionError

        if isinstance(exc, MissionError):
            print(f"swarm-companion: mission failed: {exc}", file=sys.stderr)
            return exc.exit_code
        if not _input_error(exc):
            raise
        print(f"swarm-companion: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
