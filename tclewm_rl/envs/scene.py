"""The table-top scene: table, floor, lights, the fixed ``agentview`` camera and render settings.

World frame: the robot base sits at the origin on the table surface (``z = 0``), facing +x. The
usable workspace is ``x in [0.35, 0.72]``, ``y in [-0.30, 0.30]`` (closer than ~0.35 m to the base
some horizontal tool poses have no IK solution).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from dm_control import mjcf

TABLE_HALF = (0.45, 0.55, 0.025)  # x, y, z half sizes of the table top [m]
TABLE_CENTER_X = 0.45
TABLE_TOP_Z = 0.0
WORKSPACE = ((0.35, 0.72), (-0.30, 0.30))  # x range, y range where objects may be placed
PHYSICS_TIMESTEP = 0.005
CONTROL_SUBSTEPS = 10  # 10 x 5 ms = 50 ms: 20 Hz control


@dataclasses.dataclass
class RenderConfig:
    """Rendering settings. The defaults are the fast ones (the issue's "fast render settings").

    Attributes:
        shadows: cast shadows (costly on a software renderer).
        reflections: reflective table/floor materials.
        multisamples: MSAA samples for offscreen rendering (0 = off).

    Examples:
        >>> RenderConfig().shadows
        False
        >>> RenderConfig(multisamples=-1)
        Traceback (most recent call last):
        ...
        ValueError: multisamples=-1 must be >= 0
    """

    shadows: bool = False
    reflections: bool = False
    multisamples: int = 0

    def __post_init__(self):
        if self.multisamples < 0:
            raise ValueError(f"multisamples={self.multisamples} must be >= 0")


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> list[float]:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` (MuJoCo cameras look along -z).

    Examples:
        >>> [round(v, 3) + 0.0 for v in look_at_xyaxes((0, -1, 0), (0, 0, 0))]
        [1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    """
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return [float(v) for v in (*x, *y)]


AGENTVIEW_POS = (1.0, -0.32, 0.5)
AGENTVIEW_TARGET = (0.52, 0.0, 0.05)


def build_arena(render: RenderConfig | None = None, *, max_image_size: int = 256) -> mjcf.RootElement:
    """Empty scene with table, floor, lights and the ``agentview`` camera; attach robot/objects to it.

    Examples:
        >>> arena = build_arena()
        >>> arena.find("camera", "agentview") is not None
        True
    """
    render = render or RenderConfig()
    root = mjcf.RootElement(model="tabletop")
    root.compiler.angle = "radian"
    root.option.timestep = PHYSICS_TIMESTEP
    root.option.integrator = "implicitfast"
    root.option.cone = "elliptic"
    root.option.impratio = 10
    root.option.flag.nativeccd = "disable"
    vis = root.visual
    vis.quality.shadowsize = 2048 if render.shadows else 0
    vis.quality.offsamples = render.multisamples
    vis.map.znear = 0.01
    getattr(vis, "global").offwidth = max_image_size
    getattr(vis, "global").offheight = max_image_size
    vis.headlight.ambient = [0.45, 0.45, 0.45]
    vis.headlight.diffuse = [0.5, 0.5, 0.5]
    vis.headlight.specular = [0.0, 0.0, 0.0]
    refl = 0.3 if render.reflections else 0.0
    root.asset.add(
        "texture", name="grid", type="2d", builtin="checker", rgb1=[0.42, 0.44, 0.47],
        rgb2=[0.36, 0.38, 0.41], width=256, height=256,
    )  # fmt: skip
    root.asset.add("material", name="floor", texture="grid", texrepeat=[6, 6], reflectance=refl)
    root.asset.add("material", name="table", rgba=[0.62, 0.5, 0.38, 1], reflectance=refl)
    root.asset.add("material", name="leg", rgba=[0.3, 0.25, 0.2, 1])
    wb = root.worldbody
    wb.add("light", name="top", pos=[0.5, 0, 1.6], dir=[0, 0, -1], directional=True,
           diffuse=[0.55, 0.55, 0.55], castshadow=render.shadows)  # fmt: skip
    wb.add("geom", name="floor", type="plane", size=[3, 3, 0.1], pos=[0, 0, -0.75],
           material="floor", contype=1, conaffinity=1)  # fmt: skip
    # Stiff table contact (solref at the 2*dt limit, hard solimp): keeps objects pressed by the arm
    # from sinking into the table top (the prototype saw ~1 cm penetration with default contacts).
    wb.add("geom", name="table", type="box", size=TABLE_HALF,
           pos=[TABLE_CENTER_X, 0, TABLE_TOP_Z - TABLE_HALF[2]], material="table",
           solref=[2 * PHYSICS_TIMESTEP, 1], solimp=[0.99, 0.999, 0.001], friction=[1.0, 0.005, 0.0001],
           condim=3, contype=1, conaffinity=1)  # fmt: skip
    for sx in (-1, 1):
        for sy in (-1, 1):
            wb.add("geom", name=f"leg_{sx}_{sy}", type="box", size=[0.03, 0.03, 0.36],
                   pos=[TABLE_CENTER_X + sx * (TABLE_HALF[0] - 0.05), sy * (TABLE_HALF[1] - 0.05), -0.41],
                   material="leg", contype=0, conaffinity=0)  # fmt: skip
    wb.add("camera", name="agentview", pos=AGENTVIEW_POS,
           xyaxes=look_at_xyaxes(AGENTVIEW_POS, AGENTVIEW_TARGET), fovy=45)  # fmt: skip
    return root
