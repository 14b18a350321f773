"""The browser tests' own set-up: a missing chromium is a skip that says so (no browser needed)."""

from __future__ import annotations

import browser_support
import pytest


def test_missing_chromium_skips_with_its_reason(monkeypatch, tmp_path):
    monkeypatch.delenv("SUNRAM_LAB_CHROMIUM", raising=False)
    monkeypatch.setattr(browser_support, "CHROMIUM", tmp_path / "no-chromium")
    with pytest.raises(pytest.skip.Exception) as skipped:
        browser_support.require_chromium()
    reason = str(skipped.value)
    assert f"chromium not installed: no executable at {tmp_path / 'no-chromium'}" in reason
    assert "apt-get install chromium" in reason


def test_a_file_that_is_not_executable_is_not_a_chromium(monkeypatch, tmp_path):
    fake = tmp_path / "chromium"
    fake.write_text("not a browser")
    monkeypatch.setenv("SUNRAM_LAB_CHROMIUM", str(fake))
    with pytest.raises(pytest.skip.Exception, match="chromium not installed"):
        browser_support.require_chromium()
    fake.chmod(0o755)
    assert browser_support.require_chromium() == fake
