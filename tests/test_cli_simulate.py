"""``sunram-lab simulate``: JSON that parses and does not depend on the workers."""

from __future__ import annotations

import json

from sunram_lab.cli import main


def _json(capsys, *args):
    assert main(["simulate", "--procedures", "2", "--seed", "10", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_simulate_json_same_for_one_and_two_workers(capsys):
    one = _json(capsys, "--workers", "1", "--loop", "open")
    two = _json(capsys, "--workers", "2", "--loop", "open")
    assert one == two
    assert [p["seed"] for p in one["procedures"]] == [10, 11]
    assert set(one["procedures"][0]) == {
        "seed",
        "final_tip_error_mm",
        "path_error_mm",
        "reinsertions",
        "seconds",
    }
    assert set(one["summary"]) == {"median_mm", "p95_mm", "max_mm"}


def test_simulate_closed_json_parses(capsys):
    out = _json(capsys, "--loop", "closed", "--workers", "2")
    assert len(out["procedures"]) == 2
    assert all(p["reinsertions"] >= 0 for p in out["procedures"])


def test_simulate_rejects_zero_procedures(capsys):
    assert main(["simulate", "--procedures", "0"]) == 2
    assert "--procedures" in capsys.readouterr().err
