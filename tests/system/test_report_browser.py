"""report.html's interactive 3-D view, loaded in a real headless Chromium.

Chromium comes from the Debian packages: ``scripts/install-chromium.sh``. Without it the browser
tests are skipped with that hint; the HTML checks run everywhere.
"""
import re
import shutil
import subprocess

import numpy as np
import pytest

from taichi_cov.cli import main
from taichi_cov.pictures.view3d import DIV_ID, MAX_VOXELS

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH: run scripts/install-chromium.sh")


@pytest.fixture(scope="module")
def report(tmp_path_factory, arch):
    out = tmp_path_factory.mktemp("browser") / "demo"
    assert main(["run", "demo", "--out", str(out), "--t-final", "300", "--no-progress"]) == 0
    assert main(["report", str(out)]) == 0
    return out / "report.html"


def _chromium(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
           "--hide-scrollbars", "--window-size=1200,1500", "--virtual-time-budget=15000", *args]
    return subprocess.run(cmd, capture_output=True, timeout=timeout, check=True)


def test_the_report_holds_plotly_inline_with_a_slider_step_per_snapshot(report):
    html = report.read_text()
    assert f'id="{DIV_ID}"' in html
    assert "Plotly.newPlot" in html
    # self-contained: no tag loads anything from outside the file (plotly.js itself mentions URLs in its code)
    assert not re.findall(r'<(?:script|link|img|iframe)\b[^>]*\b(?:src|href)="(?!data:)', html)
    assert len(html) > 3_000_000  # plotly.js (~4.6 MB) is inlined, not fetched
    n_snap = len(np.load(report.parent / "slices.npz")["t"])
    assert html.count('"method":"animate"') == n_snap + 2  # one slider step per snapshot, play, pause


def test_the_covered_volume_is_subsampled_to_a_sane_size():
    import numpy as np_

    from taichi_cov.pictures.view3d import _stride

    idx = _stride(10 * MAX_VOXELS + 7, MAX_VOXELS)
    assert len(idx) == MAX_VOXELS and idx[0] == 0 and idx[-1] == 10 * MAX_VOXELS + 6
    assert np_.array_equal(_stride(5, MAX_VOXELS), np_.arange(5))


@needs_chromium
def test_headless_chromium_renders_the_3d_view(report):
    dom = _chromium("--dump-dom", report.as_uri()).stdout.decode("utf-8", "replace")
    div = dom[dom.index(f'id="{DIV_ID}"'):]
    assert 'class="gl-container"' in div and "<canvas" in div  # the WebGL scene was created
    assert 'class="slider-container"' in div  # and the time slider drawn


@needs_chromium
def test_the_screenshot_shows_the_covered_volume(report, tmp_path):
    shot = tmp_path / "report.png"
    _chromium(f"--screenshot={shot}", report.as_uri())
    import matplotlib.image as mpimg

    rgb = (mpimg.imread(shot)[..., :3] * 255).astype(int)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    greenish = (g > r + 25) & (g > b + 25)  # the Q >= C* voxels are drawn green (#2ca02c, translucent)
    assert greenish.sum() > 5000
