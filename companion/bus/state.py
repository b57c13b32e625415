"""What the bus must remember across a restart: a small JSON file per drone and mission.

The receiver's replay state lives in memory (security.Verifier); a companion restarted
by systemd would forget it, and an operator `start` captured off the broker could then be
replayed to it. So the Verifier writes, after every accepted operator command and now and
then for its clock::

    {"format": 1, "clock_us": <own HLC>, "start_us": <highest accepted start stamp>,
     "aborts_us": [<recent abort stamps>]}

Writes are atomic (temporary file, fsync, rename, fsync of the directory): a crash leaves
the old file or the new one, never half of one. A missing file is a first start; an
unreadable or corrupt one is logged once and treated like a missing one (the Verifier
then refuses every start stamped before it started, and every start older than
``max_command_age_s`` anyway), never a crash.

Where: ``[bus] state_dir`` (default ``$STATE_DIRECTORY`` under systemd's
``StateDirectory=``, else ``$XDG_STATE_HOME/swarm-companion``, else
``~/.local/state/swarm-companion``), file ``bus-<mission>-<drone>.json``.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

log = logging.getLogger("companion.bus")

FORMAT = 1
MAX_BYTES = 64 * 1024


def default_state_dir() -> Path:
    """systemd's $STATE_DIRECTORY, else $XDG_STATE_HOME/swarm-companion, else ~/.local/state/swarm-companion."""
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(
        os.path.expanduser("~"), ".local", "state"
    )
    return Path(base) / "swarm-companion"


class StateStore:
    """One JSON state file: `load()` (None when absent or unusable) and atomic `save()`."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.corrupt = False  # the last load found a file it could not use
        self._save_failed = False

    def load(self) -> dict[str, Any] | None:
        """The saved state, or None (no file; or unreadable/corrupt: logged once)."""
        try:
            with open(self.path, "rb") as f:
                raw = f.read(MAX_BYTES + 1)
        except FileNotFoundError:
            return None
        except OSError as exc:
            return self._bad(f"unreadable: {exc}")
        if len(raw) > MAX_BYTES:
            return self._bad("too large")
        try:
            doc = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as exc:
            return self._bad(f"not JSON: {exc}")
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            return self._bad("unknown format")
        return doc

    def _bad(self, why: str) -> None:
        self.corrupt = True
        log.warning(
            "bus state file unusable: refusing every start stamped before now",
            extra={"path": str(self.path), "error": why},
        )
        return None

    def save(self, doc: dict[str, Any]) -> bool:
        """Write atomically; False (logged once per failure streak) when it could not."""
        doc = {"format": FORMAT, **doc}
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            with open(tmp, "w") as f:
                json.dump(doc, f, separators=(",", ":"))
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
            fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            if not self._save_failed:
                log.error(
                    "bus state file not written: a restart may forget replay state",
                    extra={"path": str(self.path), "error": str(exc)},
                )
            self._save_failed = True
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            return False
        self._save_failed = False
        return True


class MemoryStore:
    """A StateStore kept in memory (tests, in-process swarms): survives a new Verifier."""

    def __init__(self, doc: dict[str, Any] | None = None) -> None:
        self.doc = doc
        self.corrupt = False
        self.saves = 0

    def load(self) -> dict[str, Any] | None:
        return None if self.doc is None else json.loads(json.dumps(self.doc))

    def save(self, doc: dict[str, Any]) -> bool:
        self.doc = {"format": FORMAT, **doc}
        self.saves += 1
        return True
