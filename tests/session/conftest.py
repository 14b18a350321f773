"""Fixtures of the session tests: the digital lab in this process on real links (pty, HTTPS,
WSS), the twin's calibration scan, the workspace map, sessions over the lab's clients."""

from __future__ import annotations

import pytest
from session_support import SEED, config_of, lab_settings, settings

from sunram_lab.session.lab import open_devices
from sunram_lab.session.log import EventLog
from sunram_lab.session.session import Session
from sunram_lab.twin.lab import DigitalLab, twin_calibration_scan


@pytest.fixture(autouse=True)
def no_proxy(monkeypatch):
    """No proxy between the clients and loopback."""
    for var in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)


@pytest.fixture(scope="session")
def twin_scan(tmp_path_factory):
    """The twin's calibration scan (DICOM folder) for seed ``SEED``."""
    return twin_calibration_scan(tmp_path_factory.mktemp("scan"), SEED)


@pytest.fixture(scope="session")
def workspace():
    from sunram_lab.procedure import workspace_map

    return workspace_map()


@pytest.fixture
def lab(tmp_path):
    with DigitalLab(lab_settings(tmp_path)) as running:
        yield running


@pytest.fixture
def session_on(tmp_path, workspace):
    """``make(lab, log=None, **settings) -> (session, devices)``; every device closed after."""
    opened = []

    def make(lab, log=None, **kw):
        log = log if log is not None else EventLog(tmp_path / "log")
        devices = open_devices(config_of(lab), log, "fast")
        opened.append((devices, log))
        s = Session(
            devices.controller,
            devices.scanner,
            devices.segmenter,
            log,
            settings(**kw),
            workspace=workspace,
        )
        return s, devices

    yield make
    for devices, log in opened:
        devices.close()
        log.close()
