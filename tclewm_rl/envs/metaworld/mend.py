"""The one mend Meta-World 3.1.1 needs on MuJoCo 4: the mocap weld's ``eq_data`` row.

Meta-World 3.1.1 pins ``mujoco==3.3.0``; we pin 4.0.1 and install Meta-World without its pin
(``scripts/setup.sh``). One line of it then breaks: ``SawyerMocapBase.reset_mocap_welds``, called
from every env's ``__init__``, assigns an 11-value array to ``model.eq_data[i]``, and MuJoCo 4 made
that row 12 long (``mjNEQDATA``), so building any Meta-World env raises
``ValueError: could not broadcast input array from shape (11,) into shape (12,)``.

The 11 values are a weld's anchor (3), relative position (3), relative quaternion (4) and torque
scale (1): Meta-World welds the hand to the mocap body with no offset and a torque scale of 5. MuJoCo
4 appends one value, which its compiler sets to 0 when a weld's ``relpose`` is given explicitly and
to 1 when it is left to be read from the initial pose (measured: ``tests/envs/test_metaworld.py``
compiles both); Meta-World's intent is an explicit relative pose, so the mend writes 0 there. The
expert success is the same with 0 or 1 (a passing check, not a reason), which is why the choice
follows the compiler rather than the outcome.

The mend is a method on a subclass of Meta-World's own env class (:func:`mended_class`), never an
edit inside site-packages, and refuses a row length it does not know (a later Meta-World or MuJoCo
that changes the layout again fails here, loudly, instead of welding the hand somewhere else).
"""

from __future__ import annotations

import functools

import numpy as np

from tclewm_rl.errors import TclewmError

# Meta-World 3.1.1's weld row (sawyer_xyz_env.py, SawyerMocapBase.reset_mocap_welds):
# anchor (3), relpos (3), relquat (4; -1 0 0 0 is the identity rotation), torquescale (1).
METAWORLD_WELD_DATA = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0)
# MuJoCo 4's 12th value: 0 = relpose given explicitly (what the compiler writes for an explicit relpose).
MUJOCO4_EXPLICIT_RELPOSE = 0.0


class MetaWorldMendError(TclewmError, RuntimeError):
    """Meta-World's weld data no longer has a layout this mend knows."""


def weld_row(length: int) -> np.ndarray:
    """The weld row Meta-World means, laid out for an ``eq_data`` row of ``length`` values.

    Examples:
        >>> weld_row(12).tolist()[-2:]
        [5.0, 0.0]
        >>> weld_row(11).shape
        (11,)
        >>> try:
        ...     weld_row(13)
        ... except MetaWorldMendError as e:
        ...     print(str(e)[:60])
        Meta-World's mocap weld mend knows eq_data rows of 11 (MuJoC
    """
    if length == len(METAWORLD_WELD_DATA):
        return np.array(METAWORLD_WELD_DATA)
    if length == len(METAWORLD_WELD_DATA) + 1:
        return np.array((*METAWORLD_WELD_DATA, MUJOCO4_EXPLICIT_RELPOSE))
    raise MetaWorldMendError(
        f"Meta-World's mocap weld mend knows eq_data rows of 11 (MuJoCo 3) or 12 (MuJoCo 4) "
        f"values, this MuJoCo has {length}; check tclewm_rl/envs/metaworld/mend.py against the new "
        "MuJoCo's weld layout (mjNEQDATA) before using Meta-World with it"
    )


def reset_mocap_welds(self) -> None:
    """``SawyerMocapBase.reset_mocap_welds`` with the row laid out for this MuJoCo (module docstring)."""
    import mujoco

    model = self.model
    if model.nmocap == 0 or model.eq_data is None:
        return
    row = weld_row(model.eq_data.shape[1])
    for i in range(model.neq):
        if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            model.eq_data[i] = row


@functools.cache
def mended_class(cls: type) -> type:
    """``cls`` (a Meta-World env class) with :func:`reset_mocap_welds` in place of its own."""
    if not callable(getattr(cls, "reset_mocap_welds", None)):
        raise MetaWorldMendError(
            f"{cls.__name__} has no reset_mocap_welds method to mend; this Meta-World is not "
            "the 3.1.1 that tclewm_rl/envs/metaworld/mend.py was written for"
        )
    attrs = {"reset_mocap_welds": reset_mocap_welds, "__module__": __name__}
    return type(f"Mended{cls.__name__}", (cls,), attrs)
