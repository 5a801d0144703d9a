"""The robot-side package ``packages/brs-jax-client``: it declares numpy, msgpack and websockets only, imports
nothing else outside the standard library, and works in an empty virtual environment without JAX.

Offline by design: the empty venv gets the package's modules copied into its site-packages (what installing
this pure-Python wheel does) and only the three dependencies, linked from this environment through a
``.pth`` file; nothing is downloaded, so no build backend is needed (``scripts/setup.sh`` pip-installs the
package itself)."""

from __future__ import annotations

import ast
import importlib
import os
import shutil
import subprocess
import sys
import tomllib
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "packages" / "brs-jax-client"
DEPENDENCIES = ("numpy", "msgpack", "websockets")


def _requirement_name(req: str) -> str:
    for i, ch in enumerate(req):
        if not (ch.isalnum() or ch in "-_."):
            return req[:i]
    return req


def test_the_package_declares_only_numpy_msgpack_and_websockets():
    project = tomllib.loads((PACKAGE / "pyproject.toml").read_text())["project"]
    assert project["name"] == "brs-jax-client"
    assert sorted(_requirement_name(r) for r in project["dependencies"]) == sorted(DEPENDENCIES)
    main = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert f"brs-jax-client=={project['version']}" in main["dependencies"]  # the main package depends on it


def test_the_package_imports_only_the_standard_library_and_its_dependencies():
    allowed = set(sys.stdlib_module_names) | set(DEPENDENCIES) | {"brs_jax_client"}
    for path in sorted((PACKAGE / "brs_jax_client").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                assert name.split(".")[0] in allowed, f"{path.name} imports {name}"


def _link_dependencies(target: Path) -> None:
    """Symlink the three dependencies (and their bundled shared libraries, e.g. ``numpy.libs``) from this
    environment into ``target``."""
    target.mkdir()
    for name in DEPENDENCIES:
        pkg_dir = Path(importlib.import_module(name).__file__).parent
        for entry in pkg_dir.parent.iterdir():
            if entry.name == name or (entry.name.startswith(f"{name}.") and entry.name.endswith(".libs")):
                os.symlink(entry, target / entry.name)


def test_the_package_works_in_an_empty_venv_without_jax(tmp_path):
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False, system_site_packages=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site = Path(
        subprocess.run(
            [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True, env={"PATH": os.environ.get("PATH", "")}, timeout=30,
        ).stdout.strip()
    )  # fmt: skip
    shutil.copytree(PACKAGE / "brs_jax_client", site / "brs_jax_client")
    _link_dependencies(tmp_path / "deps")
    (site / "deps.pth").write_text(f"{tmp_path / 'deps'}\n")
    code = """
import sys
import numpy as np
import brs_jax_client
from brs_jax_client import protocol
from brs_jax_client.client import AsyncChunkRunner, ChunkScheduler, PolicyClient
from brs_jax_client.rate import RateLoop

a = np.arange(6, dtype=np.float32).reshape(2, 3)
msg = protocol.unpack(protocol.pack({"type": protocol.INFER, "obs": protocol.encode_observation({"x": a})}))
assert np.array_equal(protocol.decode_arrays(msg["obs"], "obs")["x"], a)
sched = ChunkScheduler(4, 0.1)
sched.begin({"torso": np.zeros((4, 4))}, 0.05)
assert sched.step(0, in_flight=False).index == 0
PolicyClient("ws://127.0.0.1:1")  # constructing connects lazily
import websockets.sync.client  # what PolicyClient opens connections with
bad = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "flax", "brs_jax", "mujoco"))
assert not bad, bad
try:
    import jax
except ModuleNotFoundError:
    pass
else:
    raise AssertionError("jax is importable in the client's venv")
print("ok", brs_jax_client.__version__)
"""
    # A clean environment: no PYTHONPATH pointing at this checkout (brs_jax) or at this venv's packages (jax).
    out = subprocess.run(
        [python, "-c", code], capture_output=True, text=True, env={"PATH": os.environ.get("PATH", "")},
        cwd=tmp_path, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok 0.1.0"
