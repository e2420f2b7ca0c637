"""Object and fixture library, built from MuJoCo primitives (no downloaded assets).

Every object is a small frozen dataclass (a *spec*: name, size, colour, mass) that knows its
geometry (for placement sampling, predicates and experts) and builds its own MJCF model with
:meth:`SceneObject.build`. Specs are cheap and shareable; each environment builds fresh MJCF.

Two kinds of bodies:

* **movable objects** (``fixed=False``, blocks, cans, bowls, plates...): attached with a free joint;
  their pose is ``privileged`` observation ``"<name>_pose"`` = ``[x, y, z, qw, qx, qy, qz]``.
* **fixtures** (``fixed=True``: basket, drawer cabinet, lid box, button): attached to a mocap body, so
  their placement is still randomized per episode (through ``mocap_pos``/``mocap_quat``) but they
  never move during the episode. Articulated fixtures expose their joints as privileged
  observations ``"<name>_<joint>"`` (``[1]``, e.g. ``"drawer_slide"``) and poses of named parts
  (e.g. ``"drawer_handle_pose"``).

Conventions: the body origin is the centre of the object's bottom face (so an object rests on the
table at ``z = 0``); ``half_extents`` is its axis-aligned bounding box half size in its own frame.
MuJoCo names after attachment are prefixed with ``f"{name}/"``; the object's root body is ``f"{name}/"``.
"""

from __future__ import annotations

import dataclasses
import math

from dm_control import mjcf

Rgba = tuple[float, float, float, float]

COLORS: dict[str, Rgba] = {
    "red": (0.85, 0.15, 0.15, 1.0),
    "green": (0.2, 0.7, 0.25, 1.0),
    "blue": (0.2, 0.35, 0.85, 1.0),
    "yellow": (0.95, 0.8, 0.15, 1.0),
    "orange": (0.95, 0.5, 0.1, 1.0),
    "purple": (0.55, 0.25, 0.7, 1.0),
    "white": (0.92, 0.92, 0.9, 1.0),
    "black": (0.12, 0.12, 0.12, 1.0),
    "brown": (0.5, 0.33, 0.2, 1.0),
    "pink": (0.95, 0.55, 0.7, 1.0),
    "cyan": (0.2, 0.75, 0.8, 1.0),
    "gray": (0.55, 0.55, 0.58, 1.0),
}

# Contact classes: objects collide with everything (contype/conaffinity 1 | arm bits).
_OBJ_CONTACT = {"contype": 1, "conaffinity": 3, "condim": 4}
_OBJ_SOLVER = {"solref": [0.01, 1], "solimp": [0.95, 0.99, 0.001]}


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """Base class of object specs.

    Attributes:
        name: unique name in the scene (also the MuJoCo name prefix and the privileged key stem).
        rgba: colour.
    """

    name: str
    rgba: Rgba = COLORS["gray"]

    #: whether the object is a fixture (mocap-mounted) instead of a free body
    fixed: bool = dataclasses.field(default=False, init=False)

    def __post_init__(self):
        if not self.name or "/" in self.name:
            raise ValueError(f"object name={self.name!r} must be non-empty and contain no '/'")
        if len(self.rgba) != 4:
            raise ValueError(f"rgba={self.rgba!r} must have 4 values")

    # --- geometry used by samplers, predicates and experts ---------------------------------------
    @property
    def half_extents(self) -> tuple[float, float, float]:
        """Bounding-box half size (x, y, z) in the object frame (z: half the height)."""
        raise NotImplementedError

    @property
    def height(self) -> float:
        return 2 * self.half_extents[2]

    @property
    def footprint_radius(self) -> float:
        """Radius of a disc covering the object's footprint (for non-overlapping placements)."""
        hx, hy, _ = self.half_extents
        return math.hypot(hx, hy)

    @property
    def support_height(self) -> float:
        """Height above the object's origin of the surface things are put *on* or *in*."""
        return self.height

    @property
    def support_half(self) -> tuple[float, float]:
        """Half size (x, y) of the region on/in which another object counts as placed."""
        return self.half_extents[0], self.half_extents[1]

    @property
    def joints(self) -> tuple[str, ...]:
        """Local names of the fixture's articulated joints (observed as ``<name>_<joint>``)."""
        return ()

    @property
    def parts(self) -> tuple[str, ...]:
        """Local names of bodies whose poses are observed as ``<name>_<part>_pose``."""
        return ()

    # --- MJCF --------------------------------------------------------------------------------------
    def build(self) -> mjcf.RootElement:
        root = mjcf.RootElement(model=self.name)
        self._populate(root)
        return root

    def _populate(self, root: mjcf.RootElement) -> None:
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class Block(SceneObject):
    """A cube/box, grasped across its x or y faces.

    Examples:
        >>> Block("cube", size=(0.02, 0.02, 0.02)).height
        0.04
    """

    size: tuple[float, float, float] = (0.02, 0.02, 0.02)  # half sizes
    mass: float = 0.08

    def __post_init__(self):
        super().__post_init__()
        if any(s <= 0 or s > 0.04 for s in self.size):
            raise ValueError(f"Block size={self.size} half sizes must be in (0, 0.04] m to fit the gripper")

    @property
    def half_extents(self):
        return tuple(self.size)

    def _populate(self, root):
        root.worldbody.add("geom", name="geom", type="box", size=self.size, pos=[0, 0, self.size[2]],
                           rgba=self.rgba, mass=self.mass, friction=[1.0, 0.01, 0.001],
                           **_OBJ_CONTACT, **_OBJ_SOLVER)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Cylinder(SceneObject):
    """An upright cylinder (a can, a bottle), grasped from the top at any yaw."""

    radius: float = 0.022
    half_height: float = 0.035
    mass: float = 0.1

    def __post_init__(self):
        super().__post_init__()
        if not 0 < self.radius <= 0.04:
            raise ValueError(f"Cylinder radius={self.radius} must be in (0, 0.04] m to fit the gripper")

    @property
    def half_extents(self):
        return (self.radius, self.radius, self.half_height)

    @property
    def footprint_radius(self):
        return self.radius

    def _populate(self, root):
        root.worldbody.add("geom", name="geom", type="cylinder", size=[self.radius, self.half_height],
                           pos=[0, 0, self.half_height], rgba=self.rgba, mass=self.mass,
                           friction=[1.0, 0.01, 0.001], **_OBJ_CONTACT, **_OBJ_SOLVER)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Bowl(SceneObject):
    """An open bowl: a flat bottom and a ring of wall segments (things are put *in* it)."""

    radius: float = 0.075
    wall_height: float = 0.045
    wall: float = 0.008
    segments: int = 16
    mass: float = 0.4

    @property
    def half_extents(self):
        return (self.radius, self.radius, self.wall_height / 2)

    @property
    def footprint_radius(self):
        return self.radius

    @property
    def support_height(self):
        return 0.008  # inner floor

    @property
    def support_half(self):
        r = (self.radius - self.wall) / math.sqrt(2)
        return (r, r)

    def _populate(self, root):
        wb = root.worldbody
        kw = dict(rgba=self.rgba, friction=[1.0, 0.01, 0.001], **_OBJ_CONTACT, **_OBJ_SOLVER)
        wb.add("geom", name="bottom", type="cylinder", size=[self.radius - self.wall, 0.004],
               pos=[0, 0, 0.004], mass=self.mass * 0.4, **kw)  # fmt: skip
        seg_half = math.pi * self.radius / self.segments * 1.05
        # Walls start 2 mm above the bottom face: only the bottom disc touches the table (16 walls
        # resting on it would add ~60 contacts and cost 5x in simulation speed).
        wall_half_h = (self.wall_height - 0.002) / 2
        for i in range(self.segments):
            a = 2 * math.pi * i / self.segments
            wb.add("geom", name=f"wall{i}", type="box",
                   size=[self.wall / 2, seg_half, wall_half_h],
                   pos=[(self.radius - self.wall / 2) * math.cos(a),
                        (self.radius - self.wall / 2) * math.sin(a),
                        0.002 + wall_half_h],
                   euler=[0, 0, a], mass=self.mass * 0.6 / self.segments, **kw)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Plate(SceneObject):
    """A flat plate with a low rim (things are put *on* it)."""

    radius: float = 0.08
    thickness: float = 0.008
    mass: float = 0.3

    @property
    def half_extents(self):
        return (self.radius, self.radius, self.thickness / 2)

    @property
    def footprint_radius(self):
        return self.radius

    @property
    def support_half(self):
        r = self.radius * 0.8 / math.sqrt(2)
        return (r, r)

    def _populate(self, root):
        root.worldbody.add("geom", name="geom", type="cylinder", size=[self.radius, self.thickness / 2],
                           pos=[0, 0, self.thickness / 2], rgba=self.rgba, mass=self.mass,
                           friction=[1.0, 0.01, 0.001], **_OBJ_CONTACT, **_OBJ_SOLVER)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Basket(SceneObject):
    """An open rectangular bin with thin walls; a fixture by default (mocap-mounted)."""

    inner_half: tuple[float, float] = (0.075, 0.075)
    wall_height: float = 0.06
    wall: float = 0.008
    movable: bool = False

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "fixed", not self.movable)

    @property
    def half_extents(self):
        return (self.inner_half[0] + self.wall, self.inner_half[1] + self.wall, self.wall_height / 2)

    @property
    def support_height(self):
        return self.wall

    @property
    def support_half(self):
        return (self.inner_half[0] - 0.01, self.inner_half[1] - 0.01)

    def _populate(self, root):
        wb = root.worldbody
        ix, iy = self.inner_half
        w, h = self.wall, self.wall_height
        kw = dict(rgba=self.rgba, friction=[1.0, 0.01, 0.001], mass=0.15, **_OBJ_CONTACT, **_OBJ_SOLVER)
        wb.add("geom", name="bottom", type="box", size=[ix + w, iy + w, w / 2], pos=[0, 0, w / 2], **kw)
        for sx in (-1, 1):
            wb.add("geom", name=f"wall_x{sx}", type="box", size=[w / 2, iy + w, h / 2],
                   pos=[sx * (ix + w / 2), 0, h / 2], **kw)  # fmt: skip
        for sy in (-1, 1):
            wb.add("geom", name=f"wall_y{sy}", type="box", size=[ix, w / 2, h / 2],
                   pos=[0, sy * (iy + w / 2), h / 2], **kw)  # fmt: skip


_FIX_KW = {"friction": [1.0, 0.01, 0.001], "contype": 1, "conaffinity": 3, "condim": 3, **_OBJ_SOLVER}


@dataclasses.dataclass(frozen=True)
class Drawer(SceneObject):
    """A low cabinet (fixture) with one drawer that opens towards the robot (local -x).

    Joint ``slide`` (observed as ``"<name>_slide"``, 0 = closed .. ``travel`` = fully open; use
    ``Open(f"{name}_slide")`` / ``Closed(...)``). Part ``handle`` (``"<name>_handle_pose"``): a vertical tab
    on top of the drawer front, grasped from above with the fingers closing along local y.
    Objects can be put ``In`` the drawer's tray: part ``tray`` (``"<name>_tray_pose"``).
    """

    half: tuple[float, float, float] = (0.09, 0.12, 0.05)  # cabinet outer half sizes
    travel: float = 0.10
    wall: float = 0.008
    handle_half: tuple[float, float, float] = (0.02, 0.008, 0.018)

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "fixed", True)

    @property
    def half_extents(self):
        return self.half

    @property
    def footprint_radius(self):
        return math.hypot(self.half[0] + self.travel, self.half[1])

    @property
    def joints(self):
        return ("slide",)

    @property
    def parts(self):
        return ("tray", "handle")

    @property
    def handle_grasp_z(self) -> float:
        """Tool-point height above the cabinet origin for grasping the handle tab."""
        return 2 * self.half[2] + self.handle_half[2] + 0.004

    def _populate(self, root):
        hx, hy, hz = self.half
        w = self.wall
        wb = root.worldbody
        kw = dict(rgba=self.rgba, **_FIX_KW)
        wb.add("geom", name="top", type="box", size=[hx, hy, w / 2], pos=[0, 0, 2 * hz - w / 2], **kw)
        wb.add("geom", name="bottom", type="box", size=[hx, hy, w / 2], pos=[0, 0, w / 2], **kw)
        wb.add("geom", name="back", type="box", size=[w / 2, hy, hz], pos=[hx - w / 2, 0, hz], **kw)
        for sy in (-1, 1):
            wb.add(
                "geom",
                name=f"side{sy}",
                type="box",
                size=[hx, w / 2, hz],
                pos=[0, sy * (hy - w / 2), hz],
                **kw,
            )
        # tray: slides along -x out of the cabinet front (x = -hx)
        tray = wb.add("body", name="tray", pos=[0, 0, w])
        tray.add("joint", name="slide", type="slide", axis=[-1, 0, 0], range=[0, self.travel], limited=True,
                 damping=8.0, frictionloss=0.3, armature=0.05)  # fmt: skip
        ix, iy = hx - w * 1.5, hy - w - 0.004
        th = 2 * hz - 2 * w - 0.004  # tray height
        tkw = dict(rgba=tuple(min(1.0, c * 1.15) for c in self.rgba[:3]) + (1.0,), mass=0.1, **_FIX_KW)
        tray.add("geom", name="tray_bottom", type="box", size=[ix, iy, w / 2], pos=[0, 0, w / 2], **tkw)
        tray.add("geom", name="tray_back", type="box", size=[w / 2, iy, th / 2 - w / 2],
                 pos=[ix - w / 2, 0, th / 2 + w / 2], **tkw)  # fmt: skip
        for sy in (-1, 1):
            tray.add("geom", name=f"tray_side{sy}", type="box", size=[ix, w / 2, th / 2 - w / 2],
                     pos=[0, sy * (iy - w / 2), th / 2 + w / 2], **tkw)  # fmt: skip
        # front plate closes the cabinet opening, flush with the top
        front_h = 2 * hz - w
        tray.add("geom", name="front", type="box", size=[w / 2, hy, front_h / 2],
                 pos=[-hx - w / 2, 0, front_h / 2 - 0.002], **tkw)  # fmt: skip
        handle = tray.add("body", name="handle", pos=[-hx - w / 2, 0, front_h - 0.002])
        handle.add("geom", name="handle", type="box", size=self.handle_half, pos=[0, 0, self.handle_half[2]],
                   rgba=COLORS["gray"], mass=0.02, **_FIX_KW)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Button(SceneObject):
    """A push button (fixture): a housing with a spring-loaded cap on a vertical slide joint.

    Joint ``press`` (``"<name>_press"``, 0 = up .. ``travel`` = fully pressed); ``Pressed`` latches the
    deepest press since reset (the spring pushes the cap back up). Part ``cap``.
    """

    housing_half: tuple[float, float, float] = (0.04, 0.04, 0.015)
    cap_radius: float = 0.022
    cap_half_height: float = 0.01
    travel: float = 0.012
    stiffness: float = 300.0
    cap_rgba: Rgba = COLORS["red"]

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "fixed", True)

    @property
    def half_extents(self):
        hx, hy, hz = self.housing_half
        return (hx, hy, hz + self.cap_half_height)

    @property
    def joints(self):
        return ("press",)

    @property
    def parts(self):
        return ("cap",)

    @property
    def cap_top_z(self) -> float:
        """Height of the (released) cap's top above the button origin."""
        return 2 * self.housing_half[2] + 2 * self.cap_half_height

    def _populate(self, root):
        hx, hy, hz = self.housing_half
        root.worldbody.add("geom", name="housing", type="box", size=self.housing_half, pos=[0, 0, hz],
                           rgba=self.rgba, **_FIX_KW)  # fmt: skip
        cap = root.worldbody.add("body", name="cap", pos=[0, 0, 2 * hz])
        cap.add("joint", name="press", type="slide", axis=[0, 0, -1], range=[0, self.travel], limited=True,
                stiffness=self.stiffness, springref=0.0, damping=3.0, armature=0.01)  # fmt: skip
        cap.add("geom", name="cap", type="cylinder", size=[self.cap_radius, self.cap_half_height],
                pos=[0, 0, self.cap_half_height], rgba=self.cap_rgba, mass=0.02, **_FIX_KW)  # fmt: skip
