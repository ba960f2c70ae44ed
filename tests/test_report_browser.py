"""The report as a browser shows it: headless Chromium (Debian's ``chromium`` and ``chromium-driver``,
driven by Selenium) opens ``report.html`` of the quick study and checks that every image loaded,
that nothing is wider than the page, and that the console has no errors.

``.ci/run`` installs Chromium; where it cannot be installed the test is skipped with the reason.
"""

from __future__ import annotations

import shutil

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
WIDTH_PX = 1280
"""The window's width: a laptop screen."""


@pytest.fixture(scope="module")
def browser():
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (the test extra)")
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip("Chromium or its driver is not installed (Debian: apt-get install chromium chromium-driver)")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={WIDTH_PX},900"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    yield driver
    driver.quit()


def test_the_report_renders_without_broken_images_overflow_or_console_errors(browser, quick_study):
    browser.get((quick_study / "report.html").resolve().as_uri())
    images = browser.execute_script(
        "return Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth]);")
    assert len(images) >= 10
    broken = [alt for alt, complete, width in images if not (complete and width > 0)]
    assert broken == []
    page = browser.execute_script("return document.documentElement.clientWidth;")
    wide = browser.execute_script(
        "const w = document.documentElement.clientWidth;"
        "return Array.from(document.querySelectorAll('body *'))"
        ".filter(e => !e.closest('.scroll') && e.getBoundingClientRect().right > w + 1)"
        ".map(e => e.tagName + ' ' + (e.textContent || '').slice(0, 40));")
    assert wide == [], f"wider than the page ({page} px)"
    assert browser.execute_script("return document.documentElement.scrollWidth;") <= page + 1
    errors = [e for e in browser.get_log("browser") if e.get("level") == "SEVERE"]
    assert errors == []
