"""The CLI's floor plan: `--help` and `run` load only what they need; missing extras are one line."""

import subprocess
import sys

from swarm_companion import cli

PROBE = """
import sys
from swarm_companion.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
heavy = sorted(m for m in ("torch", "cv2", "matplotlib", "amqtt", "motmetrics", "gymnasium",
                           "sitl_harness", "models.train_ddqn", "pymavlink", "aiomqtt")
               if m in sys.modules)
print("HEAVY", " ".join(heavy))
"""


def loaded(argv: list[str]) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(argv=argv)], capture_output=True, text=True, timeout=120
    )
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("HEAVY"))
    return set(line.split()[1:])


def test_help_imports_no_command_module():
    assert loaded(["--help"]) == set()
    assert loaded(["train", "--help"]) == set()


def test_run_loads_the_drone_not_the_lab():
    mods = loaded(["run", "--help"])
    assert not mods & {
        "sitl_harness",
        "matplotlib",
        "amqtt",
        "motmetrics",
        "gymnasium",
        "models.train_ddqn",
    }


def test_every_command_module_has_configure_and_run():
    _, modules = cli.build_parser()
    assert set(modules) == set(cli.COMMANDS)
    for module in modules.values():
        assert callable(module.configure) and callable(module.run)


def test_a_missing_optional_dependency_is_one_line(monkeypatch, capsys):
    def run(args):
        raise ModuleNotFoundError("No module named 'amqtt'", name="amqtt")

    parser, modules = cli.build_parser(("sim", None))
    monkeypatch.setattr(modules[("sim", None)], "run", run)
    monkeypatch.setattr(cli, "build_parser", lambda only=None: (parser, modules))
    assert cli.main(["sim"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'swarm-companion[sim]'" in err
