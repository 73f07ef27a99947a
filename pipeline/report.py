"""The batch report: ``<out>/report.html``, one page a person opens from disk, or sends alone.

No server, no network: the CSS and the (vanilla) JS are inline, and every image on the page is
embedded as a ``data:`` URI — a downscaled JPEG thumbnail of the turntable and of the
validation panel (:func:`thumbnail_data_uri`, about ``THUMB_BUDGET`` bytes each), so the page
shows everything it shows without the results folder. The full-size files (the turntable GIF,
the contact sheet, the validation panel) are linked by paths relative to the page
(``<name>/turntable/turntable.gif``): those links work where the page sits in its results
folder, and the page says so. One row a mesh, from the same per-mesh JSON files as
``summary.csv`` (:func:`sdfbake.pipeline.workflow.summary_row`); failed meshes appear with their
stage and reason. Click a column head to sort, a row to see its validation panel. The table
fits the window's width (1400 px and up with every column visible; the reason wraps). After
loading, ``<body>`` carries ``data-images-loaded`` / ``data-images-broken`` /
``data-images-total`` and ``data-status="ready"`` (the browser test reads them).
"""

from __future__ import annotations

import base64
import html
import io
import logging
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sdfbake.pipeline.atomic import write_bytes
from sdfbake.pipeline.workflow import summary_row

log = logging.getLogger("sdfbake.report")

# (key, heading, kind): kind "num" sorts numerically, "text" alphabetically
COLUMNS: list[tuple[str, str, str]] = [
    ("name", "mesh", "text"),
    ("thumb", "turntable", "none"),
    ("status", "status", "text"),
    ("repair_path", "repair", "text"),
    ("bake_s", "bake s", "num"),
    ("render_s", "render s", "num"),
    ("validate_s", "validate s", "num"),
    ("resolution", "N", "num"),
    ("bricks", "bricks", "num"),
    ("grid_bytes", "grid size", "num"),
    ("bytes_per_brick_voxel", "B / brick voxel", "num"),
    ("quant_max_error_voxels", "quant err (vox)", "num"),
    ("iou_min", "IoU min", "num"),
    ("depth_p99_voxels", "depth p99 (vox)", "num"),
    ("field_max_error_voxels", "field err (vox)", "num"),
    ("original_hausdorff_voxels", "to original (vox)", "num"),
    ("validation", "validation", "text"),
    ("reason", "reason", "text"),
]

# the still the row's thumbnail is made from, in order of preference (a GIF gives its first frame)
THUMBNAILS = ("turntable/frame_000.png", "turntable/turntable.gif", "turntable/contact_sheet.png")
PANEL = "validation/panel.png"
FULL_SIZE = (("turntable/turntable.gif", "turntable GIF"), ("turntable/contact_sheet.png", "contact sheet"),
             (PANEL, "validation panel"))
THUMB_PX = 160  # the row thumbnail's longer side, pixels (CSS shows it at this size)
PANEL_PX = 720  # the embedded validation panel's longer side, pixels
THUMB_BUDGET = 30_000  # bytes of JPEG an embedded image aims at (quality, then size, give way)

CSS = """
body{font:13px/1.35 system-ui,sans-serif;margin:1em;color:#222;background:#fafafa}
h1{font-size:1.4em;margin:0 0 .2em} .totals{margin:0 0 1em;color:#555}
table{border-collapse:collapse;background:#fff;box-shadow:0 1px 3px #0002;width:100%}
th,td{padding:.3em .35em;border-bottom:1px solid #e4e4e4;text-align:left;vertical-align:middle}
th{background:#333;color:#fff;position:sticky;top:0;font-weight:600}
th.sortable{cursor:pointer} th.sortable:hover{background:#555}
th[aria-sort=ascending]::after{content:" \\25B2"} th[aria-sort=descending]::after{content:" \\25BC"}
td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
tr.mesh-row{cursor:pointer} tr.mesh-row:hover{background:#f2f6ff}
tr.detail td{background:#f4f4f4} tr.detail img{max-width:100%;display:block}
.thumb{width:160px;height:160px;object-fit:contain;background:#000;display:block}
[class^=status-]{white-space:nowrap} .status-ok{color:#1a7f37;font-weight:600} .status-invalid{color:#b35900;font-weight:600}
.status-failed,.status-incomplete{color:#c62828;font-weight:600}
th.col-reason{min-width:14em} td.reason{font-size:.92em;color:#833;overflow-wrap:anywhere}
td.name{overflow-wrap:anywhere;min-width:6em}
.none{color:#999} .full a{margin-right:1em}
"""

JS = """
(function(){
  var table=document.getElementById('meshes');
  var heads=table.tHead.rows[0].cells;
  function key(tb,i,kind){
    var c=tb.rows[0].cells[i], v=c.getAttribute('data-sort');
    if(v===null) v=c.textContent;
    if(kind==='num'){var x=parseFloat(v); return isNaN(x)?Infinity:x;}
    return v.toLowerCase();
  }
  Array.prototype.forEach.call(heads,function(th,i){
    var kind=th.getAttribute('data-kind'); if(kind==='none') return;
    th.classList.add('sortable');
    th.addEventListener('click',function(){
      var asc=th.getAttribute('aria-sort')!=='ascending';
      Array.prototype.forEach.call(heads,function(h){h.removeAttribute('aria-sort');});
      th.setAttribute('aria-sort',asc?'ascending':'descending');
      var bodies=Array.prototype.slice.call(table.tBodies);
      bodies.sort(function(a,b){var x=key(a,i,kind),y=key(b,i,kind);
        return (x<y?-1:x>y?1:0)*(asc?1:-1);});
      bodies.forEach(function(b){table.appendChild(b);});
    });
  });
  Array.prototype.forEach.call(table.tBodies,function(tb){
    var row=tb.rows[0], detail=tb.rows[1];
    row.addEventListener('click',function(){detail.hidden=!detail.hidden;});
  });
  window.addEventListener('load',function(){
    var imgs=document.images, ok=0, bad=0;
    for(var i=0;i<imgs.length;i++){ if(imgs[i].complete&&imgs[i].naturalWidth>0) ok++; else bad++; }
    var b=document.body.dataset;
    b.imagesTotal=imgs.length; b.imagesLoaded=ok; b.imagesBroken=bad;
    b.rows=table.querySelectorAll('tr.mesh-row').length; b.status='ready';
  });
})();
"""


def _num(v: Any) -> float | None:
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _bytes(n: float | None) -> str:
    if n is None:
        return ""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return ""


def thumbnail_data_uri(path: Path, max_px: int, budget: int = THUMB_BUDGET) -> str | None:
    """A ``data:image/jpeg;base64,…`` URI of the image at ``path`` (a GIF: its first frame),
    its longer side at most ``max_px`` pixels, and at most ``budget`` bytes of JPEG where
    lowering the quality (85 → 55) and then the size (× 0.8 a step) get there. None, logged,
    where the file cannot be read as an image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.seek(0)
            rgb = im.convert("RGB")
    except (OSError, UnidentifiedImageError) as exc:
        log.warning("report: %s: not embedded: %s", path, exc)
        return None
    side = max_px
    while True:
        small = rgb.copy()
        small.thumbnail((side, side), Image.LANCZOS)
        for quality in (85, 75, 65, 55):
            buf = io.BytesIO()
            small.save(buf, format="JPEG", quality=quality, optimize=True)
            if buf.tell() <= budget:
                break
        if buf.tell() <= budget or side <= 64:
            return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
        side = int(side * 0.8)


def report_row(name: str, source: str | Path, mesh_dir: Path,
               stop_after: str = "validate") -> dict[str, Any]:
    """``summary_row`` plus what the page needs: bake seconds, the images embedded
    (``thumb_uri``, ``panel_uri``), the full-size files that exist (``full``: (path relative to
    the mesh folder, label) pairs)."""
    row = summary_row(name, source, mesh_dir, stop_after)
    parts = [_num(row.get(k)) for k in ("sdf_s", "tile_s")]
    row["bake_s"] = sum(p for p in parts if p is not None) if any(p is not None for p in parts) else ""
    row["thumb"] = next((t for t in THUMBNAILS if (mesh_dir / t).is_file()), None)
    row["panel"] = PANEL if (mesh_dir / PANEL).is_file() else None
    row["thumb_uri"] = thumbnail_data_uri(mesh_dir / row["thumb"], THUMB_PX) if row["thumb"] else None
    row["panel_uri"] = thumbnail_data_uri(mesh_dir / row["panel"], PANEL_PX) if row["panel"] else None
    row["full"] = [(f, label) for f, label in FULL_SIZE if (mesh_dir / f).is_file()]
    if row["status"] == "failed" and row.get("failed_stage"):
        row["reason"] = f"[{row['failed_stage']}] {row['reason']}"
    return row


def _cell(key: str, kind: str, row: dict[str, Any]) -> str:
    e = html.escape
    v = row.get(key, "")
    if key == "thumb":
        if not row.get("thumb_uri"):
            return '<td class="none">no render</td>'
        return f'<td><img class="thumb" src="{row["thumb_uri"]}" alt="{e(row["name"])} turntable"></td>'
    if key == "status":
        return f'<td class="status-{e(str(v))}">{e(str(v))}</td>'
    if key in ("reason", "name"):
        return f'<td class="{key}">{e(str(v))}</td>'
    if kind == "num":
        x = _num(v)
        if x is None:
            return '<td class="num none" data-sort="">–</td>'
        if key == "grid_bytes":
            shown = _bytes(x)
        elif key in ("resolution", "bricks"):
            shown = f"{x:.0f}"
        elif key.endswith("_s"):
            shown = f"{x:.2f}"  # seconds
        else:
            shown = f"{x:.4g}"
        return f'<td class="num" data-sort="{x!r}">{e(shown)}</td>'
    return f"<td>{e(str(v))}</td>"


def render_html(rows: list[dict[str, Any]], title: str = "sdfbake batch report") -> str:
    """The page for report rows (``report_row``): images embedded, full-size files linked
    relative to the page's folder."""
    e = html.escape
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    totals = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    heads = "".join(f'<th data-kind="{kind}" scope="col" class="col-{e(key)}">{e(h)}</th>' for key, h, kind in COLUMNS)
    bodies = []
    for r in rows:
        href = quote(r["name"])
        cells = "".join(_cell(k, kind, r) for k, _, kind in COLUMNS)
        detail = []
        if r.get("panel_uri"):
            detail.append(f'<p>validation: our render | mesh reference (Embree) | difference</p>'
                          f'<img src="{r["panel_uri"]}" alt="{e(r["name"])} validation panel">')
        else:
            detail.append('<p class="none">no validation panel for this mesh</p>')
        if r.get("full"):
            links = "".join(f'<a href="{href}/{quote(f)}">{e(label)}</a>' for f, label in r["full"])
            detail.append(f'<p class="full">full size (in the results folder): {links}</p>')
        detail.append(f'<p>source: <code>{e(str(r.get("source", "")))}</code></p>')
        bodies.append(
            f'<tbody data-name="{e(r["name"])}"><tr class="mesh-row" id="row-{e(r["name"])}">{cells}</tr>'
            f'<tr class="detail" hidden><td colspan="{len(COLUMNS)}">{"".join(detail)}</td></tr></tbody>'
        )
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{e(title)}</title><style>{CSS}</style></head>\n"
        f'<body data-status="loading"><h1>{e(title)}</h1>'
        f'<p class="totals">{len(rows)} meshes: {e(totals)}. Click a column to sort, a row for its validation panel. '
        "The pictures are embedded thumbnails: this page shows them on its own. The full-size "
        "files it links (turntable GIF, contact sheet, validation panel) are files of the results "
        "folder, beside this page: those links need the folder.</p>"
        f'<table id="meshes"><thead><tr>{heads}</tr></thead>\n' + "\n".join(bodies) + "\n</table>"
        f"<script>{JS}</script></body></html>\n"
    )


def write_report(out_dir: str | Path, sources: dict[str, Path], stop_after: str = "validate") -> Path:
    """``<out_dir>/report.html`` for the meshes ``sources`` (name → original file)."""
    from concurrent.futures import ThreadPoolExecutor

    from sdfbake.pipeline.workflow import cpu_count

    out_dir = Path(out_dir)
    with ThreadPoolExecutor(min(4, cpu_count())) as pool:  # Pillow decodes and encodes without the GIL
        rows = list(pool.map(lambda item: report_row(item[0], item[1], out_dir / item[0], stop_after),
                             sorted(sources.items())))
    path = out_dir / "report.html"
    write_bytes(path, render_html(rows).encode())
    log.info("report: %d meshes → %s", len(rows), path)
    return path
