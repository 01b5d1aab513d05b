"""``riskmap report DIR``: one self-contained page whose numbers are ``results``' own, checked in a real browser."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import results
from results.report import report_frames, report_json, write_report
from results.tables import TABLE_I_COLUMNS, table_one
from tests.sim.sweep_helpers import hand_shard

IN_CI = bool(os.environ.get("RISKMAP_CI"))  # set by .ci/run, which installs chromium: never skipped there
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver") or ("/usr/bin/chromedriver" if Path("/usr/bin/chromedriver").is_file()
                                                 else None)


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory) -> Path:
    """A tiny real sweep: two hand-made scenes, NOAP and SRQ-P, open loop, two points over the risk weight."""
    from sim.engine import sweep

    root = tmp_path_factory.mktemp("report")
    shard = hand_shard(root / "s.tfrecord", n=2)
    spec = sweep.spec_from_dict({"name": "report", "methods": ["noap", "srq-p"], "scenes": {"paths": [str(shard)]},
                                 "config": {"open_loop": {"plan_steps": 15}, "ttc_cap_s": 10.0},
                                 "grid": {"optimizer.w_risk": [0.5, 2.0]}}, "report test")
    result = sweep.run_sweep(spec, root / "sweep", workers=2, progress=False)
    assert result.done == 8 and result.failed == 0
    return root / "sweep"


@pytest.fixture(scope="module")
def page(sweep_dir) -> Path:
    return write_report(sweep_dir)


def _expected_table_one(sweep_dir: Path) -> dict[tuple[str, str, str, str], float]:
    """Table I computed from ``results`` directly: (point, protocol, method, metric) -> value."""
    out = {}
    for run_dir in sorted((sweep_dir / "points").iterdir()):
        table = table_one(results.load(run_dir), 10.0)
        for _, row in table.iterrows():
            for metric in TABLE_I_COLUMNS:
                out[(run_dir.name, row["protocol"], row["method"], metric)] = float(row[metric])
    return out


def test_the_page_is_self_contained_and_its_table_one_is_results_own(sweep_dir, page) -> None:
    text = page.read_text()
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", text), "the page must need no network"
    images = re.findall(r'<img src="([^"]+)"', text)
    assert images and all(src.startswith("data:image/png;base64,") for src in images)
    assert len(images) >= 4 + 2  # a figure per metric of the knob, forest plots, profiles
    cells = re.findall(r'<span class="t1" data-point="([^"]*)" data-protocol="([^"]*)" data-method="([^"]*)" '
                       r'data-metric="([^"]*)" data-value="([^"]*)">([^<]*)</span>', text)
    expected = _expected_table_one(sweep_dir)
    assert len(cells) == len(expected) == 2 * 2 * 4
    for point, protocol, method, metric, value, shown in cells:
        want = expected[(point, protocol, method, metric)]
        np.testing.assert_allclose(float(value), want, rtol=0, atol=1e-12)
        assert shown == f"{want:.2f}"
    frames = report_frames(sweep_dir)
    assert set(frames["sweep_curves"]["knob"]) == {"optimizer.w_risk"} and len(frames["paired"])
    assert len(frames["per_scene"]) == 8 and frames["per_scene"]["episode_file"].map(
        lambda f: (sweep_dir / f).is_file()).all()
    assert report_json(sweep_dir)["table_one"][0]["point_id"] in {p.name for p in (sweep_dir / "points").iterdir()}


def _browser():
    """A headless Chromium driven through chromedriver (selenium), or a skip (a failure in CI) saying why not."""
    missing = None
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing = "selenium is not installed (pip install -e '.[dev]')"
    if missing is None and (CHROMIUM is None or CHROMEDRIVER is None):
        missing = "chromium / chromedriver not found (Debian: apt-get install -y chromium chromium-driver)"
    if missing:
        if IN_CI:
            pytest.fail(f"the browser test cannot run in CI: {missing}")
        pytest.skip(missing)
    import tempfile

    profile = tempfile.mkdtemp(prefix="riskmap-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--window-size=1400,1000"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options), profile


def test_the_report_renders_in_a_real_browser_with_every_image_and_table_one_as_results_has_it(sweep_dir,
                                                                                               page) -> None:
    driver, profile = _browser()
    try:
        driver.get(page.resolve().as_uri())
        driver.execute_script("document.querySelectorAll('details').forEach(d => d.open = true)")
        state = driver.execute_script("""
            const images = Array.from(document.images);
            return {ready: document.readyState, count: images.length,
                    broken: images.filter(i => !i.complete || i.naturalWidth === 0).map(i => i.alt),
                    height: document.body.scrollHeight};""")
        assert state["ready"] == "complete" and state["count"] >= 6
        assert state["broken"] == [], f"images that did not load: {state['broken']}"
        cells = driver.execute_script("""
            return Array.from(document.querySelectorAll('span.t1')).map(s => [s.dataset.point, s.dataset.protocol,
                s.dataset.method, s.dataset.metric, s.textContent]);""")
        expected = _expected_table_one(sweep_dir)
        assert len(cells) == len(expected)
        for point, protocol, method, metric, shown in cells:
            assert shown == f"{expected[(point, protocol, method, metric)]:.2f}", (point, protocol, method, metric)
        errors = [entry for entry in driver.get_log("browser") if entry["level"] in ("SEVERE", "ERROR")]
        assert errors == [], f"console errors: {errors}"
        artefacts = Path(os.environ.get("RISKMAP_TEST_ARTEFACTS") or sweep_dir.parent)
        artefacts.mkdir(parents=True, exist_ok=True)
        driver.set_window_size(1400, min(int(state["height"]) + 100, 12000))
        shot = artefacts / "report-screenshot.png"
        assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
