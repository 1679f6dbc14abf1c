"""Checks the window parquet of a workdir against the raw store, with pyarrow and DuckDB.

Usage: check_windows.py WORKDIR STORE. Exits non-zero, saying why, on the first failure.
Prints one JSON line of what it checked.
"""
import bisect
import glob
import json
import sys

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

work, store = sys.argv[1], sys.argv[2]
meta = json.load(open(f"{work}/window/metadata.json"))
step = meta["step_s"]
norm = meta["normalisation"]
con = duckdb.connect()

# The raw store is Hive-partitioned parquet that DuckDB reads as is.
raw = con.execute(
    f"select icao24, time, lat, lon, baroaltitude, year, month, day, hour from read_parquet('{store}/states/**/*.parquet', hive_partitioning=true)"
).fetchall()
assert raw, "empty store"
keys = {(r[0], r[1]) for r in raw}
assert len(keys) == len(raw), f"store rows not unique on (icao24, time): {len(raw)} rows, {len(keys)} keys"
for r in raw[:1000]:
    import datetime as dt
    d = dt.datetime.fromtimestamp(r[1], dt.timezone.utc)
    assert (r[5], r[6], r[7], r[8]) == (d.year, d.month, d.day, d.hour), f"row {r[:2]} in partition {r[5:]}"
by_icao = {}
for icao, t, lat, lon, alt, *_ in raw:
    by_icao.setdefault(icao, []).append((t, lat, lon, alt))
times = {}
for k, v in by_icao.items():
    v.sort()
    times[k] = [r[0] for r in v]

# Cleaned points that survived into flights, to know which raw rows the grid was built from.
# Stage artefacts carry time as TIMESTAMP (UTC); epoch() gives the raw store's seconds back.
# Segment writes one Hive partition per store hour (segment/points/epoch_hour=H/*.parquet).
seg_glob = f"{work}/segment/points/*/*.parquet"
seg = con.execute(f"select flight_id, epoch(time)::bigint, lat, lon, alt_m from read_parquet('{seg_glob}')").fetchall()
seg_type = con.execute(f"select typeof(time) from read_parquet('{seg_glob}') limit 1").fetchall()[0][0]
assert seg_type == "TIMESTAMP WITH TIME ZONE", f"segment/points time is {seg_type}"
hours = con.execute(f"select count(distinct epoch_hour), min(epoch_hour) from read_parquet('{seg_glob}', hive_partitioning = true)").fetchone()
assert hours[0] >= 1 and 400_000 < hours[1] < 600_000, f"epoch_hour partitions: {hours}"
seg_file = sorted(glob.glob(seg_glob))[0]
# Units and meanings travel with the files as field metadata.
md = pq.read_schema(seg_file).field("alt_m").metadata or {}
assert md.get(b"unit") == b"m" and b"barometric" in md.get(b"description", b""), f"alt_m metadata: {md}"
md = pq.read_schema(f"{work}/resample/points.parquet").field("velocity").metadata or {}
assert md.get(b"unit") == b"m/s" and b"ground speed" in md.get(b"description", b""), f"velocity metadata: {md}"
kept = {(fid, t): (lat, lon, alt) for fid, t, lat, lon, alt in seg}

flights_by_split = {}
window_ids = []
checked_points = exact_points = 0
for split in ("train", "val", "test"):
    t = pq.read_table(f"{work}/window/{split}.parquet")
    for c in ("start_time", "forecast_time"):
        ty = t.schema.field(c).type
        assert pa.types.is_timestamp(ty) and ty.unit == "ms" and ty.tz == "UTC", f"{split}: {c} is {ty}"
    assert t.num_rows == meta["counts"][split]["windows"], f"{split}: {t.num_rows} rows vs metadata {meta['counts'][split]}"
    cols = t.to_pydict()
    window_ids += cols["window_id"]
    flights_by_split[split] = set(cols["flight_id"])
    assert flights_by_split[split] <= set(meta["flights"][split]), f"{split}: window of a flight not in its split"
    for i in range(0, t.num_rows, max(1, t.num_rows // 60)):
        fid = cols["flight_id"][i]
        icao = fid.split("_")[0]
        start = int(cols["start_time"][i].timestamp())
        assert int(cols["forecast_time"][i].timestamp()) == start + (meta["history"] - 1) * step
        for part, n, t0 in (("history", meta["history"], start), ("future", meta["future"], start + meta["history"] * step)):
            lon, lat, alt = cols[f"{part}_lon"][i], cols[f"{part}_lat"][i], cols[f"{part}_alt_m"][i]
            assert len(lon) == len(lat) == len(alt) == n, f"{part} length"
            for f, vals in (("lon", lon), ("lat", lat), ("alt_m", alt)):
                r = norm[f]
                for x, xn in zip(vals, cols[f"{part}_{f}_n"][i]):
                    want = 2 * (x - r["min"]) / (r["max"] - r["min"]) - 1
                    assert abs(want - xn) < 1e-5, f"normalised {f}: {xn} vs {want}"
            rows, ts = by_icao[icao], times[icao]
            for j in range(n):
                tj = t0 + j * step
                # The raw rows around tj.
                k = bisect.bisect_right(ts, tj)
                assert 0 < k, f"{fid}: grid time {tj} before the raw rows"
                lo = rows[k - 1]
                hi = lo if lo[0] == tj else (rows[k] if k < len(rows) else None)
                assert hi, f"{fid}: grid time {tj} after the raw rows"
                checked_points += 1
                if (fid, lo[0]) in kept and (fid, hi[0]) in kept and kept[(fid, lo[0])][:2] == (lo[1], lo[2]) and kept[(fid, hi[0])][:2] == (hi[1], hi[2]):
                    w = 0.0 if hi[0] == lo[0] else (tj - lo[0]) / (hi[0] - lo[0])
                    want_lat = lo[1] + (hi[1] - lo[1]) * w
                    want_lon = lo[2] + (hi[2] - lo[2]) * w
                    assert abs(lat[j] - want_lat) < 1e-9, f"{fid} t={tj}: lat {lat[j]} vs raw interpolation {want_lat}"
                    assert abs(lon[j] - want_lon) < 1e-9, f"{fid} t={tj}: lon {lon[j]} vs raw interpolation {want_lon}"
                    exact_points += 1
                else:
                    # A raw neighbour was cleaned away: the point still lies between nearby raw positions.
                    g = meta["config"]["window"]["max_position_gap_s"]
                    near = rows[bisect.bisect_left(ts, tj - g) : bisect.bisect_right(ts, tj + g)]
                    assert min(r[1] for r in near) - 1e-9 <= lat[j] <= max(r[1] for r in near) + 1e-9, f"{fid} t={tj}: lat off the raw track"

# window_id is a key over the whole run, so rows of the three files can be joined and tracked.
assert len(set(window_ids)) == len(window_ids), f"window_id repeats across splits: {len(window_ids) - len(set(window_ids))} duplicates"
a, b, c = flights_by_split["train"], flights_by_split["val"], flights_by_split["test"]
assert not (a & b or a & c or b & c), "a flight is in two splits"
# Normalisation ranges come from train flights only.
train_ids = ",".join(f"'{f}'" for f in meta["flights"]["train"])
lo_lon, hi_lon = con.execute(
    f"select min(lon), max(lon) from read_parquet('{work}/resample/points.parquet') where flight_id in ({train_ids})"
).fetchone()
assert abs(lo_lon - norm["lon"]["min"]) < 1e-12 and abs(hi_lon - norm["lon"]["max"]) < 1e-12, "lon range is not the train range"
assert exact_points >= 0.5 * checked_points, f"only {exact_points}/{checked_points} points had both raw neighbours kept"
print(json.dumps({"checked_points": checked_points, "exact_points": exact_points, "flights": {k: len(v) for k, v in flights_by_split.items()}}))
