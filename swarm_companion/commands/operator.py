"""`swarm-companion operator --web`: the operator's live map in the browser (docs/operator.md)."""

from __future__ import annotations

import argparse

TOKEN_ENV = "SWARM_OPERATOR_TOKEN"


def add_web_options(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """The options `operator --web` and `sim --web` share (`prefix`: "web-" for the sim)."""
    p.add_argument(
        f"--{prefix}token",
        dest="web_token",
        default=None,
        help=f"token every request must carry (default ${TOKEN_ENV}); needed to listen beyond 127.0.0.1",
    )
    p.add_argument(
        f"--{prefix}control",
        dest="web_control",
        action="store_true",
        help="allow start and abort from the page (default: read-only)",
    )
    p.add_argument(
        f"--{prefix}tiles",
        dest="web_tiles",
        default="",
        metavar="URL",
        help="basemap tile URL template, e.g. http://127.0.0.1:8080/{z}/{x}/{y}.png (default: none, offline)",
    )


def configure(p: argparse.ArgumentParser) -> None:
    from swarm_companion.commands.mission import configure as mission_options

    p.add_argument("--web", action="store_true", help="serve the operator's web view")
    p.add_argument(
        "--listen",
        default="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="address to serve on (default 127.0.0.1:8765; any other host needs a token)",
    )
    add_web_options(p)
    p.add_argument("--mission", dest="mission_path", help="mission file to draw before any start")
    p.add_argument("--replay", metavar="RUN_DIR", help="replay a finished sim run (its folder)")
    p.add_argument("--rate", type=float, default=4.0, help="page updates per second (default 4)")
    bus = p.add_argument_group("bus (as for `mission`)")
    probe = argparse.ArgumentParser(add_help=False)
    mission_options(probe)
    for action in probe._actions:  # --config, --host, --port, --mission-id: one definition
        if action.dest in ("config", "host", "port", "mission_id"):
            bus._add_action(action)


def token_of(args: argparse.Namespace) -> str:
    import os

    return args.web_token if args.web_token is not None else os.environ.get(TOKEN_ENV, "")


def run(args: argparse.Namespace) -> int:
    import asyncio

    from geo.schema import Rule, check_args
    from swarm_companion.errors import UsageError
    from swarm_companion.web.server import WebServer, parse_listen

    if not args.web:
        raise UsageError("operator needs --web (the terminal view is `mission status --watch`)")
    check_args(args, {"rate": (float, Rule(ge=2.0, le=20.0))}, error=UsageError)
    host, port = parse_listen(args.listen)
    replay = mission = cfg = None
    if args.replay:
        from swarm_companion.web.replay import load_run

        replay = load_run(args.replay)
    else:
        from swarm_companion.commands.mission import bus_config

        cfg = bus_config(args)
        if args.mission_path:
            from geo.mission import load_mission

            mission = load_mission(args.mission_path, summary_k=cfg.summary_k)
    server = WebServer(
        host,
        port,
        token=token_of(args),
        control=args.web_control,
        tiles=args.web_tiles,
        replay=replay,
        rate_hz=args.rate,
    )

    async def main() -> int:
        await server.start()
        try:
            if cfg is not None:
                await server.attach(cfg, mission)
            what = "replay" if replay else "control enabled" if args.web_control else "read-only"
            print(f"operator view: {server.url} ({what}; Ctrl-C to stop)", flush=True)
            await asyncio.Event().wait()
        finally:
            await server.close()
        return 0

    return asyncio.run(main())


def serve_for_sim(listen: str, args: argparse.Namespace):
    """`sim --web`: a WebServer in its own thread, listening now (bad address, port in use:
    UsageError before anything flies), and the SimOptions.on_bus hook that attaches it to
    the sim's bus and mission. Returns (thread, hook); stop the thread after the run."""
    import logging

    from swarm_companion.web.server import WebServer, WebThread, parse_listen

    host, port = parse_listen(listen)
    server = WebServer(
        host, port, token=token_of(args), control=args.web_control, tiles=args.web_tiles
    )
    thread = WebThread(server).start()
    what = "control enabled" if args.web_control else "read-only"
    print(f"operator view: {server.url} ({what})", flush=True)

    def on_bus(cfg, mission_text: str) -> None:
        from geo.mission import loads_mission

        try:
            thread.attach(cfg, loads_mission(mission_text, source="sim mission", files=False))
        except Exception as exc:  # noqa: BLE001 - the view must not take the sim down
            logging.getLogger("swarm_companion.web").error(
                "the web view could not attach to the sim", extra={"error": str(exc)}
            )

    return thread, on_bus
