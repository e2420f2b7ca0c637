"""End-effector delta controller: one damped-least-squares IK step per control step, then a joint
position servo on top of the arm's velocity actuators at every physics substep.

Per control step (20 Hz) for the action ``a = (dpos[3], drot[3], grip)`` in ``[-1, 1]``:

1. ``dx = (a[:3] * max_dpos, a[3:6] * max_drot)``: world-frame translation of the tool point and
   world-frame axis-angle rotation of the tool frame.
2. ``dq = J^T (J J^T + lambda^2 I)^-1 dx`` with ``J`` the 6x6 Jacobian of the tool point ``tcp``.
3. Uniform scaling ``s = min(1, min_i 0.8 vmax_i dt_ctrl / |dq_i|)``: the whole joint step shrinks
   together so the Cartesian path keeps its direction (scaling joints one by one let a lagging
   wrist bend the path by up to 7 cm in the prototype). Here the bound is applied to the total
   joint step ``carry + s dq`` (see 4), so a step never asks more than the velocity limits allow.
4. ``q_des = clip(q + carry + s dq, limits -+ 0.05 rad)`` for limited joints, where
   ``carry = clip(q_des_prev - q, +-0.8 vmax dt_ctrl)`` is the part of the previous step the joints
   have not finished yet (the servo lags ~20 % per step). Carrying it over makes the tool end where
   the actions said (settled error ~0.1 mm) instead of silently losing the lag at every step; the
   clip bounds wind-up when the arm is blocked (e.g. pressing on the table) to one step's worth.

Per physics substep (200 Hz): ``ctrl = clip(kp_joint (q_des - q), +-vmax)`` (velocity actuators with
gravity compensation, so this is a well damped P servo). Fingers get a position target
``opening = 0.045 (1 - grip) / 2`` each (``-1`` open, ``+1`` closed).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from tclewm_rl.envs import robot as robot_lib


@dataclasses.dataclass
class ControllerConfig:
    """Controller parameters (defaults are the measured prototype values).

    Attributes:
        max_dpos: translation per control step at ``|a| = 1`` [m].
        max_drot: rotation per control step at ``|a| = 1`` [rad].
        damping: DLS damping ``lambda`` (the system solved is ``J J^T + lambda^2 I``).
        kp_joint: inner-loop joint position gain [1/s].
        vel_scale: fraction of the joint velocity limit one IK step may ask for.
        limit_margin: joint targets stay this far inside the joint limits [rad].

    Examples:
        >>> ControllerConfig().max_dpos
        0.015
        >>> ControllerConfig(damping=0.0)
        Traceback (most recent call last):
        ...
        ValueError: damping=0.0 must be > 0
    """

    max_dpos: float = 0.015
    max_drot: float = 0.15
    damping: float = 0.05
    kp_joint: float = 30.0
    vel_scale: float = 0.8
    limit_margin: float = 0.05

    def __post_init__(self):
        for f in ("max_dpos", "max_drot", "damping", "kp_joint", "vel_scale"):
            v = getattr(self, f)
            if not v > 0:
                raise ValueError(f"{f}={v} must be > 0")
        if self.limit_margin < 0:
            raise ValueError(f"limit_margin={self.limit_margin} must be >= 0")


class EEDeltaController:
    """Turns normalized 7-D EE-delta actions into arm/finger actuator commands.

    Args:
        model, data: the compiled MuJoCo model and its data.
        names: robot names in the compiled model.
        config: :class:`ControllerConfig`.
        control_dt: duration of one control step [s].

    Examples:
        >>> import numpy as np
        >>> from tclewm_rl.envs.core import TableTopSim
        >>> from tclewm_rl.envs.registry import get_task
        >>> sim = TableTopSim(get_task("smoke", "pick_place_bowl"), cameras=())
        >>> sim.reset(np.random.default_rng(0))
        >>> sim.controller.set_action(np.array([0.2, 0, 0, 0, 0, 0, 1.0]))
        >>> sim.controller.finger_target  # closed
        0.0
    """

    def __init__(self, model, data, names: robot_lib.RobotNames, config: ControllerConfig, control_dt: float):
        self.model, self.data, self.config, self.control_dt = model, data, config, control_dt
        self.joint_ids = np.array([model.joint(n).id for n in names.arm_joints])
        self.qadr = model.jnt_qposadr[self.joint_ids]
        self.dofadr = model.jnt_dofadr[self.joint_ids]
        self.act_ids = np.array([model.actuator(n).id for n in names.arm_actuators])
        self.finger_act_ids = np.array([model.actuator(n).id for n in names.finger_actuators])
        self.finger_qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in names.finger_joints])
        self.site_id = model.site(names.tcp_site).id
        self.vmax = model.actuator_ctrlrange[self.act_ids, 1].copy()
        limited = model.jnt_limited[self.joint_ids].astype(bool)
        rng = model.jnt_range[self.joint_ids]
        m = config.limit_margin
        self.q_lo = np.where(limited, rng[:, 0] + m, -np.inf)
        self.q_hi = np.where(limited, rng[:, 1] - m, np.inf)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self.q_des = data.qpos[self.qadr].copy()
        self.finger_target = robot_lib.FINGER_RANGE[1]

    def reset(self) -> None:
        """Hold the current configuration, gripper open."""
        self.q_des = self.data.qpos[self.qadr].copy()
        self.finger_target = robot_lib.FINGER_RANGE[1]
        self.data.ctrl[self.act_ids] = 0.0
        self.data.ctrl[self.finger_act_ids] = self.finger_target

    def set_action(self, action: np.ndarray) -> None:
        """Compute the new joint targets from a normalized action (already validated, in [-1, 1])."""
        cfg = self.config
        dx = np.empty(6)
        dx[:3] = action[:3] * cfg.max_dpos
        dx[3:] = action[3:6] * cfg.max_drot
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site_id)
        jac = np.concatenate([self._jacp[:, self.dofadr], self._jacr[:, self.dofadr]])  # [6, 6]
        jjt = jac @ jac.T + (cfg.damping**2) * np.eye(6)
        dq = jac.T @ np.linalg.solve(jjt, dx)
        q = self.data.qpos[self.qadr]
        step_max = cfg.vel_scale * self.vmax * self.control_dt
        carry = np.clip(self.q_des - q, -step_max, step_max)
        # largest uniform s in [0, 1] with |carry_i + s dq_i| <= step_max_i for every joint
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(dq > 0, step_max - carry, -step_max - carry) / dq
        room = np.where(np.abs(dq) > 1e-12, room, np.inf)
        s = float(np.clip(room.min(), 0.0, 1.0))
        self.q_des = np.clip(q + carry + s * dq, self.q_lo, self.q_hi)
        grip = float(action[6])
        self.finger_target = robot_lib.FINGER_RANGE[1] * (1.0 - grip) / 2.0

    def apply(self) -> None:
        """Inner loop, call before every physics substep."""
        q = self.data.qpos[self.qadr]
        self.data.ctrl[self.act_ids] = np.clip(self.config.kp_joint * (self.q_des - q), -self.vmax, self.vmax)
        self.data.ctrl[self.finger_act_ids] = self.finger_target
