"""Fixtures of the browser tests (marker ``browser``): Debian's chromium through Playwright.

Every test here that needs the browser skips, with the reason printed, where chromium is not
installed (``browser_support.require_chromium``). A failed test leaves a screenshot of its page
in ``reports/browser/<test>.png``.
"""

from __future__ import annotations

import re

import browser_support
import pytest


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Keep each phase's report on the item, so that the page fixture knows a test failed."""
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"report_{report.when}", report)


@pytest.fixture(scope="module")
def chromium():
    """A headless chromium (Debian's) driven by Playwright, for one test module.

    Not for the session: Playwright's sync API keeps an asyncio loop running in the main thread
    while it is open, and later tests that run their own loop (``asyncio.run``) would fail."""
    executable = browser_support.require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(executable),
            args=browser_support.CHROMIUM_ARGS,
            headless=True,
        )
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def page(chromium, request):
    """A fresh page (1400 x 1000); on failure its screenshot goes to ``reports/browser/``."""
    context = chromium.new_context(viewport={"width": 1400, "height": 1000})
    page = context.new_page()
    page.console_messages = []
    page.on("console", lambda msg: page.console_messages.append(f"{msg.type}: {msg.text}"))
    try:
        yield page
    finally:
        report = getattr(request.node, "report_call", None)
        if report is not None and report.failed:
            browser_support.REPORTS_DIR.mkdir(parents=True, exist_ok=True)
            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", request.node.name)
            shot = browser_support.REPORTS_DIR / f"{name}.png"
            try:
                page.screenshot(path=str(shot), full_page=True)
                print(f"screenshot of the failed page: {shot}")
            except Exception as exc:  # the page may be gone; the failure itself is reported
                print(f"no screenshot of the failed page: {exc}")
            print("the page's last console messages:", *page.console_messages[-20:], sep="\n  ")
        context.close()
