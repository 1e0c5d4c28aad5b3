"""The report's view inside the demos (curation.report_frames), in headless Chromium as the
report is (tests/test_report_html.py's driver): a segment curation's removed stretches are
shaded at their frames, the thumbnails at their boundaries load and show the camera frame of
that boundary, a weights curation draws its weights, and a demo curation's page has none of it.

The curation is built by hand (stretches, per-timestep contributions with a planted dip where
a stretch is removed, demos recorded with a camera whose every frame says its index), so the
test does not depend on the segmenter. ``ATHENA_SCREENSHOTS=tests/screenshots`` saves the
README's screenshot of one demo's influence over time as ``report_influence.png`` there.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from athena_ros.curation import report_frames as RF
from athena_ros.curation.job import CurationOutcome, DemoResult
from athena_ros.curation.report_files import write_report
from athena_ros.curation.report_html import render
from athena_ros.curation.stretches import DemoFrames, Timesteps, stretch
from athena_ros.episodes import load_episodes, write_episode
from tests.test_report_html import driver, report  # noqa: F401 (report: the demo fixture)

T = 60
# demo id -> removed [start, stop) ranges; demo-3 has no camera, demo-2 loses nothing
REMOVED = {"demo-0": [(20, 32)], "demo-1": [(0, 6), (50, 60)], "demo-2": [],
           "demo-3": [(30, 40)]}


def camera(t_len: int, seed: int) -> np.ndarray:
    """(T, 48, 64, 3): a gripper-like square moving across a table; the top-left 8x8 block's
    red is 4 * frame, so a thumbnail tells which frame it is."""
    frames = np.full((t_len, 48, 64, 3), (90, 110, 130), np.uint8)
    frames[:, 30:] = (150, 120, 80)  # table
    for t in range(t_len):
        x = 8 + int(40 * t / t_len)
        frames[t, 14 + seed:26 + seed, x:x + 12] = (230, 230, 240)
        frames[t, :8, :8] = (4 * t, 0, 0)
    return frames


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, list]:
    root = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(1)
    for k, eid in enumerate(REMOVED):
        qpos = np.cumsum(rng.normal(scale=0.02, size=(T, 14)), axis=0)
        write_episode(root, "ds", eid, kind="demo", task="lift", qpos=qpos, actions=qpos + 0.01,
                      images=None if eid == "demo-3" else {"cam_high": camera(T, k)})
    episodes, bad = load_episodes(root / "ds")
    assert not bad and len(episodes) == 4
    return root, episodes


def timesteps() -> Timesteps:
    """Per-frame contributions: a smooth curve, a dip of -3 at every removed frame."""
    rng = np.random.default_rng(2)
    local, cross = [], []
    for ranges in REMOVED.values():
        u = 1.0 + 0.3 * np.sin(np.linspace(0, 3, T)) + rng.normal(scale=0.1, size=T)
        for a, b in ranges:
            u[a:b] -= 3.0
        local.append(u / T)  # contributions are already divided by H_i
        cross.append((0.5 * u + rng.normal(scale=0.1, size=T)) / T)  # other tasks agree
    return Timesteps(list(REMOVED), np.arange(0, T * 5, T, dtype=np.int64)[:5],
                     np.concatenate(local), np.concatenate(cross))


def demo_frames(eid: str, stamps: np.ndarray, weights: bool = False) -> DemoFrames:
    if weights:
        w = np.ones(T)
        for a, b in REMOVED[eid]:
            w[a:b] = np.linspace(0.0, 0.5, b - a)
        return DemoFrames(eid, T, [stretch(0, T, True, 0.0, stamps)], w.tolist())
    cuts, at, out = REMOVED[eid], 0, []
    for a, b in cuts:
        if a > at:
            out.append(stretch(at, a, True, 1.0, stamps))
        out.append(stretch(a, b, False, -2.0, stamps))
        at = b
    if at < T:
        out.append(stretch(at, T, True, 1.0, stamps))
    return DemoFrames(eid, T, out, notes=["stretch 0-5 merged for the policy's chunk"]
                      if eid == "demo-1" else [])


def outcome(episodes: list, granularity: str) -> CurationOutcome:
    """The curation of the four demos of ``dataset`` at ``granularity``."""
    by_id = {e.episode_id: e for e in episodes}
    frames = [demo_frames(eid, by_id[eid].timestamps_ns, granularity == "weights")
              for eid in REMOVED]
    return CurationOutcome(
        dataset="ds", method="athena", ratio=0.2, checkpoint_id="ckpt", tasks={
            "lift": {"total": 4, "kept": 4}},
        demos=[DemoResult(eid, "lift", 1.0 - k / 10, True) for k, eid in enumerate(REMOVED)],
        rollouts_used=4, granularity=granularity, frames=[f.to_dict() for f in frames],
        source=str(episodes[0].path.parent), episodes=episodes, timestep_data=timesteps())


def png_pixels(src: str) -> np.ndarray:
    from PIL import Image

    assert src.startswith("data:image/png;base64,")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(src.split(",", 1)[1]))))


def test_segment_page_in_chromium(dataset, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    page = tmp_path / "index.html"
    page.write_text(render(outcome(dataset[1], "segment")))
    browser = driver()
    try:
        browser.get(page.as_uri())
        sections = browser.find_elements(By.CSS_SELECTOR, "section.demo-frames")
        # most removed first: demo-1 (16 frames), demo-0 (12), demo-3 (10), demo-2 (0)
        assert [s.get_attribute("data-id") for s in sections] == [
            "demo-1", "demo-0", "demo-3", "demo-2"]
        for s in sections:
            eid = s.get_attribute("data-id")
            svg = s.find_element(By.CSS_SELECTOR, "svg.influence")
            rects = svg.find_elements(By.CSS_SELECTOR, "rect.removed")
            assert [(int(r.get_attribute("data-start")), int(r.get_attribute("data-stop")))
                    for r in rects] == REMOVED[eid]
            span = RF.FW - RF.PAD_L - RF.PAD_R
            for r, (a, b) in zip(rects, REMOVED[eid], strict=True):
                x, width = browser.execute_script(  # as drawn, from the plot's inner edge
                    "const s=arguments[0], b=arguments[1].getBoundingClientRect();"
                    "return [b.left - s.getBoundingClientRect().left - s.clientLeft, b.width]",
                    svg, r)
                assert x == pytest.approx(RF.PAD_L + span * a / T, abs=0.6)
                assert width == pytest.approx(span * (b - a) / T, abs=0.6)
            # the line's points of removed frames lie in the shading, the others outside,
            # and the planted dip is what the shading covers
            pts = [tuple(map(float, p.split(","))) for p in svg.find_element(
                By.CSS_SELECTOR, "polyline.utility").get_attribute("points").split()]
            assert len(pts) == T
            inside = [any(float(r.get_attribute("x")) < x < float(r.get_attribute("x"))
                          + float(r.get_attribute("width")) for r in rects) for x, _ in pts]
            assert np.flatnonzero(inside).tolist() == [
                t for a, b in REMOVED[eid] for t in range(a, b)]
            ys = np.array([y for _, y in pts])  # SVG y grows downwards: the dip is high y
            if REMOVED[eid]:
                assert ys[inside].min() > ys[~np.array(inside)].max()
        images = browser.find_elements(By.CSS_SELECTOR, "img.boundary")
        assert len(images) == 2 * 3  # demo-1's two stretches, demo-0's one; demo-3 no camera
        assert all(browser.execute_script(
            "return arguments[0].complete && arguments[0].naturalWidth > 0", im)
            for im in images)
        for im in images:  # each thumbnail is its boundary's frame (red = 4 * frame)
            frame = int(im.get_attribute("data-frame"))
            assert abs(int(png_pixels(im.get_attribute("src"))[2, 2, 0]) - 4 * frame) <= 2
        assert {(im.get_attribute("data-edge"), int(im.get_attribute("data-frame")))
                for im in images} == {("start", 0), ("end", 5), ("start", 50), ("end", 59),
                                      ("start", 20), ("end", 31)}
        assert "no camera in this demo" in sections[2].text
        assert "merged for the policy's chunk" in sections[0].text
        assert "0.40-0.62 s" in sections[1].text  # frames 20-31 at 50 Hz
        browser.find_element(By.CSS_SELECTOR, "#frames-all summary").click()
        rows = browser.find_elements(By.CSS_SELECTOR, "table.frames-all tbody tr")
        assert [r.get_attribute("data-id") for r in rows] == ["demo-1", "demo-0", "demo-3",
                                                               "demo-2"]
        assert [e for e in browser.get_log("browser") if e["level"] == "SEVERE"] == []
        shot = tmp_path / "report_influence.png"
        assert sections[1].screenshot(str(shot)) and shot.stat().st_size > 5000
        if os.environ.get("ATHENA_SCREENSHOTS"):
            out = Path(os.environ["ATHENA_SCREENSHOTS"]) / shot.name
            out.write_bytes(shot.read_bytes())
    finally:
        browser.quit()


def test_weights_page_draws_the_weights_in_chromium(dataset, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    page = tmp_path / "index.html"
    page.write_text(render(outcome(dataset[1], "weights")))
    browser = driver()
    try:
        browser.get(page.as_uri())
        section = browser.find_element(By.CSS_SELECTOR, 'section[data-id="demo-0"]')
        assert "weight 9.0 of 60 frames taken away" in section.text  # 12 frames, mean w 0.25
        assert section.find_elements(By.CSS_SELECTOR, "rect.removed") == []
        line = section.find_element(By.CSS_SELECTOR, "polyline.weights")
        ys = np.array([float(p.split(",")[1]) for p in line.get_attribute("points").split()])
        top, bottom = RF.PAD_T, RF.FH - RF.PAD_B
        assert ys[0] == pytest.approx(top) and ys[20] == pytest.approx(bottom)  # w 1, w 0
        assert ys[31] == pytest.approx(bottom - 0.5 * (bottom - top))
        assert [e for e in browser.get_log("browser") if e["level"] == "SEVERE"] == []
    finally:
        browser.quit()


def test_demo_curation_page_is_unchanged(report: Path, dataset) -> None:  # noqa: F811
    from selenium.webdriver.common.by import By

    text = (report / "index.html").read_text()
    assert "demo-frames" not in text and RF.CSS not in text and 'id="frames' not in text
    # a demo curation ignores frames and arrays even if some were handed to it
    plain = outcome(dataset[1], "demo")
    bare = CurationOutcome(**{**vars(plain), "frames": [], "timestep_data": None})
    assert render(plain) == render(bare) and "demo-frames" not in render(plain)
    browser = driver()
    try:
        browser.get((report / "index.html").as_uri())
        assert browser.find_elements(By.CSS_SELECTOR, "#frames, svg.influence, img.boundary") \
            == []
        assert len(browser.find_elements(By.CSS_SELECTOR, "svg.traj")) == 6
    finally:
        browser.quit()


def test_written_report_reads_its_timesteps_back(dataset, tmp_path: Path) -> None:
    paths = write_report(outcome(dataset[1], "segment"), tmp_path)
    data = json.loads(paths["json"].read_text())
    assert data["timesteps"] == "curation_athena_timesteps.npz"
    again = CurationOutcome.from_dict(data)
    assert "not at hand" in render(again)  # from JSON alone: stretches, no line
    RF.load_timesteps(again, tmp_path)
    page = render(again)
    assert page.count('class="utility"') == 4 and "not at hand" not in page
    assert page.count('class="boundary"') == 6  # the episodes read again from the source


def test_a_thousand_demos_keep_the_page_small() -> None:
    rng = np.random.default_rng(3)
    n, length = 1000, 200
    ids = [f"d{k:04d}" for k in range(n)]
    cut = rng.integers(0, 60, size=n)  # demo k loses its first cut[k] frames
    frames = [DemoFrames(e, length, ([stretch(0, int(c), False, -1.0, None)] if c else [])
                         + [stretch(int(c), length, True, 1.0, None)])
              for e, c in zip(ids, cut, strict=True)]
    ts = Timesteps(ids, np.arange(0, (n + 1) * length, length, dtype=np.int64),
                   rng.normal(size=n * length), rng.normal(size=n * length))
    big = CurationOutcome(dataset="big", method="global", ratio=0.15, checkpoint_id="",
                          demos=[DemoResult(e, "t", 0.0, True) for e in ids],
                          tasks={"t": {"total": n, "kept": n}}, rollouts_used=2,
                          granularity="segment", frames=[f.to_dict() for f in frames],
                          timestep_data=ts)
    html = RF.frames_section(big, {}, lambda _: "")
    shown = re.findall(r'<section class="demo-frames" id="frames-\d+" data-id="(d\d+)"', html)
    assert len(shown) == RF.TOP_DEMOS
    assert sorted(cut[int(e[1:])] for e in shown) == sorted(cut)[-RF.TOP_DEMOS:]
    assert html.count("<tr data-id=") == n and "rule global" in html
    assert len(html) < 1_000_000  # about 0.5 MB; a plot each would be ~8 MB
