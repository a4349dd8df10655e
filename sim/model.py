"""The MS DanceR MJCF model shipped with the package, for MuJoCo and MJX."""

from __future__ import annotations

import functools
import importlib.resources

import mujoco

ASSET = "ms_dancer.xml"


@functools.lru_cache(maxsize=None)
def mj_model() -> mujoco.MjModel:
    """The native model (cached; treat as read-only)."""
    xml = importlib.resources.files("sim").joinpath("assets", ASSET).read_text()
    return mujoco.MjModel.from_xml_string(xml)


def ids(model: mujoco.MjModel | None = None) -> dict[str, int]:
    m = model or mj_model()
    return {
        "upper": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "upper"),
        "ft_force": m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")],
        "ft_torque": m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")],
    }


@functools.lru_cache(maxsize=None)
def mjx_model():
    from mujoco import mjx

    return mjx.put_model(mj_model())
