"""The ``sunram-lab`` command end to end: real DICOM on disk, a real notebook kernel."""

import json

import numpy as np
import pytest

from sunram_lab.cli import main
from sunram_lab.robot import SUNRAM7
from sunram_lab.world.datasets import load_recipes
from sunram_lab.world.scans import write_scan


@pytest.fixture(scope="module")
def scan_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scan")
    write_scan(load_recipes("table_iv_trials")[0], folder)
    return folder / "dicom"


def test_calibrate_json_from_a_dicom_folder(scan_folder, capsys):
    assert main(["calibrate", str(scan_folder), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [m["name"] for m in out["markers"]] == list(SUNRAM7.marker_names)
    for m in out["markers"]:
        assert len(m["dcs_mm"]) == len(m["pcs_mm"]) == len(m["rbf_mm"]) == 3
        assert m["residual_mm"] < 0.3
    assert len(out["rbf_from_pcs"]) == 4 and len(out["rbf_from_pcs"][0]) == 4
    assert 0 < out["fre_mm"] < 0.3
    assert 0 < out["expected_tre_mm"] < 0.3


def test_calibrate_text_output(scan_folder, capsys):
    assert main(["calibrate", str(scan_folder)]) == 0
    text = capsys.readouterr().out
    assert "FRE" in text and "red" in text and "cyan" in text


def test_calibrate_rejects_a_folder_without_dicom(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not a scan")
    assert main(["calibrate", str(tmp_path)]) != 0
    assert "no MR image series" in capsys.readouterr().err


def test_calibrate_accepts_the_files_of_one_series(scan_folder, capsys):
    assert main(["calibrate", str(scan_folder), "--json"]) == 0
    from_folder = json.loads(capsys.readouterr().out)
    files = sorted(str(f) for f in scan_folder.glob("*.dcm"))
    assert len(files) > 50
    assert main(["calibrate", *files, "--json"]) == 0
    from_files = json.loads(capsys.readouterr().out)
    assert from_files["rbf_from_pcs"] == from_folder["rbf_from_pcs"]
    assert main(["calibrate", *files]) == 0
    assert f"calibration of {len(files)} files:" in capsys.readouterr().out


def test_calibrate_refuses_a_folder_among_several_paths(scan_folder, capsys):
    first = sorted(scan_folder.glob("*.dcm"))[0]
    assert main(["calibrate", str(scan_folder), str(first)]) == 2
    err = capsys.readouterr().err
    assert "give one folder, or the DICOM files of one series" in err
    assert len(err.strip().splitlines()) == 1


#: Python names that a command-line user cannot act on
API_WORDS = ("inverse_batch", "pydicom", "series_uid=", "as a list", "pass ")


def test_calibrate_single_slice_advice_is_for_the_command_line(tmp_path, capsys):
    from sunram_lab.imaging import Volume
    from sunram_lab.imaging.dicom_writer import write_series

    write_series(Volume(np.zeros((1, 8, 8), np.float32), (1.0, 1.0, 1.0), np.eye(4)), tmp_path)
    assert main(["calibrate", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "single slice" in err and "Give the folder or the files of a 3D series" in err
    assert not [w for w in API_WORDS if w in err], err


def test_discretise_unreachable_advice_is_for_the_command_line(capsys):
    argv = ["discretise", "--tip", "0", "400", "30", "--direction", "0", "1", "0"]
    assert main([*argv, "--method", "rounding"]) == 2
    err = capsys.readouterr().err
    assert "Choose another needle direction, or a target inside the robot's workspace" in err
    assert not [w for w in API_WORDS if w in err], err


#: reST that must not reach a terminal: inline literals, roles, directives, emphasis
RAW_REST = ("``", ":class:", ":func:", ":meth:", "::", ".. ", "**")


@pytest.mark.parametrize("command", [None, "reproduce", "datasets", "calibrate", "discretise"])
def test_help_shows_no_raw_rest(command, capsys):
    argv = ["--help"] if command is None else [command, "--help"]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert "usage: sunram-lab" in text
    found = [mark for mark in RAW_REST if mark in text]
    assert not found, f"raw reST {found} in:\n{text}"


def test_datasets_list(capsys):
    assert main(["datasets", "list"]) == 0
    assert "table_iv_trials" in capsys.readouterr().out


def test_a_subcommand_imports_only_its_own_module():
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from sunram_lab.cli import main\n"
        "try:\n"
        "    main(['discretise', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print(sorted(m for m in sys.modules if m.startswith('sunram_lab.cli.')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "['sunram_lab.cli.discretise']"
    assert "--max-angle" in out.stdout or "usage: sunram-lab discretise" in out.stdout
