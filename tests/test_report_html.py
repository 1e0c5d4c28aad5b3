"""The HTML report of a curation, opened in a real headless Chromium: it renders without
console errors, is one self-contained file, and sorting by score reorders the rows.

A missing browser fails these tests: `make setup` installs Chromium and its driver."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from athena_ros.cli import main as cli
from athena_ros.curation.job import CurationOutcome
from athena_ros.curation.report_html import render
from athena_ros.episodes import write_episode

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    """A tss curation of six demos with a camera, two tasks; its report directory."""
    root = tmp_path_factory.mktemp("report")
    rng = np.random.default_rng(0)
    for task in ("lift_left", "lift_right"):
        for i in range(3):
            qpos = np.cumsum(rng.normal(scale=0.02 * (i + 1), size=(30, 14)), axis=0)
            frames = np.zeros((30, 12, 16, 3), np.uint8)
            frames[:, :, : 4 + 4 * i] = (200, 60 * i, 40)
            write_episode(root, "ds", f"demo-{task}-{i}", kind="demo", task=task, qpos=qpos,
                          actions=qpos + 0.01, images={"cam_high": frames})
    write_episode(root, "ds", "broken", kind="demo", task="lift_left", qpos=np.zeros((5, 14)),
                  actions=np.full((5, 14), np.nan))
    out = root / "ds_report"
    assert cli(["curate", "--bags", str(root / "ds"), "--method", "tss", "--ratio", "0.34",
                "--out", str(out)]) == 0
    return out


def driver():
    """Headless Chromium through chromedriver, with the browser console log kept."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    for exe in (CHROMIUM, CHROMEDRIVER):
        assert shutil.which(exe), f"{exe} is missing: run `make setup` (installs chromium and " \
            "chromium-driver)"
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1200,900"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def test_report_is_one_self_contained_file(report: Path) -> None:
    page = (report / "index.html").read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", page)
    assert "url(" not in page and "@import" not in page
    assert page.count("<svg") == 6 and page.count("data:image/png;base64,") == 6
    assert "broken" in page and "non-finite" in page  # the skipped demo with its reason
    assert "lift_left" in page and "lift_right" in page
    assert re.search(r"Read as <strong>rosbag2</strong> with mapping <code>athena</code> "
                     r"\(content <code>[0-9a-f]{16}</code>\)", page)


def test_report_renders_in_chromium_and_sorts_by_score(report: Path, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    browser = driver()
    try:
        browser.get((report / "index.html").as_uri())
        table = browser.find_element(By.CSS_SELECTOR, 'table.demos[data-task="lift_left"]')
        def ids() -> list[str]:
            return [r.get_attribute("data-id")
                    for r in table.find_elements(By.CSS_SELECTOR, "tbody tr")]

        def scores() -> list[float]:
            return [float(c.get_attribute("data-v"))
                    for c in table.find_elements(By.CSS_SELECTOR, "tbody tr td:nth-child(3)")]

        ranked = ids()
        assert len(ranked) == 3 and scores() == sorted(scores(), reverse=True)
        header = table.find_elements(By.CSS_SELECTOR, "th")[2]
        assert header.text.startswith("score")
        header.click()
        assert scores() == sorted(scores()) and ids() == ranked[::-1]
        header.click()
        assert ids() == ranked
        kept = table.find_elements(By.CSS_SELECTOR, "tbody tr.kept")
        assert len(kept) == 2  # ratio 0.34 of 3 removes 1
        images = browser.find_elements(By.CSS_SELECTOR, "img.thumb")
        assert images and all(browser.execute_script(
            "return arguments[0].complete && arguments[0].naturalWidth > 0", im)
            for im in images)
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == []
        shot = tmp_path / "report.png"
        assert browser.save_screenshot(str(shot)) and shot.stat().st_size > 5000
    finally:
        browser.quit()


def test_report_from_json_escapes_and_reads_the_plots_again(report: Path) -> None:
    import json

    data = json.loads((report / "curation_tss.json").read_text())
    assert "episodes" not in data and data["source"].endswith("ds")
    outcome = CurationOutcome.from_dict(data)
    outcome.skipped.append("<script>alert(1)</script>")
    page = render(outcome)
    assert "<script>alert(1)" not in page and "&lt;script&gt;" in page
    assert page.count("<svg") == 6  # the demos read again from the dataset
