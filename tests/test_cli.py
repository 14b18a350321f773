"""The ``sunram-lab`` command end to end: real DICOM on disk, a real notebook kernel."""

import json

import pytest

from sunram_lab.cli import main
from sunram_lab.robot import SUNRAM7
from sunram_lab.sim.datasets import load_recipes
from sunram_lab.sim.scans import write_scan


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


def test_datasets_list(capsys):
    assert main(["datasets", "list"]) == 0
    assert "table_iv_trials" in capsys.readouterr().out
