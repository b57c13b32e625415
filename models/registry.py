"""The policy registry: one policy reference, parsed once, checked against the grid.

A reference is one of

* a baseline of the coverage world (``random``, ``greedy``, ``insertion``, ``bottleneck``);
* a shipped Double-DQN model, ``ddqn:NAME`` (``ddqn:10x10``, ``ddqn:any32``), optionally
  with a symmetry-averaging count, ``ddqn:any32@8``;
* a checkpoint path (``runs/model.pt``, ``runs/model.pt@4``).

:func:`parse_policy` turns the text into a :class:`PolicyRef` (unknown names and missing
model files are refused here, with one line); :meth:`PolicyRef.make` builds the policy,
and :meth:`PolicyRef.for_grid` also checks that it serves the mission's grid, so a
``ddqn:10x10`` given for a 12 x 12 mission is refused when the mission is loaded, not at
the first decision in flight. A DDQN on the CPU (the default) is evaluated with numpy
(:mod:`models.ddqn_numpy`): torch is imported only for another ``device``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from models.errors import ModelError
from world.errors import WorldError
from world.observation import SYMMETRY_COUNTS
from world.policies import POLICIES, Policy, make_baseline

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


@dataclass(frozen=True)
class PolicyRef:
    """A parsed policy reference: ``kind`` "baseline" or "ddqn"; ``name`` the baseline name,
    the shipped model name or the checkpoint path; ``symmetries`` an explicit ``@N``."""

    text: str
    kind: str
    name: str
    symmetries: int | None = None

    def __str__(self) -> str:
        return self.text

    def make(self, **options: object) -> Policy:
        """The policy object (a baseline takes ``options``; a DDQN ``device``: "cpu", the
        default, is the torch-free numpy network, any other device the torch one)."""
        if self.kind == "baseline":
            try:
                return make_baseline(self.name, **options)
            except WorldError as exc:
                raise ModelError(str(exc)) from None
        device = str(options.pop("device", "cpu"))
        if options:
            raise ModelError(f"a DDQN policy takes no options {sorted(options)}")
        if device == "cpu":  # the numpy forward pass: no torch in the process
            from models.ddqn_numpy import load_numpy_policy

            return load_numpy_policy(self.name, symmetries=self.symmetries)
        from models.ddqn import load_policy

        return load_policy(self.name, device=device, symmetries=self.symmetries)

    def for_grid(self, rows: int, cols: int, **options: object) -> Policy:
        """The policy, checked to serve a ``rows`` x ``cols`` grid (ModelError if not)."""
        policy = self.make(**options)
        check = getattr(policy, "check_grid", None)
        if check is not None:
            check(rows, cols)
        return policy


def _looks_like_path(name: str) -> bool:
    return name.endswith((".pt", ".pth")) or "/" in name or Path(name).is_file()


def parse_policy(text: str) -> PolicyRef:
    """Parse a policy reference (see the module docstring); ModelError if it names nothing."""
    if not isinstance(text, str) or not text.strip():
        raise ModelError("a policy name must be a non-empty string")
    text = text.strip()
    if text in POLICIES:
        return PolicyRef(text, "baseline", text)
    base, sep, count = text.rpartition("@")
    symmetries = None
    if sep:
        if not count.isdigit() or int(count) not in SYMMETRY_COUNTS:
            raise ModelError(
                f"policy {text!r}: the symmetry count after '@' must be one of "
                f"{', '.join(map(str, SYMMETRY_COUNTS))}"
            )
        symmetries, text_base = int(count), base
    else:
        text_base = text
    if text_base.startswith("ddqn") or _looks_like_path(text_base):
        resolve(text_base)  # a missing model is refused now, with the shipped names
        return PolicyRef(text, "ddqn", text_base, symmetries)
    known = ", ".join(POLICIES)
    raise ModelError(
        f"unknown policy {text!r} (known: {known}, ddqn:<name>[@N] or a checkpoint path)"
    )


# ------------------------------------------------------------------ model files
def resolve(name_or_path: str) -> Path:
    """A model file: an existing path, or a shipped name (``10x10``, ``ddqn_10x10`` or
    ``ddqn:10x10``, the form the policy registry passes on)."""
    name_or_path = name_or_path.removeprefix("ddqn:")
    p = Path(name_or_path)
    if p.suffix == ".pt" and p.is_file():
        return p
    for cand in (
        p.with_suffix(".pt") if p.suffix != ".pt" else p,
        WEIGHTS_DIR / f"{name_or_path}.pt",
        WEIGHTS_DIR / f"ddqn_{name_or_path}.pt",
    ):
        if cand.is_file():
            return cand
    shipped = ", ".join(sorted(q.stem.removeprefix("ddqn_") for q in WEIGHTS_DIR.glob("ddqn_*.pt")))
    raise ModelError(f"no DDQN model {name_or_path!r} (shipped: {shipped or 'none'})")


def shipped_models() -> list[str]:
    """Names of the models in models/weights/."""
    return sorted(p.stem.removeprefix("ddqn_") for p in WEIGHTS_DIR.glob("ddqn_*.pt"))


def make_policy(text: str, **options: object) -> Policy:
    """Shorthand: ``parse_policy(text).make(**options)``."""
    return parse_policy(text).make(**options)
