"""Opens a report.html in a real browser (headless Chromium) and checks what a reader needs.

Usage: check_report_html.py REPORT_HTML WORD [WORD ...]
- the window title names the data: it contains every WORD;
- every chart of the file is drawn (each <svg> has a non-zero rendered size);
- no chart text is clipped (every <text> lies inside its chart's box);
- one colour per model: a legend entry's swatch has the same colour in every chart;
- legends do not cover curves: no drawn line point lies inside a legend's box.
The checks run in the page (a script added to a temporary copy), read back with --dump-dom.
Exits non-zero naming what failed; prints one JSON line of what it checked.
"""
import html
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

path, words = sys.argv[1], sys.argv[2:]
browser = next((b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)
if not browser:
    sys.exit("no Chromium found (.ci/run installs Debian's chromium)")

PROBE = r"""
<script>
window.addEventListener('load', () => {
  const out = {title: document.title, svgs: [], clipped: [], legends: {}, covered: []};
  const colourOf = el => el.getAttribute('stroke') && el.getAttribute('stroke') !== 'none' ? el.getAttribute('stroke') : el.getAttribute('fill');
  document.querySelectorAll('svg').forEach((svg, si) => {
    const box = svg.getBoundingClientRect();
    const caption = [...svg.querySelectorAll('text')].map(t => t.textContent).sort((a, b) => b.length - a.length)[0] || '';
    out.svgs.push({w: box.width, h: box.height, caption});
    const vb = svg.viewBox.baseVal;
    // Screen boxes: they include each label's own rotation (getBBox would not).
    svg.querySelectorAll('text').forEach(t => {
      const r = t.getBoundingClientRect();
      const b = {x: r.left - box.left, y: r.top - box.top, width: r.width, height: r.height};
      if (t.textContent.trim() && (b.x < -1 || b.y < -1 || b.x + b.width > box.width + 1 || b.y + b.height > box.height + 1))
        out.clipped.push({chart: si, text: t.textContent.trim(), x: b.x, y: b.y, w: b.width, h: b.height});
    });
    // plotters draws a legend as a framed rectangle, then per entry a swatch and its label.
    const els = [...svg.querySelectorAll('*')];
    const frames = els.filter(e => e.tagName === 'rect' && e.getAttribute('stroke') && e.getAttribute('fill') === '#FFFFFF' && +e.getAttribute('width') < vb.width * 0.9);
    frames.forEach(f => {
      out.frames = (out.frames || 0) + 1;
      let entries = 0;
      const fx = +f.getAttribute('x'), fy = +f.getAttribute('y'), fw = +f.getAttribute('width'), fh = +f.getAttribute('height');
      const inside = (x, y) => x > fx && x < fx + fw && y > fy && y < fy + fh;
      const start = els.indexOf(f);
      // An entry: a label inside the frame and the mark left of it at the same height.
      const centre = e => { const b = e.getBBox(); return [b.x + b.width / 2, b.y + b.height / 2, b.x]; };
      const inFrame = els.filter(e => e.tagName !== 'rect' && e.tagName !== 'svg' && e.getBBox && inside(...centre(e).slice(0, 2)));
      const marks = inFrame.filter(e => e.tagName !== 'text' && colourOf(e));
      inFrame.filter(e => e.tagName === 'text' && e.textContent.trim()).forEach(e => {
        const [, ty, tx] = centre(e);
        const mark = marks.filter(m => centre(m)[0] < tx && Math.abs(centre(m)[1] - ty) < 8).sort((a, b) => Math.abs(centre(a)[1] - ty) - Math.abs(centre(b)[1] - ty))[0];
        if (mark) { entries++; (out.legends[e.textContent.trim()] = out.legends[e.textContent.trim()] || []).push({chart: si, colour: colourOf(mark).toUpperCase()}); }
      });
      if (!entries) out.empty_legends = (out.empty_legends || []).concat([{chart: si, caption, w: fw}]);
      // Curves: polylines drawn before the legend (the legend is drawn last).
      els.slice(0, start).filter(e => e.tagName === 'polyline').forEach(pl => {
        const pts = (pl.getAttribute('points') || '').trim().split(/\s+/).map(p => p.split(',').map(Number));
        const hits = pts.filter(([x, y]) => inside(x, y)).length;
        if (hits) out.covered.push({chart: si, caption, points: hits});
      });
    });
  });
  const pre = document.createElement('pre');
  pre.id = '__report_check';
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>
"""

src = open(path, encoding="utf-8").read()
n_svg_source = src.count("<svg")
with tempfile.TemporaryDirectory() as tmp:
    probe = os.path.join(tmp, "report.html")
    open(probe, "w", encoding="utf-8").write(src.replace("</body>", PROBE + "</body>"))
    r = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--user-data-dir=" + os.path.join(tmp, "profile"), "--window-size=1280,900", "--virtual-time-budget=5000", "--dump-dom", "file://" + probe],
        capture_output=True, text=True, timeout=120,
    )
m = re.search(r'<pre id="__report_check">(.*?)</pre>', r.stdout, re.S)
if not m:
    sys.exit(f"{path}: the browser gave no result (exit {r.returncode}): {r.stderr[-2000:]}")
out = json.loads(html.unescape(m.group(1)))
fails = []
for w in words:
    if w.lower() not in out["title"].lower():
        fails.append(f"the title {out['title']!r} does not name {w!r}")
if len(out["svgs"]) != n_svg_source or n_svg_source == 0:
    fails.append(f"{len(out['svgs'])} charts rendered, {n_svg_source} in the file")
fails += [f"chart {i} ({s['caption']!r}) rendered {s['w']}×{s['h']}" for i, s in enumerate(out["svgs"]) if s["w"] < 50 or s["h"] < 50]
fails += [f"chart {c['chart']}: text {c['text']!r} clipped at ({c['x']:.0f}, {c['y']:.0f}, {c['w']:.0f}×{c['h']:.0f})" for c in out["clipped"]]
for name, uses in out["legends"].items():
    colours = {u["colour"] for u in uses}
    if len(colours) > 1:
        fails.append(f"{name!r} has {len(colours)} colours across charts: {sorted(colours)}")
fails += [f"chart {c['chart']} ({c['caption'].strip()!r}): a legend {c['w']:.0f} px wide with no entry that has its mark" for c in out.get("empty_legends", [])]
if not out.get("frames"):
    fails.append("no chart has a legend")
fails += [f"chart {c['chart']} ({c['caption']!r}): the legend covers {c['points']} points of a curve" for c in out["covered"]]
if os.environ.get("CHECK_DEBUG"): print(json.dumps(out["legends"]))
if fails:
    sys.exit(f"{path}:\n  " + "\n  ".join(fails))
print(json.dumps({"charts": len(out["svgs"]), "legends": out["frames"], "models_in_legends": sorted(out["legends"]), "title": out["title"]}))
