"""Tests of environment_check.py (the script at the repository root).

One test runs the whole script in a subprocess against a fake checkout (a copy of requirements.txt
and a small, valid data_small/), so it passes whether or not the real data_small/ exists yet. The
others call single checks in this process, with temporary files or a replaced import function.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "environment_check.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("environment_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["environment_check"] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


ec = _load_script()

ALL_CHECK_NAMES = ["python", "priors3d", "torch runtime", "open3d runtime", "pyvista render",
                   "jupyter kernel", "jupyterlab clean start", "data_small"]


# ----------------------------------------------------------------------------------- fixtures


def write_sample(folder: Path, files: dict) -> Path:
    """Write ``files`` (name -> bytes) under folder/data_small with a matching MANIFEST.json."""
    data = folder / "data_small"
    entries = {}
    for name, content in files.items():
        path = data / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content)
        entries[name] = {"sha256": hashlib.sha256(content).hexdigest(), "bytes": len(content)}
    manifest = {"generated_by": "python -m priors3d make-sample --out data_small", "files": entries}
    (data / "MANIFEST.json").write_text(json.dumps(manifest), encoding="utf-8")
    return data


@pytest.fixture
def fake_repo(tmp_path):
    """A checkout with the real requirements.txt and a valid two-file data_small/."""
    shutil.copy(REPO / "requirements.txt", tmp_path / "requirements.txt")
    write_sample(tmp_path, {"scan_000.npz": b"depth and colour" * 50, "meta/classes.json": b"{}"})
    return tmp_path


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """`python environment_check.py --json --repo FAKE` in this venv, run once for the module."""
    root = tmp_path_factory.mktemp("checkout")
    shutil.copy(REPO / "requirements.txt", root / "requirements.txt")
    write_sample(root, {"scan_000.npz": b"\x00\x01" * 300})
    proc = subprocess.run([sys.executable, str(SCRIPT), "--json", "--repo", str(root)],
                          capture_output=True, text=True, timeout=240)
    return proc


def test_full_run_is_clean_json_with_no_failures(full_run):
    assert full_run.returncode == 0, full_run.stdout + full_run.stderr
    report = json.loads(full_run.stdout)  # stdout holds the JSON document and nothing else
    assert report["ok"] is True
    names = [c["name"] for c in report["checks"]]
    for name in ALL_CHECK_NAMES + ["package torch", "package open3d", "package scikit-image"]:
        assert name in names
    for check in report["checks"]:
        assert set(check) == {"name", "status", "detail", "fix"}
        assert check["status"] in ("OK", "WARN"), check
        if check["status"] != "OK":
            assert check["fix"], check
    render = next(c for c in report["checks"] if c["name"] == "pyvista render")
    assert render["status"] == "OK"
    torch_info = next(c for c in report["checks"] if c["name"] == "torch runtime")
    assert "threads" in torch_info["detail"]
    assert "device cpu" in torch_info["detail"] or "device cuda" in torch_info["detail"]
    assert "torch.distributed backends: gloo" in torch_info["detail"]  # torchrun on the CPU (test_distributed)


def test_table_lists_every_check_in_aligned_columns(full_run):
    results = [ec.Result(**c) for c in json.loads(full_run.stdout)["checks"]]
    results.append(ec.Result("data_small", "FAIL", "data_small/x.npz: missing", ec.FIX_DATA))
    table = ec.format_table(results, width=120)
    for result in results:
        assert result.name in table
    rows = [line for line in table.splitlines() if line.split("  ")[0].strip() in {r.name for r in results}]
    assert len(rows) == len(results)
    name_width = max(len(r.name) for r in results)
    for line, result in zip(rows, results):
        # every status starts in the same column, right after the widest name
        assert line[name_width + 2:].startswith(result.status), line
    assert "make-sample --out data_small" in table
    assert "1 FAIL" in table and "NOT ready" in table


def test_main_prints_table_with_check_names(fake_repo, monkeypatch, capsys):
    monkeypatch.setattr(ec, "CHECKS", [ec.check_python, ec.check_lab_extensions, ec.check_data_small])
    assert ec.main(["--repo", str(fake_repo)]) == 0
    out = capsys.readouterr().out
    for name in ("python", "jupyterlab clean start", "data_small"):
        assert name in out
    assert "0 FAIL" in out


# ---------------------------------------------------------------------------- requirements


def test_parse_requirements_strips_extras_comments_and_options(tmp_path):
    path = tmp_path / "requirements.txt"
    path.write_text("# pinned\n\n-r other.txt\n--index-url https://example.invalid\n"
                    "pyvista[jupyter]==0.49.3\ntorch==2.13.0  # cpu build\n"
                    "numpy>=1.26,<3 ; python_version >= '3.11'\nlocalpkg @ file:///tmp/x\n", encoding="utf-8")
    parsed = [(r.name, r.specifier) for r in ec.parse_requirements(path)]
    assert parsed == [("pyvista", "==0.49.3"), ("torch", "==2.13.0"), ("numpy", ">=1.26,<3"), ("localpkg", "")]


def test_real_requirements_map_to_import_names():
    names = {r.name: ec.import_name(r.name) for r in ec.parse_requirements(REPO / "requirements.txt")}
    assert names["scikit-image"] == "skimage"
    assert names["scikit-learn"] == "sklearn"
    assert names["pyvista"] == "pyvista"  # the [jupyter] extra is gone
    assert names["open3d"] == "open3d"


@pytest.mark.parametrize("installed, specifier, expected", [
    ("2.13.0+cpu", "==2.13.0", True),    # local label ignored
    ("1.0", "==1.0.0", True),            # zero padding
    ("2.4.6", "==2.4.5", False),
    ("1.26.4", ">=1.26,<3", True),
    ("3.0.0", ">=1.26,<3", False),
    ("2.13.1", "==2.13.*", True),
    ("1.4.2", "~=1.4", True),
    ("2.0", "~=1.4", False),
    ("2.0rc1", ">=1.0", None),           # not purely numeric: not judged
])
def test_version_satisfies(installed, specifier, expected):
    assert ec.version_satisfies(installed, specifier) is expected


def test_missing_requirement_fails_with_fix_and_exit_status_1(tmp_path, monkeypatch, capsys):
    numpy_version = metadata.version("numpy")
    (tmp_path / "requirements.txt").write_text(
        f"numpy=={numpy_version}\nno-such-package-priors3d-test==1.0\n", encoding="utf-8")
    results = ec.check_requirements(tmp_path)
    assert [r.status for r in results] == ["OK", "FAIL"]
    missing = results[1]
    assert missing.name == "package no-such-package-priors3d-test"
    assert "not installed" in missing.detail
    assert "make setup" in missing.fix and "pip install -r requirements.txt" in missing.fix

    monkeypatch.setattr(ec, "CHECKS", [ec.check_requirements])
    assert ec.main(["--json", "--repo", str(tmp_path)]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False
    assert [c["status"] for c in report["checks"]] == ["OK", "FAIL"]


def test_other_version_warns_but_does_not_fail(tmp_path, monkeypatch, capsys):
    (tmp_path / "requirements.txt").write_text("numpy==0.0.1\n", encoding="utf-8")
    monkeypatch.setattr(ec, "CHECKS", [ec.check_requirements])
    assert ec.main(["--json", "--repo", str(tmp_path)]) == 0
    (check,) = json.loads(capsys.readouterr().out)["checks"]
    assert check["status"] == "WARN"
    assert metadata.version("numpy") in check["detail"] and "0.0.1" in check["detail"]
    assert "pip install -r requirements.txt" in check["fix"]


def test_installed_package_that_does_not_import_fails(tmp_path, monkeypatch):
    (tmp_path / "requirements.txt").write_text(f"numpy=={metadata.version('numpy')}\n", encoding="utf-8")

    def broken(name):
        raise ImportError(f"{name}: undefined symbol in the compiled extension")

    monkeypatch.setattr(ec, "_import_module", broken)
    (result,) = ec.check_requirements(tmp_path)
    assert result.status == "FAIL"
    assert "import numpy" in result.detail and "undefined symbol" in result.detail
    assert "make setup" in result.fix


def test_missing_requirements_file_fails(tmp_path):
    (result,) = ec.check_requirements(tmp_path)
    assert result.status == "FAIL" and "requirements.txt" in result.detail and result.fix


# ------------------------------------------------------------------------------ other checks


def test_old_python_fails(monkeypatch, tmp_path):
    monkeypatch.setattr(ec, "_python_version", lambda: (3, 10, 12))
    result = ec.check_python(tmp_path)
    assert result.status == "FAIL"
    assert "3.10.12" in result.detail and "3.11" in result.detail
    assert "make setup" in result.fix


def test_python_warns_when_not_running_the_checkout_venv(tmp_path):
    (tmp_path / ".venv").mkdir()
    result = ec.check_python(tmp_path)
    assert result.status == "WARN"
    assert ".venv/bin/python environment_check.py" in result.fix


def _fail_import_of(module_name, exc):
    real = ec._import_module

    def fake(name):
        if name == module_name:
            raise exc
        return real(name)

    return fake


@pytest.mark.parametrize("error", [
    ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory"),
    OSError("libusb-1.0.so.0: cannot open shared object file: No such file or directory"),
])
@pytest.mark.parametrize("root", [True, False])
def test_open3d_libusb_failure_names_the_apt_get_fix(monkeypatch, tmp_path, error, root):
    monkeypatch.setattr(ec, "_import_module", _fail_import_of("open3d", error))
    monkeypatch.setattr(ec, "_is_root", lambda: root)
    result = ec.check_open3d(tmp_path)
    assert result.status == "FAIL"
    assert "libusb" in result.detail
    assert "apt-get install -y libusb-1.0-0" in result.fix
    assert result.fix.startswith("sudo ") is (not root)

    # the requirement line of open3d gets the same fix
    (tmp_path / "requirements.txt").write_text("open3d\n", encoding="utf-8")
    (line,) = ec.check_requirements(tmp_path)
    if line.detail.startswith("not installed"):
        pytest.skip("open3d is not installed here")
    assert line.status == "FAIL" and "apt-get install -y libusb-1.0-0" in line.fix


def test_open3d_other_import_error_points_to_setup(monkeypatch, tmp_path):
    monkeypatch.setattr(ec, "_import_module", _fail_import_of("open3d", ImportError("No module named 'open3d'")))
    result = ec.check_open3d(tmp_path)
    assert result.status == "FAIL"
    assert "apt-get" not in result.fix and "make setup" in result.fix


def test_priors3d_import_failure_names_pip_install(monkeypatch, tmp_path):
    monkeypatch.setattr(ec, "_import_module", _fail_import_of("priors3d", ModuleNotFoundError("No module named 'priors3d'")))
    result = ec.check_priors3d(tmp_path)
    assert result.status == "FAIL" and "pip install -e ." in result.fix


def test_priors3d_imports_from_this_checkout():
    assert ec.check_priors3d(REPO).status == "OK"


def test_torch_failure_names_the_fix(monkeypatch, tmp_path):
    monkeypatch.setattr(ec, "_import_module", _fail_import_of("torch", ImportError("libgomp.so.1: cannot open shared object file")))
    result = ec.check_torch(tmp_path)
    assert result.status == "FAIL" and "libgomp1" in result.fix


def test_render_timeout_and_crash_become_failures_with_the_egl_fix(monkeypatch, tmp_path):
    def hang(*args, **kwargs):
        raise subprocess.TimeoutExpired(args[0], kwargs.get("timeout"))

    monkeypatch.setattr(ec.subprocess, "run", hang)
    result = ec.check_render(tmp_path, timeout=5)
    assert result.status == "FAIL" and "5 s" in result.detail and "libegl1" in result.fix

    def crash(*args, **kwargs):
        return subprocess.CompletedProcess(args[0], -11, "", "Segmentation fault in libGL\n")

    monkeypatch.setattr(ec.subprocess, "run", crash)
    result = ec.check_render(tmp_path)
    assert result.status == "FAIL" and "signal 11" in result.detail and "libegl1" in result.fix


def test_render_blank_png_fails(monkeypatch, tmp_path):
    def blank_render(cmd, **kwargs):
        Path(cmd[-1]).write_bytes(b"png")
        return subprocess.CompletedProcess(cmd, 0, '{"window": "vtkEGLRenderWindow", "drawn": 0.0}\n', "")

    monkeypatch.setattr(ec.subprocess, "run", blank_render)
    result = ec.check_render(tmp_path)
    assert result.status == "FAIL" and "blank" in result.detail and "libegl1" in result.fix


def test_render_environment_selects_egl_without_a_display():
    assert ec.render_environment({})["VTK_DEFAULT_OPENGL_WINDOW"] == "vtkEGLRenderWindow"
    assert "VTK_DEFAULT_OPENGL_WINDOW" not in ec.render_environment({"DISPLAY": ":0"})
    chosen = {"VTK_DEFAULT_OPENGL_WINDOW": "vtkOSOpenGLRenderWindow"}
    assert ec.render_environment(chosen)["VTK_DEFAULT_OPENGL_WINDOW"] == "vtkOSOpenGLRenderWindow"


def test_missing_kernel_fails_with_ipykernel_fix(monkeypatch, tmp_path):
    monkeypatch.setattr(ec, "_find_kernel_specs", lambda: {"python3": str(tmp_path)})
    result = ec.check_kernel(tmp_path)
    assert result.status == "FAIL" and "priors3d" in result.detail
    assert "make setup" in result.fix and "ipykernel install --sys-prefix --name priors3d" in result.fix


def test_kernel_found(monkeypatch, tmp_path):
    (tmp_path / "kernel.json").write_text(json.dumps({"argv": [sys.executable, "-m", "ipykernel_launcher"]}))
    monkeypatch.setattr(ec, "_find_kernel_specs", lambda: {"priors3d": str(tmp_path)})
    assert ec.check_kernel(tmp_path).status == "OK"


def test_dash_lab_extension_warns(monkeypatch, tmp_path):
    monkeypatch.setattr(sys, "prefix", str(tmp_path))
    assert ec.check_lab_extensions(tmp_path).status == "OK"
    folder = tmp_path / "share" / "jupyter" / "lab" / "extensions"
    folder.mkdir(parents=True)
    (folder / "dash-jupyterlab-0.4.3.tgz").write_bytes(b"archive")
    result = ec.check_lab_extensions(tmp_path)
    assert result.status == "WARN"
    assert "dash-jupyterlab-0.4.3.tgz" in result.detail and "make setup" in result.fix


# ------------------------------------------------------------------------------- data_small


def test_intact_sample_is_ok(fake_repo):
    result = ec.check_data_small(fake_repo)
    assert result.status == "OK", result
    assert "2 files" in result.detail


def _assert_data_fail(result, *words):
    assert result.status == "FAIL"
    for word in words:
        assert word in result.detail, result.detail
    assert "python -m priors3d make-sample --out data_small" in result.fix
    assert "git checkout data_small" in result.fix


def test_wrong_checksum_fails_naming_the_file(fake_repo):
    path = fake_repo / "data_small" / "scan_000.npz"
    content = bytearray(path.read_bytes())
    content[0] ^= 0xFF  # same size, different bytes
    path.write_bytes(bytes(content))
    _assert_data_fail(ec.check_data_small(fake_repo), "scan_000.npz", "checksum")


def test_wrong_size_fails_naming_the_file(fake_repo):
    (fake_repo / "data_small" / "meta" / "classes.json").write_bytes(b"{ }")
    _assert_data_fail(ec.check_data_small(fake_repo), "meta/classes.json", "size")


def test_missing_file_fails_naming_the_file(fake_repo):
    (fake_repo / "data_small" / "scan_000.npz").unlink()
    _assert_data_fail(ec.check_data_small(fake_repo), "scan_000.npz", "missing")


@pytest.mark.parametrize("text", ["{not json", "[]", '{"files": []}', '{"files": {"a.npz": {"sha256": 1}}}'])
def test_corrupt_manifest_fails_naming_the_manifest(fake_repo, text):
    (fake_repo / "data_small" / "MANIFEST.json").write_text(text, encoding="utf-8")
    result = ec.check_data_small(fake_repo)
    assert result.status == "FAIL"
    assert "MANIFEST.json" in result.detail or "a.npz" in result.detail
    assert "corrupt" in result.detail


def test_missing_manifest_fails(tmp_path):
    _assert_data_fail(ec.check_data_small(tmp_path), "MANIFEST.json", "missing")


def test_manifest_path_outside_the_sample_fails(fake_repo):
    (fake_repo / "secret.txt").write_bytes(b"x")
    manifest = {"files": {"../secret.txt": {"sha256": hashlib.sha256(b"x").hexdigest(), "bytes": 1}}}
    (fake_repo / "data_small" / "MANIFEST.json").write_text(json.dumps(manifest), encoding="utf-8")
    _assert_data_fail(ec.check_data_small(fake_repo), "../secret.txt", "outside")


# ------------------------------------------------------------------------------------- main


def test_crashing_check_becomes_a_failure_and_json_stays_clean(tmp_path, monkeypatch, capsys):
    def noisy_and_broken(repo):
        print("chatter from an imported package")
        raise RuntimeError("boom")

    monkeypatch.setattr(ec, "CHECKS", [noisy_and_broken, ec.check_lab_extensions])
    assert ec.main(["--json", "--repo", str(tmp_path)]) == 1
    captured = capsys.readouterr()
    report = json.loads(captured.out)  # the chatter went to stderr, not into the JSON
    assert "chatter" in captured.err
    first = report["checks"][0]
    assert first["status"] == "FAIL" and "RuntimeError: boom" in first["detail"] and first["fix"]
    assert report["checks"][1]["status"] == "OK"


def test_bad_repo_is_a_usage_error(tmp_path):
    assert ec.main(["--repo", str(tmp_path / "nowhere")]) == 2


# ------------------------------------------------------------------------ the checkout's .venv


def _python_outside_the_venv():
    """An interpreter that is not this virtual environment's (its base Python), or None."""
    for candidate in (Path(sys.base_prefix) / "bin" / "python3", Path("/usr/bin/python3")):
        if candidate.is_file() and Path(sys.base_prefix).resolve() != Path(sys.prefix).resolve():
            return candidate
    return None


OUTSIDE = _python_outside_the_venv()
needs_outside_python = pytest.mark.skipif(OUTSIDE is None, reason="no Python outside the virtual environment")


def _fake_checkout(tmp_path):
    """A copy of the script beside a `.venv/bin/python` that only reports how it was started."""
    shutil.copy(SCRIPT, tmp_path / "environment_check.py")
    python = tmp_path / ".venv" / "bin" / "python"
    python.parent.mkdir(parents=True)
    python.write_text('#!/bin/sh\necho "venv python started with: $*"\nexit 7\n')
    python.chmod(0o755)
    return tmp_path / "environment_check.py", python


@needs_outside_python
@pytest.mark.parametrize("json_mode", [False, True])
def test_another_python_re_runs_the_script_with_the_checkout_venv(tmp_path, json_mode):
    script, python = _fake_checkout(tmp_path)
    args = (["--json"] if json_mode else []) + ["--repo", str(tmp_path / "missing")]
    env = {k: v for k, v in os.environ.items() if k != ec.RERUN_ENV}
    proc = subprocess.run([str(OUTSIDE), str(script), *args], capture_output=True, text=True, timeout=60,
                          env=env, cwd=tmp_path)
    assert proc.returncode == 7, proc.stdout + proc.stderr  # the exit status of the .venv's interpreter
    notice, started = (proc.stderr, proc.stdout) if json_mode else proc.stdout.split("\n", 1)
    assert started.strip() == f"venv python started with: {script} {' '.join(args)}"
    assert notice.startswith("environment_check:") and notice.count("\n") <= 1, (proc.stdout, proc.stderr)
    assert f"re-running with {python}" in notice and "make check" in notice and "FAIL" not in proc.stdout


@needs_outside_python
def test_the_real_venv_runs_when_the_system_python_starts_the_script(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != ec.RERUN_ENV}
    proc = subprocess.run([str(OUTSIDE), str(SCRIPT), "--json", "--repo", str(tmp_path / "missing")],
                          capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert proc.returncode == 2 and proc.stdout == "", proc.stdout + proc.stderr
    first, second = proc.stderr.splitlines()[:2]
    assert f"re-running with {REPO / '.venv' / 'bin' / 'python'}" in first and "make check" in first
    assert "is not a folder" in second


def test_re_run_only_from_another_interpreter_and_only_once(tmp_path, monkeypatch, capsys):
    script, python = _fake_checkout(tmp_path)
    calls = []
    monkeypatch.setattr(ec.os, "execv", lambda path, argv: calls.append((path, argv)))
    monkeypatch.delenv(ec.RERUN_ENV, raising=False)
    monkeypatch.setattr(ec.sys, "prefix", "/usr")  # another interpreter: re-run, with the arguments
    ec.rerun_in_checkout_venv(["--repo", "x"], script=script)
    assert calls == [(str(python), [str(python), str(script), "--repo", "x"])]
    assert "re-running with" in capsys.readouterr().out
    ec.rerun_in_checkout_venv(["--repo", "x"], script=script)  # the re-run itself: RERUN_ENV is set
    assert len(calls) == 1
    monkeypatch.delenv(ec.RERUN_ENV)
    monkeypatch.setattr(ec.sys, "prefix", str(tmp_path / ".venv"))  # already the checkout's venv
    ec.rerun_in_checkout_venv([], script=script)
    (tmp_path / "elsewhere").mkdir()
    shutil.copy(SCRIPT, tmp_path / "elsewhere" / "environment_check.py")  # no .venv beside it
    monkeypatch.setattr(ec.sys, "prefix", "/usr")
    ec.rerun_in_checkout_venv([], script=tmp_path / "elsewhere" / "environment_check.py")
    assert len(calls) == 1 and capsys.readouterr().out == ""
    monkeypatch.setattr(ec.os, "execv", lambda path, argv: (_ for _ in ()).throw(OSError("exec format error")))
    ec.rerun_in_checkout_venv(["--json"], script=script)  # cannot start it: check this interpreter instead
    assert "cannot start" in capsys.readouterr().err and ec.RERUN_ENV not in os.environ
