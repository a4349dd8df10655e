"""The MS DanceR MJCF model shipped with the package, for MuJoCo and MJX, and the geometry the
controller reads from it.

Every number the controller needs about the robot's body (where the hold site is, where the
upper body's centre of mass is) is read from the *compiled* model, as MJX's own code reads
``site_pos``/``xipos``, so editing the MJCF can never leave the controller with stale copies.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import importlib.resources
import io
import sys

import mujoco
import numpy as np

__all__ = ["ASSET", "Geometry", "for_mjx", "geometry", "ids", "mj_model", "mjx", "mjx_model"]

ASSET = "ms_dancer.xml"

_ON_AXIS_TOL = 1e-9  # m: "on the base's x axis" / "on the yaw axis", up to float64 round-off


@functools.cache
def mjx():
    """``mujoco.mjx``, imported once with its optional-backend probe kept out of the user's output.

    Importing MJX probes for NVIDIA Warp (an optional GPU backend this simulator does not use)
    and, where it is absent, *prints* ``Failed to import warp: No module named 'warp'`` to
    stdout. That line is dropped; anything else the import prints still reaches stdout.
    """
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx as module
    rest = [line for line in buf.getvalue().splitlines(keepends=True)
            if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp"))]
    sys.stdout.write("".join(rest))
    return module


@functools.cache
def mj_model() -> mujoco.MjModel:
    """The native model (cached; treat as read-only)."""
    xml = importlib.resources.files("danceestim.sim").joinpath("assets", ASSET).read_text()
    return mujoco.MjModel.from_xml_string(xml)


def _id(m: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = int(mujoco.mj_name2id(m, kind, name))
    if i < 0:
        raise ValueError(f"the model has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
    return i


def ids(model: mujoco.MjModel | None = None) -> dict[str, int]:
    """Indices of the upper body (``xfrc_applied`` row) and of the F/T sensor's readings."""
    m = model or mj_model()
    return {
        "upper": _id(m, mujoco.mjtObj.mjOBJ_BODY, "upper"),
        "ft_force": int(m.sensor_adr[_id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")]),
        "ft_torque": int(m.sensor_adr[_id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")]),
    }


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Where the dance hold acts on the robot, read from a compiled model (metres).

    Hashable, so jitted code takes it as a static argument: its numbers are constants of the
    compiled program, exactly as module-level constants were.

    Attributes:
        hold_offset: horizontal distance of the ``hold`` site in front of the base's yaw axis
            (along the base's forward x axis).
        hold_height: height of the ``hold`` site above the floor.
        upper_com_height: height of the upper body's centre of mass (``xipos``, where
            ``xfrc_applied`` acts), which lies on the yaw axis.
    """

    hold_offset: float
    hold_height: float
    upper_com_height: float

    @property
    def rot_stiffness_arm(self) -> float:
        """m^2: rotational arm stiffness per unit linear arm stiffness, ``hold_offset**2`` (the
        hands hold the robot ``hold_offset`` off its centre)."""
        return self.hold_offset**2

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> Geometry:
        """Read the geometry from ``model`` at its reference pose (``qpos0``, after
        ``mj_forward``).

        Raises:
            ValueError: the model lacks the ``yaw`` joint, ``upper`` body or ``hold`` site, the
                hold site is not on the base's forward axis, or the upper body's centre of mass
                is off the yaw axis (the controller's planar formulas assume both).
        """
        d = mujoco.MjData(model)
        mujoco.mj_forward(model, d)
        axis = d.xanchor[_id(model, mujoco.mjtObj.mjOBJ_JOINT, "yaw")]
        hold = d.site_xpos[_id(model, mujoco.mjtObj.mjOBJ_SITE, "hold")]
        com = d.xipos[_id(model, mujoco.mjtObj.mjOBJ_BODY, "upper")]
        x, y = hold[0] - axis[0], hold[1] - axis[1]
        if abs(y) > _ON_AXIS_TOL or x <= 0.0:
            raise ValueError(f"the hold site must lie in front of the base on its x axis, got offset ({x:g}, {y:g}) m")
        off = com[:2] - axis[:2]
        if np.any(np.abs(off) > _ON_AXIS_TOL):
            raise ValueError(f"the upper body's centre of mass must lie on the yaw axis, got offset {off.tolist()} m")
        return cls(hold_offset=float(x), hold_height=float(hold[2]), upper_com_height=float(com[2]))


@functools.cache
def geometry() -> Geometry:
    """The geometry of the packaged model (:func:`mj_model`), computed once."""
    return Geometry.from_model(mj_model())


def for_mjx(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``model`` with the options that make MJX cheaper and change nothing MuJoCo
    computes for it.

    * ``jacobian = sparse``: MJX then factors the mass matrix with the sparse ``L^T D L`` that
      MuJoCo always uses (its dense default is a LAPACK Cholesky call per world and step);
      without constraint rows the Jacobian setting has no other effect.
    * ``eulerdamp`` disabled when no DOF has damping: MuJoCo's ``mj_Euler`` skips implicit
      damping then anyway, while MJX's ``euler`` would refactor ``M + h diag(0)``.
    """
    m = copy.copy(model)
    m.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    if not np.any(m.dof_damping > 0):
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    return m


@functools.cache
def mjx_model():
    """The packaged model on MJX (:func:`for_mjx` of :func:`mj_model`; cached)."""
    return mjx().put_model(for_mjx(mj_model()))
