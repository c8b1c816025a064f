"""The tiny run's report.html in a real headless browser (Chromium): every image decodes, every section has content.

The report itself has no script; the test loads a copy of it with one probe script appended that,
after the page's ``load`` event, writes what the browser decoded (each image's natural size) and
each section's text and content into the DOM, which ``chromium --headless --dump-dom`` prints.
Skipped, with the reason, where no Chromium is installed (``apt-get install chromium`` on Debian).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from tests.fixtures_tiny_run import tiny_run  # noqa: F401  (shared session fixture)

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

PROBE = """<script>
window.addEventListener('load', () => {
  const imgs = [...document.images].map(i => ({alt: i.alt, complete: i.complete, w: i.naturalWidth,
                                              h: i.naturalHeight}));
  const secs = [...document.querySelectorAll('section')].map(s => ({id: s.id,
      text: (s.innerText || '').trim().length,
      heading: !!s.querySelector('h2'),
      content: s.querySelectorAll('img, table, li, pre').length}));
  const pre = document.createElement('pre');
  pre.id = 'browser-probe';
  pre.textContent = JSON.stringify({title: document.title, images: imgs, sections: secs});
  document.body.appendChild(pre);
});
</script>"""


def _browser():
    for b in BROWSERS:
        path = shutil.which(b)
        if path:
            return path
    return None


def probe(html_path, tmp_path) -> dict:
    """Load a copy of ``html_path`` (with the probe appended) in headless Chromium; the probe's findings."""
    exe = _browser()
    if exe is None:
        pytest.skip(f"no headless browser found ({', '.join(BROWSERS)} not on PATH; Debian: apt-get install chromium)")
    doc = html_path.read_text(encoding="utf-8")
    assert "</body>" in doc, f"{html_path}: no </body>"
    page = tmp_path / "probe.html"
    page.write_text(doc.replace("</body>", PROBE + "</body>", 1), encoding="utf-8")
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=20000", "--dump-dom", page.as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="browser-probe">(.*?)</pre>', proc.stdout, re.S)
    assert m, f"the probe did not run in {exe} (rc {proc.returncode}):\n{proc.stderr[-3000:]}"
    import html

    return json.loads(html.unescape(m.group(1)))


def test_report_loads_in_a_headless_browser_with_every_image_decoded_and_every_section_filled(tiny_run, tmp_path):  # noqa: F811
    report = tiny_run / "report" / "report.html"
    found = probe(report, tmp_path)
    assert found["title"].startswith("fabric_jax run report")
    imgs = found["images"]
    pngs = sorted(p.stem for p in (tiny_run / "report").glob("*.png"))
    assert sorted(i["alt"] for i in imgs if i["alt"] != "mjx_rollout") == pngs, "one <img> per figure file"
    bad = [i for i in imgs if not (i["complete"] and i["w"] >= 300 and i["h"] >= 200)]
    assert not bad, f"images the browser could not decode (or tiny): {bad}"
    secs = {s["id"]: s for s in found["sections"]}
    assert {"summary", "sanity"} <= set(secs) and set(pngs) <= set(secs)
    empty = [s for s in secs.values() if not (s["heading"] and s["text"] > 20 and s["content"] > 0)]
    assert not empty, f"sections without content: {empty}"


def test_the_probe_sees_a_broken_image(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><head><title>t</title></head><body><section id="s"><h2>x</h2>'
                    '<p>some text here to fill the section</p><img alt="bad" src="data:image/png;base64,AAAA">'
                    '</section></body></html>', encoding="utf-8")
    found = probe(page, tmp_path)
    assert found["images"] == [{"alt": "bad", "complete": True, "w": 0, "h": 0}]
