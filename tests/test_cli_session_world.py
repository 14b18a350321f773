"""``sunram-lab session --twin --world NAME|FILE``: the world reaches the twin process, the log
records it and the result echoes it; a bad or misplaced ``--world`` is refused before anything
starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from sunram_lab.cli import main
from sunram_lab.session.log import read_events
from sunram_lab.world.spec import World

CLI = [sys.executable, "-c", "import sys; from sunram_lab.cli import main; sys.exit(main())"]
ENV = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}

pytestmark = pytest.mark.usefixtures("nothing_left_behind")


def test_session_on_a_twin_in_a_world_file_echoes_it(tmp_path):
    world = World.preset("thesis").replace(
        **{"imaging.drop_rate": 0.2, "calibration.target_pick_sd_mm": 0.5}
    )
    world = World.from_json({**world.to_dict(), "name": "mine"})
    path = tmp_path / "mine.json"
    world.to_json(path)
    folder = tmp_path / "log"
    run = subprocess.run(
        CLI + ["session", "--twin", "--world", str(path), "--seed", "2", "--json"]
        + ["--log", str(folder)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=240,
    )
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["status"] == "completed" and out["tip_error_source"] == "twin truth"
    assert out["world"] == world.to_dict()
    # the default segmenter on the twin: the finder, calibrated on the twin's needle in this world
    assert out["artefact_calibrated"] is True
    config = next(e for e in read_events(folder) if e["kind"] == "config")
    assert config["needle_segmenter"] == "finder"
    assert config["twin"]["world"] == world.to_dict()
    assert World.from_json(folder / "twin" / "world.json").to_dict() == world.to_dict()
    # the twin the session started ran it: its process was given the file
    assert not (folder / "twin" / "twin.err").read_text().strip()


def test_session_refuses_a_bad_or_misplaced_world(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"imaging": {"drop_rate": 2.0}}))
    assert main(["session", "--twin", "--world", str(bad), "--log", str(tmp_path / "a")]) == 2
    assert "imaging.drop_rate" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()  # refused before the log or a twin
    cfg = tmp_path / "lab.json"
    cfg.write_text("{}")
    assert main(["session", "--config", str(cfg), "--world", "lab"]) == 2
    assert "with --twin" in capsys.readouterr().err
    from sunram_lab.session.log import EventLog

    log = EventLog(tmp_path / "old")
    log.append("config", pace="fast", serial="x", accessi="https://127.0.0.1:1", accessi_ws="")
    log.close()
    assert main(["session", "--resume", str(tmp_path / "old"), "--world", "lab"]) == 2
    assert "runs in the world its log names" in capsys.readouterr().err
