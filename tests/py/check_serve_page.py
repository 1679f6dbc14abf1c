"""`pipeline serve --replay` as an operator sees it: the map page in a real browser (headless
Chromium) draws the aircraft and their fans and refreshes itself, and /api/forecasts is valid
GeoJSON with K samples per forecast aircraft.

Usage: check_serve_page.py PIPELINE_BIN FORECAST_WORKDIR REPLAY_PATH
Exits non-zero naming what failed; prints one JSON line of what it checked.
"""
import html
import json
import re
import shutil
import subprocess
import sys
import time
import urllib.request

exe, workdir, replay = sys.argv[1:4]
browser = next((b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)
if not browser:
    sys.exit("no Chromium found (.ci/run installs Debian's chromium)")

K = 10
srv = subprocess.Popen(
    [exe, "--no-progress", "serve", "--model", workdir, "--replay", replay, "--speed", "60", "--steps", "1", "--k", str(K),
     "--listen", "127.0.0.1:0"],
    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
failures = []
try:
    line = srv.stdout.readline()
    m = re.search(r"http://([^/]+)/", line)
    if not m:
        sys.exit(f"no address in {line!r}: {srv.stderr.read()}")
    base = f"http://{m.group(1)}"

    def get(path):
        with urllib.request.urlopen(base + path, timeout=30) as r:
            return r.status, r.read().decode()

    # Wait for a cycle with forecasts.
    t0 = time.time()
    while True:
        fc = json.loads(get("/api/forecasts")[1])
        if fc.get("cycle") and fc["cycle"]["aircraft_forecast"] >= 3:
            break
        if time.time() - t0 > 120:
            sys.exit(f"no cycle with forecasts after 120 s: {fc.get('cycle')}")
        time.sleep(0.5)

    # The GeoJSON.
    if fc["type"] != "FeatureCollection":
        failures.append("not a FeatureCollection")
    kinds = {}
    future = fc["cycle"]["future"]
    for f in fc["features"]:
        p, g = f["properties"], f["geometry"]
        kinds[p["kind"]] = kinds.get(p["kind"], 0) + 1
        coords = {"Point": lambda c: [c], "LineString": lambda c: c, "Polygon": lambda c: c[0],
                  "MultiLineString": lambda c: [q for l in c for q in l]}[g["type"]](g["coordinates"])
        if not all(-180 <= c[0] <= 180 and -90 <= c[1] <= 90 and len(c) == 3 for c in coords):
            failures.append(f"{p['kind']} of {p.get('icao24')}: coordinates outside WGS84 lon/lat/alt")
        if p["kind"] == "samples" and (len(g["coordinates"]) != K or any(len(l) != future + 1 for l in g["coordinates"])):
            failures.append(f"samples of {p['icao24']}: {len(g['coordinates'])} lines, not K = {K} of {future + 1} points")
        if p["kind"] == "band_80" and g["coordinates"][0][0] != g["coordinates"][0][-1]:
            failures.append(f"band of {p['icao24']}: ring not closed")
        if p["kind"] == "mean" and len(p["steps"]) != future:
            failures.append(f"mean of {p['icao24']}: {len(p['steps'])} steps, not {future}")
    n_fc = fc["cycle"]["aircraft_forecast"]
    for k in ("samples", "mean", "band_80", "track"):
        if kinds.get(k, 0) != n_fc:
            failures.append(f"{kinds.get(k, 0)} {k} features for {n_fc} aircraft forecast")

    # The page in Chromium. Virtual time stands still while the page's long poll waits for the
    # next cycle, so the budget buys a number of refreshes, each a real new cycle.
    dom = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=1500", "--dump-dom", base + "/"],
        capture_output=True, text=True, timeout=120).stdout
    draws = int(re.search(r'id="map"[^>]*data-draws="(\d+)"', dom).group(1)) if re.search(r'id="map"[^>]*data-draws="(\d+)"', dom) else 0
    seen = re.search(r'data-cycles-seen="(\d+)"', dom)
    seen = int(seen.group(1)) if seen else 0
    circles = len(re.findall(r'<circle[^>]*class="aircraft', dom))
    fans = len(re.findall(r'<polyline[^>]*class="fan"', dom))
    bands = len(re.findall(r'<polygon[^>]*class="band"', dom))
    titles = [html.unescape(t) for t in re.findall(r"<title>([^<]*)</title>", dom)]
    if draws < 2 or seen < 2:
        failures.append(f"the page did not refresh: {draws} draws, {seen} distinct cycles")
    if circles < 3:
        failures.append(f"{circles} aircraft drawn")
    if fans < 3 * K or bands < 3:
        failures.append(f"{fans} fan lines and {bands} bands drawn")
    if not any(" ft" in t and " kt" in t for t in titles):
        failures.append("no aircraft tooltip with altitude and speed")
    if "aircraft forecast" not in dom:
        failures.append("no status line")
    status, health = get("/healthz")
    metrics = get("/metrics")[1]
    if status != 200 or "tcfm_serve_cycle_seconds_last" not in metrics:
        failures.append(f"healthz {status} {health} / metrics")
    print(json.dumps({"draws": draws, "cycles_seen": seen, "aircraft_drawn": circles, "fan_lines": fans, "bands": bands,
                      "geojson_kinds": kinds, "failures": failures}))
finally:
    srv.kill()
    srv.wait()
sys.exit("\n".join(failures) if failures else 0)
