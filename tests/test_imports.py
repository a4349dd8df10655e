"""What importing the project loads, checked in one fresh process (a test process has loaded
everything already): ``import danceestim`` changes nothing, the library and ``danceestim.io``
stay light, no library module pulls in MuJoCo, the simulator or the experiments, and importing
MJX prints nothing."""

import json
import subprocess
import sys

import pytest

_PROBE = """
import importlib, json, os, pkgutil, sys
out = {}
before = dict(os.environ)
import danceestim
out["plain_import"] = {"environ_changed": dict(os.environ) != before, "jax": "jax" in sys.modules}
import danceestim.hmm, danceestim.io
out["light"] = sorted(m for m in ("rosbags", "pyarrow", "mujoco") if m in sys.modules)
apps = ("danceestim.sim", "danceestim.experiments")
mods = [m.name for m in pkgutil.walk_packages(danceestim.__path__, "danceestim.") if not m.name.startswith(apps)]
for m in mods:
    importlib.import_module(m)
out["library_modules"] = len(mods)
out["library_pulls"] = sorted(m for m in sys.modules if m.split(".")[0] == "mujoco" or m.startswith(apps))
from danceestim.sim.model import mjx, mjx_model
mjx(); mjx_model()
with open(sys.argv[1], "w") as fh:
    json.dump(out, fh)
"""


@pytest.fixture(scope="module")
def probe(tmp_path_factory):
    path = tmp_path_factory.mktemp("imports") / "out.json"
    res = subprocess.run([sys.executable, "-c", _PROBE, str(path)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return json.loads(path.read_text()), res.stdout


def test_import_danceestim_changes_nothing(probe):
    """``import danceestim`` alone sets no environment variable (no XLA flag) and loads no JAX:
    a script's ``danceestim.setup()`` that follows still comes before JAX starts."""
    assert probe[0]["plain_import"] == {"environ_changed": False, "jax": False}


def test_import_stays_light(probe):
    """``import danceestim`` (with ``hmm`` and ``io``) loads neither the bag and Parquet readers nor MuJoCo."""
    assert probe[0]["light"] == []


def test_library_never_imports_mujoco_or_sim(probe):
    """Every library submodule imported: neither mujoco nor the simulator (or the experiments) loads."""
    out = probe[0]
    assert out["library_modules"] >= 15 and out["library_pulls"] == [], out


def test_importing_mjx_prints_nothing(probe):
    """MJX's probe for the optional Warp backend prints a line to stdout when Warp is absent;
    the simulator keeps it out of the user's output (the whole probe process prints nothing)."""
    assert probe[1] == ""
