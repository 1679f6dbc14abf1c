"""The same ETL as `pipeline bench etl`, done with the traffic library, for the speed comparison.

Usage: python3 benches/traffic_etl.py ../shared/data/opensky/paris
Reads the hourly dumps, applies traffic's cleaning (stale repeats via last_position, default
median filter), splits flights at 10-min gaps, resamples to 30 s and cuts 10+60 windows with
min/max normalisation. Prints the wall time of each part.
"""
import glob
import gzip
import io
import sys
import tarfile
import time

import numpy as np
import pandas as pd
from traffic.core import Traffic

t0 = time.perf_counter()
frames = []
for f in sorted(glob.glob(sys.argv[1] + "/*.tar")):
    with tarfile.open(f) as t:
        for m in t.getmembers():
            frames.append(pd.read_csv(io.BytesIO(gzip.decompress(t.extractfile(m).read())), dtype={"icao24": str, "callsign": str, "squawk": str}))
df = pd.concat(frames, ignore_index=True)
t1 = time.perf_counter()
df = df[(df.time - df.lastcontact) <= 15].dropna(subset=["lat", "lon", "baroaltitude"])
df = df.rename(columns={"lat": "latitude", "lon": "longitude", "baroaltitude": "altitude", "heading": "track",
                        "velocity": "groundspeed", "vertrate": "vertical_rate", "lastposupdate": "last_position"})
df["timestamp"] = pd.to_datetime(df.time, unit="s", utc=True)
df["callsign"] = df.callsign.str.strip()
t = Traffic(df)
windows = []
n_flights = 0
for flight in t.iterate(by="10 min"):
    if flight.duration < pd.Timedelta(minutes=35):
        continue
    n_flights += 1
    g = flight.filter().resample("30s").data
    arr = g[["longitude", "latitude", "altitude"]].to_numpy()
    for s in range(0, len(arr) - 70 + 1):
        windows.append(arr[s : s + 70])
t2 = time.perf_counter()
if windows:
    w = np.stack(windows)
    lo, hi = w.min(axis=(0, 1)), w.max(axis=(0, 1))
    wn = 2 * (w - lo) / (hi - lo) - 1
t3 = time.perf_counter()
print(f"traffic ETL: {len(df)} rows after cleaning, {n_flights} flights, {len(windows)} windows; "
      f"read {t1 - t0:.2f} s, clean+segment+resample {t2 - t1:.2f} s, window {t3 - t2:.2f} s, total {t3 - t0:.2f} s")
