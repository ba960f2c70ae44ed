"""The report as a browser shows it: headless Chromium (Debian's ``chromium`` and ``chromium-driver``,
driven by Selenium) opens ``report.html`` of the quick study, ``compare.html`` of a comparison of two
heads and the report of a head of joint chains, and checks that every image loaded, that nothing is
wider than the page, and that the console has no errors.

``.ci/run`` installs Chromium; where it cannot be installed the test is skipped with the reason.
"""

from __future__ import annotations

import re
import shutil

import pytest

from hkmu.io.compare import GROUP_TITLES
from test_compare import COMPARE_CLI

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
WIDTH_PX = 1280
"""The window's width: a laptop screen."""
LOAD_TIMEOUT_S = 120.0
"""How long the page may take to be parsed whole and its images decoded (the report embeds its figures,
a few MB of base64; a loaded CI machine has been seen returning from ``get`` before the parser finished)."""
IMAGES = "return Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth]);"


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


def _assert_renders(browser, html) -> None:
    """The page ``html`` parsed whole with every image it embeds decoded, nothing wider than the window,
    and no console error."""
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    expected = len(re.findall(r"<img\b", html.read_text()))
    browser.get(html.resolve().as_uri())

    def loaded(driver):
        done = driver.execute_script("return document.readyState;") == "complete"
        images = driver.execute_script(IMAGES)
        return images if done and len(images) == expected and all(c for _, c, _ in images) else False

    try:
        images = WebDriverWait(browser, LOAD_TIMEOUT_S, poll_frequency=0.2).until(loaded)
    except TimeoutException:
        seen = browser.execute_script(IMAGES)
        pytest.fail(f"after {LOAD_TIMEOUT_S:.0f} s the browser shows {len(seen)} of the file's {expected} images "
                    f"(readyState {browser.execute_script('return document.readyState;')!r})")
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


def test_the_report_renders_without_broken_images_overflow_or_console_errors(browser, quick_study):
    html = quick_study / "report.html"
    assert len(re.findall(r"<img\b", html.read_text())) >= 10  # the report's figures, each embedded once
    _assert_renders(browser, html)


@pytest.mark.background("compare_cli", COMPARE_CLI)
def test_the_comparison_page_renders_without_broken_images_overflow_or_console_errors(browser, job):
    code, _, _ = job.run()
    assert code == 0
    html = job.out / "cmp" / "compare.html"
    assert len(re.findall(r"<img\b", html.read_text())) == len(GROUP_TITLES)  # a figure per row group
    _assert_renders(browser, html)


@pytest.mark.background("heads_study", "test_heads_cli:heads_study")
def test_a_heads_report_renders_without_broken_images_overflow_or_console_errors(browser, job):
    """The report of a head of joint chains (the one the heads' study draws the figures of)."""
    from test_heads_cli import FIGURES_OF

    assert job.run()[0] == 0
    html = job.out / FIGURES_OF / "report.html"
    assert len(re.findall(r"<img\b", html.read_text())) >= 10
    _assert_renders(browser, html)
