"""Decomposition of the state into subsystems: who owns which coordinates, who reads whom.

Subsystem i owns coordinates ``owns`` (its state x_i, size n_i) and reads coordinates
``reads`` of others (its internal input w_i = x[reads], size p_i). Stacking the reads of all
subsystems gives w = M x (the paper's eq. for M). ``T_i`` selects (w_i, x_i) from x, in that
order, which is the order of the supply-rate matrix D_i = [[D11, D12], [D21, D22]].
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lpvds.errors import LayoutError


@dataclass(frozen=True)
class Subsystem:
    """One subsystem: the coordinates it owns (x_i, n of them) and reads (w_i, p of them), 0-based."""

    owns: tuple[int, ...]
    reads: tuple[int, ...] = ()

    @property
    def n(self) -> int:
        """n_i, the number of coordinates owned."""
        return len(self.owns)

    @property
    def p(self) -> int:
        """p_i, the number of coordinates read."""
        return len(self.reads)

    @property
    def coords(self) -> tuple[int, ...]:
        """Coordinates of (w_i, x_i), the rows of T_i."""
        return self.reads + self.owns


@dataclass(frozen=True)
class Layout:
    """A decomposition of the n coordinates into subsystems: each coordinate owned by exactly one
    (checked on construction, LayoutError otherwise)."""

    n: int
    subsystems: tuple[Subsystem, ...]
    name: str = "custom"

    def __post_init__(self):
        owners = [c for s in self.subsystems for c in s.owns]
        if not self.subsystems:
            raise LayoutError("a layout needs at least one subsystem")
        for i, s in enumerate(self.subsystems):
            if not s.owns:
                raise LayoutError(f"subsystem {i} owns no coordinate")
            bad = [c for c in s.coords if not 0 <= c < self.n]
            if bad:
                raise LayoutError(f"subsystem {i} names coordinates {bad} outside 0..{self.n - 1}")
            if len(set(s.owns)) != len(s.owns) or len(set(s.reads)) != len(s.reads):
                raise LayoutError(f"subsystem {i} lists a coordinate twice")
            if set(s.owns) & set(s.reads):
                raise LayoutError(f"subsystem {i} reads coordinates it owns: {sorted(set(s.owns) & set(s.reads))}")
        counts = np.bincount(owners, minlength=self.n)
        if (counts != 1).any():
            twice = np.flatnonzero(counts > 1).tolist()
            never = np.flatnonzero(counts == 0).tolist()
            raise LayoutError(
                "every coordinate must be owned by exactly one subsystem"
                + (f"; owned twice: {twice}" if twice else "")
                + (f"; owned by none: {never}" if never else "")
            )

    def selection(self, i: int) -> np.ndarray:
        """T_i, shape (p_i + n_i, n): x ↦ (w_i, x_i)."""
        return np.eye(self.n)[list(self.subsystems[i].coords)]

    def interconnection(self) -> np.ndarray:
        """M, shape (Σ p_i, n): x ↦ (w_1, ..., w_N)."""
        rows = [c for s in self.subsystems for c in s.reads]
        return np.eye(self.n)[rows].reshape(len(rows), self.n)

    def to_dict(self) -> dict:
        """{name, n, subsystems: [{owns, reads}, ...]} (0-based), as layout files and the wire hold it."""
        return {"name": self.name, "n": self.n,
                "subsystems": [{"owns": list(s.owns), "reads": list(s.reads)} for s in self.subsystems]}

    @classmethod
    def from_dict(cls, d: dict, n: int | None = None) -> "Layout":
        """The layout of :meth:`to_dict`'s dict, for n coordinates (None: the dict's n, else the largest
        index + 1); LayoutError when it is malformed or for another n."""
        try:
            subs = tuple(Subsystem(tuple(int(c) for c in s["owns"]), tuple(int(c) for c in s.get("reads", ())))
                         for s in d["subsystems"])
        except (KeyError, TypeError, ValueError) as e:
            raise LayoutError(f"layout needs 'subsystems': a list of {{owns: [...], reads: [...]}} ({e})") from None
        n_file = d.get("n")
        if n is not None and n_file is not None and int(n_file) != n:
            raise LayoutError(f"layout is for n = {n_file} coordinates, the data has {n}")
        n = int(n_file) if n is None and n_file is not None else n
        if n is None:
            n = 1 + max(c for s in subs for c in s.coords)
        return cls(n, subs, str(d.get("name", "custom")))


def per_joint(n: int) -> Layout:
    """The paper's Example 1: every coordinate a subsystem, reading all others."""
    return Layout(n, tuple(Subsystem((j,), tuple(c for c in range(n) if c != j)) for j in range(n)), "per-joint")


def groups(n: int, owns: list[list[int]], reads: list[list[int]] | None = None) -> Layout:
    """Grouped subsystems (the paper's Example 2); each reads all other coordinates unless given."""
    if reads is None:
        reads = [[c for c in range(n) if c not in g] for g in owns]
    if len(reads) != len(owns):
        raise LayoutError(f"{len(owns)} groups but {len(reads)} reads lists")
    return Layout(n, tuple(Subsystem(tuple(g), tuple(r)) for g, r in zip(owns, reads)),
                  "groups=" + json.dumps(owns, separators=(",", ":")))


def per_arm(n: int, joints: int = 7) -> Layout:
    """Several arms side by side: each arm (``joints`` consecutive coordinates) a subsystem that
    reads none of the others (arms that do not interact)."""
    if n % joints:
        raise LayoutError(f"per-arm needs n to be a multiple of {joints}, got n = {n}")
    return Layout(n, tuple(Subsystem(tuple(range(a, a + joints))) for a in range(0, n, joints)), "per-arm")


def monolithic(n: int) -> Layout:
    """One subsystem that owns everything and reads nothing (the classic LPV-DS)."""
    return Layout(n, (Subsystem(tuple(range(n))),), "monolithic")


def coordinate_runs(coords, names: tuple[str, ...] = ()) -> str:
    """Coordinates for people: numbered from 1 (joint 1 is index 0, as in Franka's documentation and
    the Rerun entity paths joints/j1…), in runs, with their names when given:
    (0, 1, 2, 5) → "1–3, 6"; with names "1–3, 6 (panda_joint1, …, panda_joint6)". Layout files
    and ``--layout groups=...`` keep 0-based indices."""
    cs = sorted(int(c) for c in coords)
    if not cs:
        return "nothing"
    runs, start = [], cs[0]
    for a, b in zip(cs, cs[1:] + [None]):
        if b != a + 1:
            runs.append(f"{start + 1}" if start == a else f"{start + 1}–{a + 1}")
            start = b
    if len(names) <= cs[-1]:
        return ", ".join(runs)
    return ", ".join(runs) + " (" + (", ".join(names[c] for c in cs) if len(cs) <= 3
                                     else f"{names[cs[0]]}, …, {names[cs[-1]]}") + ")"


#: ``auto`` compares how demonstrations differ from one another: it needs at least this many.
AUTO_MIN_DEMOS = 4
#: With fewer demos, a state of up to this many coordinates (one arm) is one subsystem.
ONE_BLOCK_UP_TO = 7


def default_layout(n: int, n_demos: int, chain: bool = False, modes: int | None = None) -> str:
    """The default layout's name for n coordinates learned from n_demos demonstrations: "auto"
    (:mod:`lpvds.autolayout`: coordinates that move together in one subsystem, reads where the data
    show coupling; on one arm's demos usually one or two subsystems). Measured on five tasks
    (bench/bench_motion.py), it reproduces the demos far more closely than "per-joint", the paper's
    Example 1, whose block-diagonal V costs path fidelity; per-joint also does not scale (n
    subsystems each reading all others). With fewer than AUTO_MIN_DEMOS demos: "monolithic" (one
    subsystem) up to ONE_BLOCK_UP_TO coordinates, else "per-arm" for a multiple of 7, else
    "monolithic". chain: the coordinates are a closed chain's free joints (:mod:`lpvds.chain`: two hands
    holding one object): "monolithic", for the grasp makes the arms one mechanism (8 joints on Baxter;
    auto split the leading arm from 6 demos for 3 seeds of 4 and fitted 2-5x worse). modes: the
    demos' leading principal directions (:func:`lpvds.principal.synergy_modes`); more than one arm's
    coordinates moving in fewer directions than there are (postural synergies: a whole body reaching)
    get "principal" (G1 reach: 1.08x the monolithic fit, where auto fits 26x)."""
    if chain:
        return "monolithic"
    if modes is not None and ONE_BLOCK_UP_TO < n and modes < n:
        return "principal"
    if n_demos >= AUTO_MIN_DEMOS:
        return "auto"
    return "per-arm" if n > ONE_BLOCK_UP_TO and n % 7 == 0 else "monolithic"


def parse_layout(spec: str, n: int) -> Layout:
    """Layout from the CLI's ``--layout``: 'per-joint', 'per-arm', 'monolithic', 'groups=[[..],..][;reads=[[..],..]]'
    (0-based coordinate indices), 'joints=[[..],..][;reads=[[..],..]]' (the same, numbered from 1 as
    joints are: joints=[[1,2,3],[4,5],[6,7]] is groups=[[0,1,2],[3,4],[5,6]]), or the path of a
    JSON/TOML file with ``subsystems = [{owns = [...], reads = [...]}, ...]`` (0-based)."""
    spec = spec.strip()
    if spec == "per-joint":
        return per_joint(n)
    if spec == "monolithic":
        return monolithic(n)
    if spec == "per-arm":
        return per_arm(n)
    if spec.startswith(("groups=", "joints=")):
        kind = spec.split("=", 1)[0]
        example = "groups=[[0,1,2],[3,4],[5,6]]" if kind == "groups" else "joints=[[1,2,3],[4,5],[6,7]]"
        m = re.fullmatch(r"(?:groups|joints)=(\[.*?\]\])(?:;reads=(\[.*\]))?", spec.replace(" ", ""))
        try:
            owns = json.loads(m.group(1))
            reads = json.loads(m.group(2)) if m.group(2) else None
        except (AttributeError, json.JSONDecodeError):
            raise LayoutError(f"cannot read layout {spec!r}: expected {example}") from None
        if kind == "joints":   # numbered from 1: every number must be a joint 1..n
            flat = [v for g in owns + (reads or []) for v in (g if isinstance(g, list) else [g])]
            if not all(isinstance(v, int) and 1 <= v <= n for v in flat):
                raise LayoutError(f"layout {spec!r}: joints are numbered 1..{n} (groups=... takes 0-based indices)")
            owns = [[v - 1 for v in g] for g in owns]
            reads = None if reads is None else [[v - 1 for v in g] for g in reads]
        return groups(n, owns, reads)
    path = Path(spec)
    if path.suffix.lower() in (".json", ".toml"):
        if not path.is_file():
            raise LayoutError(f"layout file {path} does not exist")
        try:
            if path.suffix.lower() == ".json":
                d = json.loads(path.read_text())
            else:
                import tomllib
                d = tomllib.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise LayoutError(f"layout file {path}: {e}") from None
        return Layout.from_dict(d, n)
    raise LayoutError(f"unknown layout {spec!r}: use per-joint, per-arm, monolithic, groups=[[...],...] "
                      f"or a .json/.toml file")
