"""A wheel that works: built from the checkout, installed (not editable) into a fresh venv, and
imported and run from a folder outside the checkout, with the shipped data found.

The venv borrows this interpreter's installed dependencies through a ``.pth`` path line (a plain
path: the editable install's own ``.pth`` hooks are not processed), so nothing is downloaded
but the build backend pip asks for.
"""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    work = tmp_path_factory.mktemp("wheel")
    wheels = work / "dist"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("sunram_lab-*.whl")
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    (Path(site) / "borrowed_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    install = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "install",
            "--no-deps",
            "-q",
            str(wheel),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert install.returncode == 0, install.stderr[-2000:]
    outside = work / "elsewhere"
    outside.mkdir()
    return venv, outside


def _run(venv, cwd, *args):
    return subprocess.run(
        [*args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PATH": str(venv / "bin")},
    )


def test_the_installed_package_is_the_wheel_and_has_its_data(installed):
    venv, outside = installed
    code = (
        "import json, sunram_lab, sunram_lab.robot as r, sunram_lab.thesis as t;"
        "print(json.dumps({'file': sunram_lab.__file__, 'step': float(r.SUNRAM7.step_size[4]),"
        "'table_v_rows': len(t.load('table_v'))}))"
    )
    result = _run(venv, outside, str(venv / "bin" / "python"), "-c", code)
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert str(venv) in info["file"] and str(ROOT) not in info["file"]
    assert info["step"] == pytest.approx(0.604174, abs=1e-6)
    assert info["table_v_rows"] > 0


def test_the_installed_command_runs(installed):
    venv, outside = installed
    result = _run(
        venv,
        outside,
        str(venv / "bin" / "sunram-lab"),
        "discretise",
        "--tip",
        "20",
        "130",
        "45",
        "--direction",
        "0",
        "1",
        "0",
        "--json",
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["tip_error_mm"] < 0.5
    listing = _run(venv, outside, str(venv / "bin" / "sunram-lab"), "datasets", "list")
    assert listing.returncode == 0, listing.stderr
    assert "table_iv_trials: 15 scans" in listing.stdout
