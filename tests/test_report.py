"""The batch report: one self-contained page (images embedded), checked in a real headless
browser (chromium): it shows its images on its own and fits a 1400-pixel window."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sdfbake.pipeline.report import (
    THUMB_BUDGET,
    render_html,
    report_row,
    thumbnail_data_uri,
    write_report,
)

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
REASON_2 = ("12 samples outside the band overestimate |d| by > 0.5 voxels (worst 3.2); "
            "depth error p99 9 voxels > 1.0; field error in the band 0.7 voxels > 0.5")


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _image(path: Path, color, gif: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    a = np.zeros((32, 32, 3), np.uint8)
    a[8:24, 8:24] = color
    if gif:
        frames = [Image.fromarray(np.roll(a, k, axis=1)) for k in range(3)]
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=100, loop=0)
    else:
        Image.fromarray(a).save(path)


def _bake(d: Path, resolution: int = 64) -> None:
    _write(d / "repair.json", {"report": {"path": "clean", "seconds": 0.1, "before": {"faces": 10},
                                          "after": {"faces": 12}}})
    _write(d / "bake.json", {"resolution": resolution, "counts": {"bricks": 100},
                             "sizes": {"grid_bytes": 123456, "bytes_per_brick_voxel": 1.2},
                             "seconds": {"sdf": 2.5, "tile": 0.5},
                             "errors": {"quant_max_error_voxels": 0.01}})
    _write(d / "turntable" / "render.json", {"seconds": 3.0, "cameras": []})


@pytest.fixture
def batch(tmp_path: Path) -> tuple[Path, dict[str, Path]]:
    """Four meshes: passed, invalid (validation failed), failed in repair, one with an odd name."""
    good, bad, broken, odd = (tmp_path / n for n in ("good", "bad", "broken", "we ird&<n>"))
    for d, res in ((good, 64), (bad, 128), (odd, 32)):
        _bake(d, res)
        _image(d / "turntable" / "turntable.gif", (200, 50, 50), gif=True)
        _image(d / "turntable" / "contact_sheet.png", (50, 200, 50))
        _image(d / "validation" / "panel.png", (50, 50, 200))
    _write(good / "validation.json", {"passed": True, "reasons": [], "iou_min": 0.995,
                                      "depth_p99_voxels": 0.2, "field_max_error_voxels": 0.05, "seconds": 1.0})
    _write(bad / "validation.json", {"passed": False, "reasons": ["silhouette IoU 0.70 < 0.98", REASON_2],
                                     "iou_min": 0.7, "depth_p99_voxels": 9.0,
                                     "field_max_error_voxels": 0.05, "seconds": 1.1})
    _write(broken / "error.json", {"stage": "repair", "message": "broken.obj: load: no faces (a point cloud?)"})
    sources = {"good": Path("/m/good.obj"), "bad": Path("/m/bad.obj"), "broken": Path("/m/broken.obj"),
               "we ird&<n>": Path("/m/odd.ply")}
    return tmp_path, sources


def test_rows_reuse_the_summary(batch):
    out, sources = batch
    bad = report_row("bad", sources["bad"], out / "bad")
    assert bad["status"] == "invalid" and "IoU" in bad["reason"] and bad["validation"] == "fail"
    broken = report_row("broken", sources["broken"], out / "broken")
    assert broken["status"] == "failed" and broken["reason"].startswith("[repair]")
    assert broken["thumb"] is None and broken["panel"] is None
    assert report_row("good", sources["good"], out / "good")["bake_s"] == pytest.approx(3.0)


def _decode(uri: str) -> Image.Image:
    head, _, payload = uri.partition(",")
    assert head.startswith("data:image/") and head.endswith(";base64"), head
    im = Image.open(io.BytesIO(base64.b64decode(payload, validate=True)))
    im.load()
    return im


def test_page_is_self_contained(batch):
    out, sources = batch
    page = write_report(out, sources).read_text()
    assert page.count('class="mesh-row"') == 4
    # nothing fetched from a network
    assert not re.search(r"(src|href)=\"(https?:)?//", page)
    # every image is embedded and decodes; 3 meshes with a thumbnail and a panel each
    srcs = re.findall(r'<img[^>]* src="([^"]+)"', page)
    assert len(srcs) == 6
    for src in srcs:
        assert _decode(src).size[0] > 0
    # the full-size files are links into the results folder, relative to the page, and exist
    hrefs = re.findall(r'<a href="([^"]+)"', page)
    assert len(hrefs) == 9 and all(not h.startswith("/") and "://" not in h for h in hrefs)
    from urllib.parse import unquote

    assert all((out / unquote(h)).is_file() for h in hrefs)
    assert "results folder" in page and "embedded" in page
    assert "we ird&amp;&lt;n&gt;" in page and "<n>" not in page.replace("<noscript>", "")
    assert "overestimate |d| by &gt; 0.5 voxels" in page  # the whole reason is on the page


def test_thumbnails_fit_their_budget(tmp_path):
    """A large noisy picture (the worst case for JPEG) still embeds within the budget, at most
    the size asked for; an unreadable file is left out, not an error."""
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, (1200, 900, 3), dtype=np.uint8)).save(tmp_path / "noise.png")
    uri = thumbnail_data_uri(tmp_path / "noise.png", 720)
    im = _decode(uri)
    assert max(im.size) <= 720 and len(base64.b64decode(uri.partition(",")[2])) <= THUMB_BUDGET
    (tmp_path / "bad.png").write_bytes(b"not a png")
    assert thumbnail_data_uri(tmp_path / "bad.png", 160) is None


def test_render_html_handles_no_meshes():
    page = render_html([])
    assert "0 meshes" in page and "<table" in page


def _dump_dom(page: Path, width: int = 1400) -> str:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--no-first-run", "--hide-scrollbars", f"--window-size={width},900",
           "--virtual-time-budget=5000", "--dump-dom", page.resolve().as_uri()]
    res = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


def _body_attrs(dom: str) -> dict[str, str]:
    return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', re.search(r"<body([^>]*)>", dom).group(1)))


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian package 'chromium')")
def test_page_alone_in_headless_chromium(batch, tmp_path_factory):
    """The page copied away from its results folder still shows every image."""
    out, sources = batch
    alone = tmp_path_factory.mktemp("alone") / "report.html"
    shutil.copy(write_report(out, sources), alone)
    attrs = _body_attrs(_dump_dom(alone))
    assert attrs.get("status") == "ready", attrs
    assert int(attrs["rows"]) == 4
    assert int(attrs["images-total"]) == 6
    assert int(attrs["images-loaded"]) == 6 and int(attrs["images-broken"]) == 0, attrs


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian package 'chromium')")
def test_browser_counts_broken_images(batch):
    """The image check can fail: an embedded image whose bytes are not a picture is counted broken."""
    out, sources = batch
    page = write_report(out, sources)
    text = page.read_text()
    first = re.search(r'src="data:image/jpeg;base64,([^"]+)"', text).group(1)
    page.write_text(text.replace(first, base64.b64encode(b"not an image").decode(), 1))
    attrs = _body_attrs(_dump_dom(page))
    assert int(attrs["images-broken"]) == 1 and int(attrs["images-loaded"]) == 5


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian package 'chromium')")
def test_reason_column_in_the_window(batch):
    """In a 1400-pixel window nothing scrolls sideways: the reason column's right edge is inside
    the window and its long text wraps onto several lines."""
    width = 1400
    out, sources = batch
    page = write_report(out, sources)
    probe = """<script>window.addEventListener('load',function(){
      var th=document.querySelector('th.col-reason'), td=document.querySelector('#row-bad td.reason');
      var b=document.body.dataset;
      b.viewport=String(window.innerWidth); b.scroll=String(document.documentElement.scrollWidth);
      b.reasonRight=String(th.getBoundingClientRect().right);
      b.reasonLines=String(Math.round(td.getBoundingClientRect().height/parseFloat(getComputedStyle(td).lineHeight)));
    });</script></body>"""
    probe_page = out / "width_probe.html"
    probe_page.write_text(page.read_text().replace("</body>", probe))
    attrs = _body_attrs(_dump_dom(probe_page, width))
    viewport = int(attrs["viewport"])
    assert viewport == width, attrs
    assert int(attrs["scroll"]) <= viewport and float(attrs["reason-right"]) <= viewport, attrs
    assert int(attrs["reason-lines"]) >= 2, attrs


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian package 'chromium')")
def test_sorting_in_the_browser(batch):
    """Clicking a numeric column sorts by value (missing values last), clicking again reverses."""
    out, sources = batch
    page = write_report(out, sources)
    probe = """<script>
      var th=[].find.call(document.querySelectorAll('th'),function(h){return h.textContent==='IoU min';});
      function order(){return [].map.call(document.querySelectorAll('tbody'),function(b){return b.dataset.name;}).join('|');}
      th.click(); document.body.dataset.asc=order(); th.click(); document.body.dataset.desc=order();
      var row=document.querySelector('tr.mesh-row'); row.click();
      document.body.dataset.detailShown=String(!row.nextElementSibling.hidden);
    </script></body>"""
    test_page = out / "sort_probe.html"
    test_page.write_text(page.read_text().replace("</body>", probe))
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', re.search(r"<body([^>]*)>", _dump_dom(test_page)).group(1)))
    assert attrs["asc"].split("|")[:2] == ["bad", "good"], attrs
    assert len(attrs["asc"].split("|")) == 4 and "broken" in attrs["asc"].split("|")[2:]
    assert attrs["desc"].split("|")[-2:] == ["good", "bad"], attrs
    assert attrs["detail-shown"] == "true"
