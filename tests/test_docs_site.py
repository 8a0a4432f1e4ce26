"""The built documentation site in a real browser (headless Chromium through Playwright): every
page of the navigation loads, its images are decoded, and the generated pages hold what they
are generated from. Skipped where the docs extra, Playwright or Chromium is missing (CI builds
the site with ``mkdocs build --strict`` in ``.ci/run`` instead)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

pytest.importorskip("mkdocs")
playwright = pytest.importorskip("playwright.sync_api")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine")

PAGES = {
    "index.html": ["The four rooms, reproduced", "Fig. 5 on MuJoCo"],
    "getting-started.html": ["safeoc reproduce fourrooms"],
    "tutorials/pendulum.html": ["SafePPOC.load"],
    "reports/fourrooms/report.html": ["The paper's claims"],
    "reports/mujoco/report.html": ["lower variation across seeds"],
    "reports/critic_study/report.html": ["deviation"],
    "benchmarks.html": ["Stable-Baselines3"],
    "changelog.html": ["Unreleased"],
    "cli.html": ["safeoc train deep", "--variance-target", "safeoc reproduce mujoco"],
    "api.html": [
        "option_critic_advantages",
        "deviation_variance_advantages",
        "PPOCConfig",
        "RunFolder",
        "evaluate",
    ],
}


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    return out


def test_pages_render_with_their_images_in_a_browser(site: Path) -> None:
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page()
        images = 0
        for name, texts in PAGES.items():
            page.goto((site / name).as_uri(), wait_until="load")
            body = page.inner_text("article")
            for text in texts:
                assert text in body, (name, text)
            broken = page.eval_on_selector_all(
                "article img",
                "els => els.filter(e => !(e.complete && e.naturalWidth > 0))"
                ".map(e => e.getAttribute('src'))",
            )
            assert not broken, (name, broken)
            images += page.eval_on_selector_all("article img", "els => els.length")
        browser.close()
    assert images >= 10  # the reports' figures
