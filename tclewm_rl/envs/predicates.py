"""Success predicates evaluated from simulator state (LIBERO-style: On, In, Stacked, Lifted, ...).

A predicate is a small frozen dataclass called with a :class:`~tclewm_rl.envs.core.SimView` and
returning ``bool``. Combine them with ``&``, ``|`` and ``~``:

>>> p = On("red_block", "plate") & ~Lifted("blue_block")
>>> p.describe()
'(red_block on plate) and not (blue_block lifted >= 0.03 m)'

Placement predicates (:class:`On`, :class:`In`, :class:`Stacked`) require by default that the
gripper has let go (neither pad touches the object) so that "holding the block over the plate"
does not count.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np


class SimViewLike(Protocol):
    """What predicates may read (implemented by :class:`tclewm_rl.envs.core.SimView`)."""

    def pos(self, name: str) -> np.ndarray: ...
    def quat(self, name: str) -> np.ndarray: ...
    def joint(self, name: str) -> float: ...
    def joint_fraction(self, name: str) -> float: ...
    def joint_fraction_max(self, name: str) -> float: ...
    def in_contact(self, a: str, b: str) -> bool: ...
    def touches_gripper(self, name: str) -> bool: ...
    def settled_z(self, name: str) -> float: ...
    def spec(self, name: str): ...


class Predicate:
    """Base class: ``__call__(sim) -> bool`` and a human-readable ``describe()``."""

    def __call__(self, sim: SimViewLike) -> bool:
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError

    def __and__(self, other: Predicate) -> Predicate:
        return And((self, other))

    def __or__(self, other: Predicate) -> Predicate:
        return Or((self, other))

    def __invert__(self) -> Predicate:
        return Not(self)


@dataclasses.dataclass(frozen=True)
class And(Predicate):
    terms: tuple[Predicate, ...]

    def __call__(self, sim):
        return all(t(sim) for t in self.terms)

    def describe(self):
        return " and ".join(
            f"({t.describe()})" if not isinstance(t, Not) else t.describe() for t in self.terms
        )


@dataclasses.dataclass(frozen=True)
class Or(Predicate):
    terms: tuple[Predicate, ...]

    def __call__(self, sim):
        return any(t(sim) for t in self.terms)

    def describe(self):
        return " or ".join(f"({t.describe()})" for t in self.terms)


@dataclasses.dataclass(frozen=True)
class Not(Predicate):
    term: Predicate

    def __call__(self, sim):
        return not self.term(sim)

    def describe(self):
        return f"not ({self.term.describe()})"


def _within_support(sim: SimViewLike, obj: str, support: str, margin: float = 0.0) -> bool:
    """Whether ``obj``'s centre lies over ``support``'s support area (in the support's frame)."""
    spec = sim.spec(support)
    d = sim.pos(obj) - sim.pos(support)
    q = sim.quat(support)
    # rotate the offset into the support frame (yaw only matters for upright supports)
    yaw = np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    hx, hy = spec.support_half
    return abs(lx) <= hx + margin and abs(ly) <= hy + margin


@dataclasses.dataclass(frozen=True)
class On(Predicate):
    """``obj`` rests on top of ``support``: in contact, centred over its support area, above it,
    and (``released=True``) not touched by the gripper."""

    obj: str
    support: str
    released: bool = True

    def __call__(self, sim):
        if not sim.in_contact(self.obj, self.support):
            return False
        if not _within_support(sim, self.obj, self.support):
            return False
        top = sim.pos(self.support)[2] + sim.spec(self.support).support_height
        if sim.pos(self.obj)[2] < top - 0.01:
            return False
        return not (self.released and sim.touches_gripper(self.obj))

    def describe(self):
        return f"{self.obj} on {self.support}"


@dataclasses.dataclass(frozen=True)
class Stacked(On):
    """``obj`` stacked on ``support`` (an :class:`On` between two movable objects)."""

    def describe(self):
        return f"{self.obj} stacked on {self.support}"


@dataclasses.dataclass(frozen=True)
class In(Predicate):
    """``obj`` inside the container ``container``: centre within its interior footprint, bottom
    below the rim, and (``released=True``) not touched by the gripper."""

    obj: str
    container: str
    released: bool = True

    def __call__(self, sim):
        if not _within_support(sim, self.obj, self.container):
            return False
        spec = sim.spec(self.container)
        z0 = sim.pos(self.container)[2]
        z = sim.pos(self.obj)[2]
        if not (z0 - 0.005 <= z <= z0 + spec.height):
            return False
        return not (self.released and sim.touches_gripper(self.obj))

    def describe(self):
        return f"{self.obj} in {self.container}"


@dataclasses.dataclass(frozen=True)
class Lifted(Predicate):
    """``obj`` raised at least ``height`` above the height it settled at after reset."""

    obj: str
    height: float = 0.03

    def __call__(self, sim):
        return sim.pos(self.obj)[2] - sim.settled_z(self.obj) >= self.height

    def describe(self):
        return f"{self.obj} lifted >= {self.height} m"


@dataclasses.dataclass(frozen=True)
class InRegion(Predicate):
    """``obj``'s origin inside the world-frame box ``[lo, hi]`` (x, y and optionally z)."""

    obj: str
    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def __post_init__(self):
        if len(self.lo) != len(self.hi) or len(self.lo) not in (2, 3):
            raise ValueError(f"InRegion bounds lo={self.lo}, hi={self.hi} must both have 2 or 3 values")

    def __call__(self, sim):
        p = sim.pos(self.obj)[: len(self.lo)]
        return bool(np.all(p >= np.asarray(self.lo)) and np.all(p <= np.asarray(self.hi)))

    def describe(self):
        return f"{self.obj} in region {self.lo}..{self.hi}"


@dataclasses.dataclass(frozen=True)
class Open(Predicate):
    """Articulated ``joint`` (e.g. ``"drawer_slide"``) opened to at least ``fraction`` of its range."""

    joint: str
    fraction: float = 0.6

    def __call__(self, sim):
        return sim.joint_fraction(self.joint) >= self.fraction

    def describe(self):
        return f"{self.joint} open >= {self.fraction:.0%}"


@dataclasses.dataclass(frozen=True)
class Closed(Predicate):
    """Articulated ``joint`` within ``fraction`` of its closed end."""

    joint: str
    fraction: float = 0.1

    def __call__(self, sim):
        return sim.joint_fraction(self.joint) <= self.fraction

    def describe(self):
        return f"{self.joint} closed <= {self.fraction:.0%}"


@dataclasses.dataclass(frozen=True)
class Pressed(Predicate):
    """A push button ``joint`` (e.g. ``"button_press"``) pushed past ``fraction`` of its travel at
    some point since reset (latched: the button's spring pushes it back up)."""

    joint: str
    fraction: float = 0.7

    def __call__(self, sim):
        return sim.joint_fraction_max(self.joint) >= self.fraction

    def describe(self):
        return f"{self.joint} pressed"


@dataclasses.dataclass(frozen=True)
class Touching(Predicate):
    """Two objects in contact."""

    a: str
    b: str

    def __call__(self, sim):
        return sim.in_contact(self.a, self.b)

    def describe(self):
        return f"{self.a} touching {self.b}"
