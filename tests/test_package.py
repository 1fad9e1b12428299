"""Package hygiene: public names resolve, the core imports no adapter library, CLI works."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

PACKAGES = ["detector", "sim", "server", "evaluation", "bench", "bridge"]


@pytest.mark.parametrize("name", PACKAGES)
def test_every_public_name_resolves(name: str) -> None:
    module = importlib.import_module(name)
    for attr in getattr(module, "__all__", []):
        assert getattr(module, attr) is not None, f"{name}.{attr}"


def test_detector_core_imports_no_adapter_library() -> None:
    code = ("import sys, detector, detector.replay, detector.calibration, detector.ros2, "
            "detector.timing; "
            "bad = [m for m in ('pybullet', 'pybullet_data', 'fastapi', 'uvicorn', 'viser') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_cli_help_and_version() -> None:
    out = subprocess.run([sys.executable, "-m", "server.cli", "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "version" in out.stdout
    out = subprocess.run([sys.executable, "-m", "server.cli", "version"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip()[0].isdigit()


def test_a_path_the_command_cannot_use_is_an_error_line_not_a_traceback(tmp_path) -> None:
    """An output folder that cannot be made (here: a file stands where a folder should)
    is `nullguard: error: ...` and exit status 2, as any other bad input."""
    (tmp_path / "file").write_text("")
    out = subprocess.run([sys.executable, "-m", "server.cli", "reproduce", "--out",
                          str(tmp_path / "file" / "figures")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert "nullguard: error: [Errno 20] Not a directory" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_a_detect_robot_that_names_no_model_is_the_commands_error() -> None:
    out = subprocess.run([sys.executable, "-m", "server.cli", "detect", "--robot", "nosuch",
                          "--no-zenoh-multicast"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "nullguard: error: unknown robot 'nosuch'" in out.stderr, \
        out.stderr


def test_the_services_and_the_cli_start_without_scipy() -> None:
    # SciPy's import (stats, optimize, special) took about a second of every service's start
    # and of each `nullguard` command, on this 2-core machine; only the offline code that calls
    # it (calibration's nnls, the campaign's ranks, band-limited uniform sensor error) loads
    # them (Numba imports the bare `scipy` package, a few ms)
    code = ("import sys, server.cli, sim.serve, sim.live, detector.service, server.app; "
            "server.cli.build_parser(); "
            "bad = [m for m in ('scipy.stats', 'scipy.optimize', 'scipy.special') "
            "if m in sys.modules]; "
            "print(bad[:5]); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_tests_run_on_every_core_start_nothing() -> None:
    # scripts/test.sh runs the modules marked `parallel` two at a time (or more): they must
    # not start services, open ports or sessions, or keep wall-clock time
    import ast
    from pathlib import Path

    banned = {"subprocess", "socket", "zenoh", "uvicorn", "playwright", "httpx", "threading",
              "server.testing.LiveStack", "server.testing.free_port", "time.sleep"}
    marked = []
    for path in sorted(Path(__file__).parent.glob("test_*.py")):
        tree = ast.parse(path.read_text())
        marks = [ast.unparse(n.value) for n in tree.body if isinstance(n, ast.Assign)
                 and any(getattr(t, "id", "") == "pytestmark" for t in n.targets)]
        if not any("pytest.mark.parallel" in m for m in marks):
            continue
        marked.append(path.name)
        used = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                used |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                used |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
                used.add(f"{node.value.id}.{node.attr}")
        assert not used & banned, (path.name, sorted(used & banned))
    assert len(marked) >= 10, marked  # the marker is in use (a typo would empty the run)
