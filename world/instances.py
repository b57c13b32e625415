"""Sets of coverage instances (random or from a file) with their cached bounds and optimum.

Instance file format (JSON, one grid per file; cells are ``[row, col]``, row 0 at the
grid origin)::

    {
      "format": "swarm-companion/coverage-instances",   (optional)
      "version": 1,                                     (optional)
      "rows": 10, "cols": 10,
      "blocked": [[4, 4], [4, 5]],                      (optional no-go cells)
      "max_steps": 100,                                 (optional step limit)
      "instances": [
        {"agents": [[0, 0], [9, 9]], "points": [[3, 7], [5, 1], [8, 8]]},
        ...
      ]
    }

Every instance of a file has the same number of agents and of points. Agents may share
cells; a point under an agent is visited at t = 0. :func:`load_instances` raises
:class:`InstanceFileError` (a WorldError) with one line naming the file and the problem.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from world.bounds import TIGHT_K, maxmin_bound, subset_bound
from world.core import CoverageBatch, Instance, WorldError, WorldSpec, random_instances
from world.optimum import MAX_AGENTS, MAX_POINTS, optimal_times

if TYPE_CHECKING:
    from geo.grid import Cell

FORMAT = "swarm-companion/coverage-instances"


class InstanceFileError(WorldError):
    """A malformed instance file."""


@dataclass(eq=False)
class InstanceSet:
    """N instances of one spec: agents (N, A, 2), points (N, P, 2), shared blocked cells.

    The reference times (``maxmin``, ``tight``, ``optimum``) are computed once, on first
    use, and cached: evaluating many policies on one set pays for them once.
    """

    spec: WorldSpec
    agents: np.ndarray
    points: np.ndarray
    blocked: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        self.agents = np.asarray(self.agents, dtype=np.int64)
        self.points = np.asarray(self.points, dtype=np.int64)
        n = len(self.agents)
        if self.agents.shape != (n, self.spec.n_agents, 2) or self.points.shape != (
            n,
            self.spec.n_points,
            2,
        ):
            raise WorldError(
                f"agents {self.agents.shape} / points {self.points.shape} do not match the spec"
            )
        if self.blocked is not None:
            self.blocked = np.asarray(self.blocked, dtype=bool)
            if self.blocked.shape != (self.spec.rows, self.spec.cols):
                raise WorldError(f"blocked mask {self.blocked.shape} does not match the grid")

    @classmethod
    def random(
        cls, spec: WorldSpec, count: int, seed: int | None = 0, blocked: np.ndarray | None = None
    ) -> InstanceSet:
        """``count`` uniformly random instances (distinct cells) from ``seed``."""
        if count < 1:
            raise WorldError(f"count must be at least 1, got {count}")
        agents, points = random_instances(spec, count, np.random.default_rng(seed), blocked)
        return cls(spec, agents, points, blocked)

    @classmethod
    def from_instances(cls, instances: Sequence[Instance], **rules: Any) -> InstanceSet:
        """From Instance objects sharing grid size and counts (rules: r_p, r_n, max_steps)."""
        batch = CoverageBatch.from_instances(instances, **rules)
        return cls(batch.spec, batch.agents, batch.points, instances[0].blocked)

    def __len__(self) -> int:
        return len(self.agents)

    def instance(self, i: int) -> Instance:
        """Instance i as an :class:`Instance`."""
        return Instance(
            self.spec.rows,
            self.spec.cols,
            tuple(map(tuple, self.agents[i].tolist())),
            tuple(map(tuple, self.points[i].tolist())),
            self.blocked,
        )

    def batch(self, lo: int = 0, hi: int | None = None) -> CoverageBatch:
        """Fresh episodes of instances lo..hi."""
        return CoverageBatch(self.spec, self.agents[lo:hi], self.points[lo:hi], self.blocked)

    # --------------------------------------------------------------- references
    def _args(self) -> tuple[int, int, np.ndarray, np.ndarray]:
        return self.spec.rows, self.spec.cols, self.agents, self.points

    @cached_property
    def maxmin(self) -> np.ndarray:
        """The paper's eq. (6) bound per instance."""
        return maxmin_bound(*self._args(), blocked=self.blocked)

    @cached_property
    def tight(self) -> np.ndarray:
        """The subset bound (every subset of TIGHT_K = 3 points) per instance."""
        return subset_bound(*self._args(), k=TIGHT_K, blocked=self.blocked)

    @property
    def optimum_computable(self) -> bool:
        return self.spec.n_points <= MAX_POINTS and self.spec.n_agents <= MAX_AGENTS

    @cached_property
    def optimum(self) -> np.ndarray | None:
        """Exact optimal completion time per instance, or None past the optimum's limits."""
        if not self.optimum_computable:
            return None
        return optimal_times(*self._args(), blocked=self.blocked)

    # ----------------------------------------------------------------- files
    def to_json(self) -> dict[str, Any]:
        """The instance-file document (format in the module docstring)."""
        doc: dict[str, Any] = {
            "format": FORMAT,
            "version": 1,
            "rows": self.spec.rows,
            "cols": self.spec.cols,
        }
        if self.blocked is not None and self.blocked.any():
            doc["blocked"] = np.argwhere(self.blocked).tolist()
        if self.spec.max_steps is not None:
            doc["max_steps"] = self.spec.max_steps
        doc["instances"] = [
            {"agents": a.tolist(), "points": p.tolist()}
            for a, p in zip(self.agents, self.points, strict=True)
        ]
        return doc


def save_instances(path: str | Path, instances: InstanceSet) -> None:
    """Write an instance file (format above)."""
    Path(path).write_text(json.dumps(instances.to_json()) + "\n")


def _cells(value: Any, where: str, rows: int, cols: int) -> list[Cell]:
    if not isinstance(value, list):
        raise InstanceFileError(f"{where} must be a list of [row, col] cells")
    cells = []
    for i, cell in enumerate(value):
        ok = isinstance(cell, list) and len(cell) == 2 and all(type(x) is int for x in cell)
        if not ok:
            raise InstanceFileError(
                f"{where}[{i}] must be a [row, col] pair of integers, got {cell!r}"
            )
        r, c = cell
        if not (0 <= r < rows and 0 <= c < cols):
            raise InstanceFileError(
                f"{where}[{i}] = [{r}, {c}] is outside the {rows} x {cols} grid"
            )
        cells.append((r, c))
    return cells


def parse_instances(doc: Any, max_steps: int | None = None) -> InstanceSet:
    """An InstanceSet from a decoded instance file; ``max_steps`` overrides the file's."""
    if not isinstance(doc, dict):
        raise InstanceFileError("the top level must be a JSON object")
    if "format" in doc and doc["format"] != FORMAT:
        raise InstanceFileError(f"format must be {FORMAT!r}, got {doc['format']!r}")
    if doc.get("version", 1) != 1:
        raise InstanceFileError(
            f"unsupported version {doc.get('version')!r} (this reads version 1)"
        )
    for key in ("rows", "cols"):
        if type(doc.get(key)) is not int or doc[key] < 1:
            raise InstanceFileError(f"{key!r} must be a positive integer, got {doc.get(key)!r}")
    rows, cols = doc["rows"], doc["cols"]
    items = doc.get("instances")
    if not isinstance(items, list) or not items:
        raise InstanceFileError("'instances' must be a non-empty list")
    blocked = None
    if doc.get("blocked"):
        blocked = np.zeros((rows, cols), dtype=bool)
        for r, c in _cells(doc["blocked"], "blocked", rows, cols):
            blocked[r, c] = True
    limit = max_steps if max_steps is not None else doc.get("max_steps")
    if limit is not None and (type(limit) is not int or limit < 1):
        raise InstanceFileError(f"'max_steps' must be a positive integer, got {limit!r}")
    agents: list[list[Cell]] = []
    points: list[list[Cell]] = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "agents" not in item or "points" not in item:
            raise InstanceFileError(f"instances[{i}] must be an object with 'agents' and 'points'")
        a = _cells(item["agents"], f"instances[{i}].agents", rows, cols)
        p = _cells(item["points"], f"instances[{i}].points", rows, cols)
        if not a or not p:
            raise InstanceFileError(f"instances[{i}] needs at least one agent and one point")
        if agents and (len(a), len(p)) != (len(agents[0]), len(points[0])):
            raise InstanceFileError(
                f"instances[{i}] has {len(a)} agents / {len(p)} points; instances[0] has "
                f"{len(agents[0])} / {len(points[0])} (all must match)"
            )
        if blocked is not None:
            for kind, cells in (("agents", a), ("points", p)):
                for r, c in cells:
                    if blocked[r, c]:
                        raise InstanceFileError(
                            f"instances[{i}].{kind}: cell [{r}, {c}] is blocked"
                        )
        agents.append(a)
        points.append(p)
    try:
        spec = WorldSpec(rows, cols, len(agents[0]), len(points[0]), max_steps=limit)
    except WorldError as exc:
        raise InstanceFileError(str(exc)) from None
    return InstanceSet(spec, np.array(agents), np.array(points), blocked)


def load_instances(path: str | Path, max_steps: int | None = None) -> InstanceSet:
    """Read an instance file; every problem is one InstanceFileError line naming the file."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as exc:
        raise InstanceFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InstanceFileError(f"{path}: not valid JSON: {exc}") from None
    try:
        return parse_instances(doc, max_steps)
    except InstanceFileError as exc:
        raise InstanceFileError(f"{path}: {exc}") from None
