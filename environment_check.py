#!/usr/bin/env python3
"""Check that this machine can run priors3d, and say how to fix what is missing.

Usage::

    make check                      (runs .venv/bin/python environment_check.py)
    python environment_check.py [--json] [--repo PATH]

Started by another interpreter than the checkout's own virtual environment (say the system
``python3``, which lacks the packages) while a ``.venv`` exists beside this script, the script re-runs
itself with ``.venv/bin/python`` and the same arguments (``os.execv``) and says so in one line (on
stderr with ``--json``, so that stdout stays one JSON document). Without a ``.venv`` it checks the
interpreter that started it.

Each check returns one :class:`Result` (name, status, detail, fix). The statuses are

- ``OK``:   works as the project expects;
- ``WARN``: works, but differs from what the project tested (another package version, an extra
  JupyterLab extension, ...); a warning never makes the check fail;
- ``FAIL``: something the notebooks or tests need is broken; the ``fix`` column says what to run.

The exit status is 1 when any check FAILs and 0 otherwise (2 for a bad ``--repo``). ``--json`` prints
``{"ok": bool, "repo": str, "checks": [{"name", "status", "detail", "fix"}, ...]}`` and nothing else on
stdout: whatever the imported packages print while they load is sent to stderr.

The checks:

1. ``python``: the interpreter is Python >= 3.11 (and, when the checkout has a ``.venv``, a warning if
   this is another interpreter).
2. ``package <name>``: every requirement of ``requirements.txt`` is installed at its pinned version
   (read with :mod:`importlib.metadata`; another version is WARN, a missing one FAIL) and imports.
3. ``priors3d``: the project's own package imports (and comes from this checkout's ``lib/``).
4. ``torch runtime``: torch's version, thread count, device and torch.distributed backends (a WARN
   without gloo, which torchrun training on the CPU needs).
5. ``open3d runtime``: open3d imports and builds a point cloud; a missing libusb gets its apt-get fix.
6. ``pyvista render``: pyvista renders a sphere off-screen to a PNG, in a child process with a
   timeout (a crashing GL stack cannot take this script down); the PNG must exist and not be blank.
7. ``jupyter kernel``: the Jupyter kernel ``priors3d`` is registered (and runs this interpreter).
8. ``jupyterlab clean start``: no ``dash-jupyterlab*.tgz`` under ``sys.prefix/share/jupyter/lab/
   extensions`` (it makes JupyterLab ask for a rebuild at every start).
9. ``data_small``: every file that ``data_small/MANIFEST.json`` lists exists with its size and sha256.

Everything up to the report uses the standard library alone, so the script still runs, and reports,
when packages are missing: each check imports what it needs lazily and turns any exception into a FAIL
line. Version pins are compared without the local label (torch's ``2.13.0+cpu`` matches ``2.13.0``).
Environment markers (``; python_version < ...``) in requirements.txt are not evaluated, and extras such
as ``[jupyter]`` are stripped (the packages an extra pulls in are not checked one by one).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
from dataclasses import asdict, dataclass
from pathlib import Path

OK, WARN, FAIL = "OK", "WARN", "FAIL"
#: Set in the environment of the re-run in .venv (so that a .venv that is not one cannot loop).
RERUN_ENV = "PRIORS3D_ENV_CHECK_RERUN"
MIN_PYTHON = (3, 11)
KERNEL_NAME = "priors3d"
RENDER_TIMEOUT_S = 90

FIX_PACKAGES = ".venv/bin/pip install -r requirements.txt (make setup installs them only into a new .venv)"
FIX_PRIORS3D = "pip install -e . (from the repository root; `make setup` does it)"
FIX_KERNEL = f"make setup (or python -m ipykernel install --sys-prefix --name {KERNEL_NAME})"
FIX_DATA = "python -m priors3d make-sample --out data_small (regenerates it) or git checkout data_small"
FIX_RENDER = (
    "VTK's wheel renders off-screen with EGL (Debian/Ubuntu: apt-get install -y libegl1) or with "
    "OSMesa (apt-get install -y libosmesa6, then VTK_DEFAULT_OPENGL_WINDOW=vtkOSOpenGLRenderWindow), "
    "or run where a display is available (DISPLAY set)"
)

# Distribution names (as in requirements.txt) whose import name differs. Names not listed here are
# looked up in the distribution's top_level.txt, and then imported with '-' replaced by '_'.
IMPORT_NAMES = {
    "scikit-image": "skimage",
    "scikit-learn": "sklearn",
    "pyvista": "pyvista",
    "open3d": "open3d",
    "vtk": "vtk",
    "ipykernel": "ipykernel",
    "ipywidgets": "ipywidgets",
    "nbformat": "nbformat",
    "nbval": "nbval",
    "papermill": "papermill",
    "jupyterlab": "jupyterlab",
    "pillow": "PIL",
    "pyyaml": "yaml",
    "opencv-python": "cv2",
    "opencv-python-headless": "cv2",
    "beautifulsoup4": "bs4",
}

# Shared libraries that wheels of this stack load at import time, and the Debian package for each.
SYSTEM_LIBRARIES = {
    "libusb-1.0": "libusb-1.0-0",
    "libEGL.so": "libegl1",
    "libGL.so": "libgl1",
    "libgomp.so": "libgomp1",
    "libX11.so": "libx11-6",
}


@dataclass
class Result:
    """The outcome of one check: ``status`` is OK, WARN or FAIL; ``fix`` is empty when OK."""

    name: str
    status: str
    detail: str
    fix: str = ""


# --------------------------------------------------------------------------------------- helpers


def _import_module(name: str):
    """Import a module by name (one place, so tests can replace it)."""
    return importlib.import_module(name)


def _is_root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0


def _python_version() -> tuple:
    return tuple(sys.version_info[:3])


def _one_line(exc: BaseException, limit: int = 200) -> str:
    """An exception as one short line: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    message = text[0] if text else ""
    line = f"{type(exc).__name__}: {message}" if message else type(exc).__name__
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _import_failure_fix(exc: BaseException) -> str:
    """The fix for a failed import: a system package when a shared library is missing, else setup."""
    text = f"{exc!r} {exc}"
    for library, package in SYSTEM_LIBRARIES.items():
        if library.lower() in text.lower():
            prefix = "" if _is_root() else "sudo "
            return f"{prefix}apt-get install -y {package} (system library {library} is missing)"
    return FIX_PACKAGES


def _try_import(module: str):
    """Import ``module``; returns (module, None) or (None, exception). Never raises."""
    try:
        return _import_module(module), None
    except (Exception, SystemExit) as exc:  # an import may fail in any way; report, do not crash
        return None, exc


# ---------------------------------------------------------------------------------- requirements


@dataclass
class Requirement:
    """One line of requirements.txt: a distribution name and its version specifiers ('' if none)."""

    name: str
    specifier: str
    line: str


_REQUIREMENT = re.compile(r"^([A-Za-z0-9](?:[A-Za-z0-9._-]*[A-Za-z0-9])?)\s*(\[[^\]]*\])?\s*(.*)$")


def parse_requirements(path: Path) -> list:
    """The requirements of a requirements.txt, in file order.

    Blank lines, comments (whole-line and trailing `` # ...``) and pip options (``-r``, ``-e``,
    ``--index-url``...) are skipped; extras (``pyvista[jupyter]``) and environment markers are dropped;
    ``name @ url`` keeps the name with no version.
    """
    requirements = []
    for raw in Path(path).read_text(encoding="utf-8").splitlines():
        line = re.sub(r"(^|\s)#.*$", "", raw).strip()
        if not line or line.startswith("-"):
            continue
        line = line.split(";", 1)[0].strip()
        match = _REQUIREMENT.match(line)
        if not match:
            continue
        name, _extras, rest = match.groups()
        rest = rest.strip()
        specifier = "" if rest.startswith("@") else rest.replace(" ", "")
        requirements.append(Requirement(name=name, specifier=specifier, line=raw.strip()))
    return requirements


def _normalise_name(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _release(version: str):
    """The numeric release of a version as a tuple with trailing zeros dropped, or None."""
    version = version.split("+", 1)[0].strip().lower()
    if version.startswith("v"):
        version = version[1:]
    if not re.fullmatch(r"\d+(\.\d+)*", version):
        return None
    parts = [int(p) for p in version.split(".")]
    while len(parts) > 1 and parts[-1] == 0:
        parts.pop()
    return tuple(parts)


def _same_version(installed: str, wanted: str) -> bool:
    """PEP 440 style equality, ignoring the local label of the installed version (``+cpu``)."""
    if wanted.endswith(".*"):
        prefix = wanted[:-2].split(".")
        return installed.split("+", 1)[0].split(".")[: len(prefix)] == prefix
    a, b = _release(installed), _release(wanted)
    if a is not None and b is not None:
        return a == b
    return installed.split("+", 1)[0].lower() == wanted.split("+", 1)[0].lower()


def version_satisfies(installed: str, specifier: str):
    """Whether ``installed`` meets a specifier such as ``==2.13.0`` or ``>=1.2,<2``.

    Returns True/False, or None when a comparison other than equality involves a version that is not
    purely numeric (this script has no full PEP 440 parser, to stay free of third-party packages).
    """
    if not specifier:
        return True
    for clause in specifier.split(","):
        match = re.fullmatch(r"(===|==|!=|~=|>=|<=|>|<)(.+)", clause.strip())
        if not match:
            return None
        op, wanted = match.groups()
        if op in ("==", "==="):
            ok = _same_version(installed, wanted)
        elif op == "!=":
            ok = not _same_version(installed, wanted)
        else:
            a, b = _release(installed), _release(wanted)
            if a is None or b is None:
                return None
            width = max(len(a), len(b))
            a, b = a + (0,) * (width - len(a)), b + (0,) * (width - len(b))
            if op == "~=":
                upper = _release(".".join(wanted.split(".")[:-1]) or wanted)
                upper = upper[:-1] + (upper[-1] + 1,)
                ok = a >= b and a[: len(upper)] < upper
            else:
                ok = {">=": a >= b, "<=": a <= b, ">": a > b, "<": a < b}[op]
        if not ok:
            return False
    return True


def import_name(distribution: str) -> str:
    """The module to import for a distribution name (see :data:`IMPORT_NAMES`)."""
    key = _normalise_name(distribution)
    if key in IMPORT_NAMES:
        return IMPORT_NAMES[key]
    from importlib import metadata

    try:
        top_level = metadata.distribution(distribution).read_text("top_level.txt") or ""
        names = [n.strip() for n in top_level.split() if n.strip() and not n.startswith("_")]
        if names:
            return names[0]
    except Exception:  # no metadata: fall back to the obvious name
        pass
    return key.replace("-", "_")


def check_requirement(requirement: Requirement) -> Result:
    """One requirement: installed? at the pinned version? does it import?"""
    from importlib import metadata

    name = f"package {requirement.name}"
    wanted = requirement.specifier or "any version"
    try:
        installed = metadata.version(requirement.name)
    except metadata.PackageNotFoundError:
        return Result(name, FAIL, f"not installed (requirements.txt wants {wanted})", FIX_PACKAGES)
    module_name = import_name(requirement.name)
    _module, error = _try_import(module_name)
    if error is not None:
        return Result(name, FAIL, f"{installed} installed but `import {module_name}` fails: "
                      f"{_one_line(error)}", _import_failure_fix(error))
    satisfied = version_satisfies(installed, requirement.specifier)
    if satisfied is False:
        return Result(name, WARN, f"{installed} installed, requirements.txt pins {wanted} (untested "
                      "version)", FIX_PACKAGES)
    note = " (specifier not checked)" if satisfied is None else ""
    return Result(name, OK, f"{installed} (wants {wanted}){note}")


def check_requirements(repo: Path) -> list:
    """Check 2: every requirement of ``repo/requirements.txt``."""
    path = Path(repo) / "requirements.txt"
    try:
        requirements = parse_requirements(path)
    except OSError as exc:
        return [Result("requirements.txt", FAIL, f"cannot read {path}: {_one_line(exc)}",
                       "run from the repository root or pass --repo PATH (or git checkout requirements.txt)")]
    if not requirements:
        return [Result("requirements.txt", FAIL, f"{path} lists no packages", "git checkout requirements.txt")]
    return [check_requirement(r) for r in requirements]


# ---------------------------------------------------------------------------------------- checks


def check_python(repo: Path) -> Result:
    """Check 1: Python >= 3.11, and the checkout's own virtual environment when it has one."""
    version = _python_version()
    text = ".".join(str(v) for v in version)
    if version[:2] < MIN_PYTHON:
        need = ".".join(str(v) for v in MIN_PYTHON)
        return Result("python", FAIL, f"Python {text} at {sys.executable}; priors3d needs >= {need}",
                      f"install Python {need}+ and recreate the venv: rm -rf .venv && make setup "
                      f"PYTHON=python{need}")
    venv = Path(repo) / ".venv"
    if venv.is_dir():
        try:
            same = Path(sys.prefix).resolve() == venv.resolve()
        except OSError:
            same = True
        if not same:
            return Result("python", WARN, f"Python {text} at {sys.executable}, not the checkout's .venv",
                          ".venv/bin/python environment_check.py (or activate .venv)")
    return Result("python", OK, f"Python {text} at {sys.executable}")


def check_priors3d(repo: Path) -> Result:
    """Check 3: the package ``priors3d`` imports, preferably from this checkout's ``lib/``."""
    module, error = _try_import("priors3d")
    if error is not None:
        return Result("priors3d", FAIL, f"`import priors3d` fails: {_one_line(error)}", FIX_PRIORS3D)
    location = Path(getattr(module, "__file__", "") or ".").resolve().parent
    version = getattr(module, "__version__", "?")
    expected = (Path(repo) / "lib" / "priors3d").resolve()
    if location != expected:
        return Result("priors3d", WARN, f"{version} imported from {location}, not from {expected}",
                      FIX_PRIORS3D)
    return Result("priors3d", OK, f"{version} from {location}")


def check_torch(repo: Path) -> Result:
    """Check 4 (informational): torch version, CPU threads and the device the notebooks will use."""
    torch, error = _try_import("torch")
    if error is not None:
        return Result("torch runtime", FAIL, f"`import torch` fails: {_one_line(error)}",
                      _import_failure_fix(error))
    threads = torch.get_num_threads()
    if torch.cuda.is_available():
        device = f"cuda ({torch.cuda.get_device_name(0)})"
    else:
        device = "cpu"
    dist = torch.distributed
    backends = ([name for name, ok in (("gloo", dist.is_gloo_available()), ("nccl", dist.is_nccl_available())) if ok]
                if dist.is_available() else [])
    detail = (f"torch {torch.__version__}, {threads} threads, device {device}, torch.distributed backends: "
              f"{', '.join(backends) or 'none'}")
    if "gloo" not in backends:  # torchrun training on the CPU needs gloo (docs/distributed.md)
        return Result("torch runtime", WARN, detail + " (no gloo: trainers run in one process only)",
                      "install the pinned torch of requirements.txt (its CPU build has gloo)")
    return Result("torch runtime", OK, detail)


def check_open3d(repo: Path) -> Result:
    """Check 5: open3d imports and builds a point cloud (its wheel needs libusb-1.0.so.0)."""
    o3d, error = _try_import("open3d")
    if error is not None:
        return Result("open3d runtime", FAIL, f"`import open3d` fails: {_one_line(error)}",
                      _import_failure_fix(error))
    try:
        import numpy as np

        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((64, 3))))
        reduced = cloud.voxel_down_sample(0.5)
        points = len(reduced.points)
    except Exception as exc:
        return Result("open3d runtime", FAIL, f"open3d imports but fails to build a point cloud: "
                      f"{_one_line(exc)}", FIX_PACKAGES)
    if not 0 < points <= 64:
        return Result("open3d runtime", FAIL, f"voxel_down_sample gave {points} points from 64", FIX_PACKAGES)
    return Result("open3d runtime", OK, f"open3d {getattr(o3d, '__version__', '?')}, point cloud ops work")


# The child process of the render check. It prints one JSON line: the render window class, the
# OpenGL renderer VTK got, and the share of pixels of the PNG (read back) that are not background.
_RENDER_SCRIPT = r"""
import json, sys
import pyvista as pv
plotter = pv.Plotter(off_screen=True, window_size=[160, 120])
plotter.set_background("white")
plotter.add_mesh(pv.Sphere(radius=1.0), color="tomato")
plotter.screenshot(sys.argv[1])
import numpy as np
from PIL import Image
image = np.asarray(Image.open(sys.argv[1]).convert("RGB"))
drawn = float((image != image[0, 0]).any(-1).mean())  # share of pixels unlike the background
window = plotter.ren_win.GetClassName()
renderer = ""
try:
    for line in plotter.ren_win.ReportCapabilities().splitlines():
        if "renderer string" in line:
            renderer = line.split(":", 1)[1].strip()
except Exception:
    pass
plotter.close()
print(json.dumps({"window": window, "renderer": renderer, "pyvista": pv.__version__, "drawn": drawn}))
"""


def render_environment(environ=None) -> dict:
    """The environment of the render child: EGL when there is no display, as ``priors3d.viz`` does."""
    env = dict(os.environ if environ is None else environ)
    if not env.get("DISPLAY") and "VTK_DEFAULT_OPENGL_WINDOW" not in env:
        env["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"
    return env


def check_render(repo: Path, timeout: float = RENDER_TIMEOUT_S) -> Result:
    """Check 6: pyvista renders a sphere off-screen to a PNG that is not blank.

    The rendering runs in a child process with a timeout, so a GL stack that hangs or crashes (a
    segmentation fault in a driver) turns into a FAIL line instead of ending this script.
    """
    name = "pyvista render"
    with tempfile.TemporaryDirectory(prefix="priors3d-render-") as folder:
        png = Path(folder) / "sphere.png"
        try:
            proc = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, str(png)], capture_output=True,
                                  text=True, timeout=timeout, env=render_environment(), cwd=folder)
        except subprocess.TimeoutExpired:
            return Result(name, FAIL, f"off-screen rendering did not finish within {timeout:g} s", FIX_RENDER)
        except OSError as exc:
            return Result(name, FAIL, f"cannot start {sys.executable}: {_one_line(exc)}", FIX_PACKAGES)
        if proc.returncode != 0:
            lines = [l for l in (proc.stderr or "").strip().splitlines() if l.strip()]
            why = lines[-1].strip() if lines else "no error message"
            how = f"killed by signal {-proc.returncode}" if proc.returncode < 0 else f"exit {proc.returncode}"
            fix = FIX_PACKAGES if "ModuleNotFoundError" in why else FIX_RENDER
            return Result(name, FAIL, f"render process failed ({how}): {why[:200]}", fix)
        if not png.is_file() or png.stat().st_size == 0:
            return Result(name, FAIL, "the render process wrote no PNG", FIX_RENDER)
        info = {}
        with contextlib.suppress(ValueError, IndexError):
            info = json.loads((proc.stdout or "").strip().splitlines()[-1])
        fraction = info.get("drawn")
        if not isinstance(fraction, (int, float)):
            return Result(name, FAIL, "the render process did not report what it drew", FIX_RENDER)
        if fraction < 0.01:
            return Result(name, FAIL, f"the rendered PNG is blank ({fraction:.1%} of pixels differ from "
                          "the background)", FIX_RENDER)
    window = info.get("window", "?").replace("vtk", "").replace("RenderWindow", "") or "?"
    renderer = info.get("renderer") or "unknown renderer"
    return Result(name, OK, f"sphere rendered off-screen ({window}, {renderer}; {fraction:.0%} of pixels "
                  "drawn)")


def _find_kernel_specs() -> dict:
    from jupyter_client.kernelspec import KernelSpecManager

    return KernelSpecManager().find_kernel_specs()


def check_kernel(repo: Path) -> Result:
    """Check 7: the Jupyter kernel ``priors3d`` exists (and starts this interpreter)."""
    name = "jupyter kernel"
    try:
        specs = _find_kernel_specs()
    except (Exception, SystemExit) as exc:
        return Result(name, FAIL, f"cannot list Jupyter kernels: {_one_line(exc)}", FIX_PACKAGES)
    if KERNEL_NAME not in specs:
        found = ", ".join(sorted(specs)) or "none"
        return Result(name, FAIL, f"no kernel named '{KERNEL_NAME}' (found: {found})", FIX_KERNEL)
    folder = Path(specs[KERNEL_NAME])
    try:
        argv = json.loads((folder / "kernel.json").read_text(encoding="utf-8")).get("argv", [])
    except (OSError, ValueError, AttributeError) as exc:
        return Result(name, FAIL, f"kernel '{KERNEL_NAME}' at {folder} has no readable kernel.json: "
                      f"{_one_line(exc)}", FIX_KERNEL)
    program = argv[0] if argv else ""
    if os.path.isabs(program) and os.path.abspath(program) != os.path.abspath(sys.executable):
        return Result(name, WARN, f"kernel '{KERNEL_NAME}' ({folder}) runs {program}, not {sys.executable}",
                      f"python -m ipykernel install --sys-prefix --name {KERNEL_NAME} (with this interpreter)")
    return Result(name, OK, f"kernel '{KERNEL_NAME}' at {folder}")


def check_lab_extensions(repo: Path) -> Result:
    """Check 8: no dash extension archive that makes JupyterLab ask for a rebuild at every start."""
    folder = Path(sys.prefix) / "share" / "jupyter" / "lab" / "extensions"
    found = sorted(folder.glob("dash-jupyterlab*.tgz")) if folder.is_dir() else []
    if found:
        names = ", ".join(p.name for p in found)
        return Result("jupyterlab clean start", WARN, f"{names} in {folder} makes JupyterLab show a "
                      "'build recommended' dialog", f"make setup (or rm {folder}/dash-jupyterlab*.tgz)")
    return Result("jupyterlab clean start", OK, f"no old-style extension archives in {folder}")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_data_small(repo: Path) -> Result:
    """Check 9: ``data_small/`` matches ``data_small/MANIFEST.json``.

    Intact means: the manifest exists and parses, lists at least one file, and every listed file
    (a path relative to ``data_small/`` that stays inside it) exists with the listed size in bytes and
    sha256. Files that the manifest does not list are mentioned in the detail but not an error.
    """
    name = "data_small"
    folder = Path(repo) / "data_small"
    manifest_path = folder / "MANIFEST.json"
    if not manifest_path.is_file():
        return Result(name, FAIL, "data_small/MANIFEST.json is missing", FIX_DATA)
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return Result(name, FAIL, f"data_small/MANIFEST.json is corrupt: {_one_line(exc)}", FIX_DATA)
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict):
        return Result(name, FAIL, "data_small/MANIFEST.json is corrupt: no 'files' object", FIX_DATA)
    if not files:
        return Result(name, FAIL, "data_small/MANIFEST.json lists no files", FIX_DATA)
    root = folder.resolve()
    problems = []
    for relative, entry in files.items():
        path = folder / relative
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str) \
                or not isinstance(entry.get("bytes"), int) or isinstance(entry.get("bytes"), bool):
            problems.append((relative, "its manifest entry is corrupt (needs sha256 and bytes)"))
        elif Path(relative).is_absolute() or root not in path.resolve().parents:
            problems.append((relative, "its name points outside data_small/"))
        elif not path.is_file():
            problems.append((relative, "missing"))
        elif path.stat().st_size != entry["bytes"]:
            problems.append((relative, f"size {path.stat().st_size} bytes, manifest says {entry['bytes']}"))
        elif _sha256(path) != entry["sha256"].lower():
            problems.append((relative, "checksum (sha256) does not match the manifest"))
    if problems:
        first, why = problems[0]
        more = f" ({len(problems)} of {len(files)} files bad)" if len(problems) > 1 else ""
        return Result(name, FAIL, f"data_small/{first}: {why}{more}", FIX_DATA)
    listed = {Path(r).as_posix() for r in files} | {"MANIFEST.json"}
    extra = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                   if p.is_file() and p.relative_to(folder).as_posix() not in listed)
    note = f"; {len(extra)} unlisted file(s), e.g. {extra[0]}" if extra else ""
    total = sum(entry["bytes"] for entry in files.values())
    count = f"{len(files)} file" + ("" if len(files) == 1 else "s")
    return Result(name, OK, f"{count}, {total} bytes, all match the manifest{note}")


# ------------------------------------------------------------------------------------ run, report

# The checks, in report order. Each takes the repository root and returns a Result or a list of them.
CHECKS = [
    check_python,
    check_requirements,
    check_priors3d,
    check_torch,
    check_open3d,
    check_render,
    check_kernel,
    check_lab_extensions,
    check_data_small,
]


def run_checks(repo, checks=None) -> list:
    """Run ``checks`` (default :data:`CHECKS`) against the repository root ``repo``.

    A check that raises becomes a FAIL result naming the exception, so one broken check never hides
    the others.
    """
    repo = Path(repo)
    results = []
    for check in CHECKS if checks is None else checks:
        try:
            outcome = check(repo)
        except (Exception, SystemExit) as exc:
            label = getattr(check, "__name__", "check").replace("check_", "").replace("_", " ")
            outcome = Result(label, FAIL, f"the check itself crashed: {_one_line(exc)}", FIX_PACKAGES)
        results.extend(outcome if isinstance(outcome, list) else [outcome])
    return results


def all_ok(results) -> bool:
    """True when no result FAILs (warnings are allowed)."""
    return all(r.status != FAIL for r in results)


def format_table(results, width=None) -> str:
    """The results as an aligned table: name, status, detail (wrapped), fix (never wrapped)."""
    width = width or shutil.get_terminal_size((120, 24)).columns
    name_w = max([len("check")] + [len(r.name) for r in results])
    status_w = 6
    detail_w = max(30, min(60, width - name_w - status_w - 30))
    lines = [f"{'check':<{name_w}}  {'status':<{status_w}}  {'detail':<{detail_w}}  fix",
             f"{'-' * name_w}  {'-' * status_w}  {'-' * detail_w}  ---"]
    for r in results:
        chunks = textwrap.wrap(r.detail, detail_w, break_long_words=True, break_on_hyphens=False) or [""]
        for i, chunk in enumerate(chunks):
            if i == 0:
                lines.append(f"{r.name:<{name_w}}  {r.status:<{status_w}}  {chunk:<{detail_w}}  {r.fix}".rstrip())
            else:
                lines.append(f"{'':<{name_w}}  {'':<{status_w}}  {chunk}".rstrip())
    counts = {s: sum(r.status == s for r in results) for s in (OK, WARN, FAIL)}
    verdict = "ready" if all_ok(results) else "NOT ready: run the fixes above"
    lines.append("")
    lines.append(f"{counts[OK]} OK, {counts[WARN]} WARN, {counts[FAIL]} FAIL: environment {verdict}")
    return "\n".join(lines)


@contextlib.contextmanager
def _stdout_to_stderr():
    """Send everything written to stdout (Python-level and file descriptor 1) to stderr."""
    saved = None
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    try:
        saved = os.dup(1)
        os.dup2(2, 1)
    except OSError:
        saved = None
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)


def checkout_venv_python(script=__file__):
    """``.venv/bin/python`` beside ``script`` when it exists and is not the running interpreter, else None."""
    venv = Path(script).resolve().parent / ".venv"
    python = venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    if not (python.is_file() and os.access(python, os.X_OK)):
        return None
    try:
        if Path(sys.prefix).resolve() == venv.resolve():
            return None
    except OSError:
        return None
    return python


def rerun_in_checkout_venv(argv, script=__file__) -> None:
    """Replace this process by ``.venv/bin/python script *argv`` when :func:`checkout_venv_python` finds
    one, after one line that says so (stdout; stderr with ``--json``). Returns, having done nothing,
    when there is no such ``.venv``, on the re-run itself, or when the exec fails (then this
    interpreter is checked, as before)."""
    python = checkout_venv_python(script)
    if python is None or os.environ.get(RERUN_ENV):
        return
    stream = sys.stderr if "--json" in argv else sys.stdout
    print(f"environment_check: {sys.executable} is not this checkout's virtual environment; re-running with "
          f"{python} (next time type `make check` in {python.parent.parent.parent}, which runs "
          ".venv/bin/python environment_check.py)", file=stream, flush=True)
    with contextlib.suppress(Exception):
        sys.stderr.flush()
    os.environ[RERUN_ENV] = "1"
    try:
        os.execv(str(python), [str(python), str(Path(script).resolve()), *argv])
    except OSError as exc:
        os.environ.pop(RERUN_ENV, None)
        print(f"environment_check: cannot start {python} ({_one_line(exc)}); checking {sys.executable} "
              "instead", file=stream, flush=True)


def main(argv=None) -> int:
    """Command line entry point; returns the exit status (0 ready, 1 something FAILs, 2 usage)."""
    parser = argparse.ArgumentParser(description="Check that this machine can run priors3d; print fixes.")
    parser.add_argument("--json", action="store_true", help="print the results as JSON, nothing else")
    parser.add_argument("--repo", default=str(Path(__file__).resolve().parent),
                        help="repository root (default: the folder of this script)")
    args = parser.parse_args(argv)
    repo = Path(args.repo).resolve()
    if not repo.is_dir():
        print(f"environment_check: --repo {args.repo} is not a folder", file=sys.stderr)
        return 2
    with _stdout_to_stderr():
        results = run_checks(repo)
    ok = all_ok(results)
    if args.json:
        print(json.dumps({"ok": ok, "repo": str(repo), "checks": [asdict(r) for r in results]}, indent=2))
    else:
        print(f"priors3d environment check ({repo}) of Python at {sys.executable}; `make check` runs it with "
              "the checkout's .venv\n")
        print(format_table(results))
    return 0 if ok else 1


if __name__ == "__main__":
    rerun_in_checkout_venv(sys.argv[1:])
    sys.exit(main())
