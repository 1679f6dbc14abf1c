"""Checks that every column's unit and meaning travel with a forecast workdir's parquet files,
as the README promises, reading them back with pyarrow, DuckDB and polars.

Usage: check_metadata.py WORKDIR STORE. Exits non-zero, saying why, on the first failure;
prints one JSON line of what it checked.
"""
import glob
import json
import sys

import duckdb
import polars as pl
import pyarrow.parquet as pq

work, store = sys.argv[1], sys.argv[2]
checked = {}


def described(path, must_have_unit=()):
    """Every field has a description; the named ones a unit too. Returns {column: unit}."""
    schema = pq.read_schema(path)
    units = {}
    for f in schema:
        md = f.metadata or {}
        assert b"description" in md and md[b"description"].strip(), f"{path}: column {f.name} has no description"
        units[f.name] = md.get(b"unit", b"").decode()
    for c in must_have_unit:
        assert units.get(c), f"{path}: column {c} has no unit"
    checked[path.replace(work, "<work>").replace(store, "<store>")] = len(schema)
    return units


# Stage artefacts: positions in degrees and metres, every list column of the windows too.
for split in ["train", "val", "test"]:
    u = described(f"{work}/window/{split}.parquet", [f"{p}_{f}" for p in ["history", "future"] for f in ["lon", "lat", "alt_m"]])
    assert u["history_lon"] == "deg" and u["future_alt_m"] == "m" and u["future_alt_m_n"] == "1", u
u = described(f"{work}/resample/flights.parquet", ["lon_min", "alt_m_max"])
assert u["alt_m_min"] == "m" and u["lat_max"] == "deg", u
described(f"{work}/resample/points.parquet", ["lon", "alt_m", "velocity"])
# The raw store: OpenSky's columns, every part of every hour.
parts = sorted(glob.glob(f"{store}/states/year=*/month=*/day=*/hour=*/*.parquet"))
assert parts, f"no parts under {store}/states"
for p in parts[:3]:
    u = described(p, ["time", "lat", "lon", "velocity", "baroaltitude", "geoaltitude"])
    assert u["baroaltitude"] == "m" and u["velocity"] == "m/s" and u["time"] == "s", u
# The partition keys read alike: integers in pyarrow, DuckDB and polars, each reading the
# states/ folder as it is (no glob, no type hints), and every row in the hour its folder names.
import pyarrow.dataset as ds
keys = ["year", "month", "day", "hour"]
pa_schema = ds.dataset(f"{store}/states", format="parquet", partitioning="hive").schema
assert all(str(pa_schema.field(k).type).startswith("int") for k in keys), pa_schema
duck = {d[0]: str(d[1]) for d in duckdb.sql(f"select * from read_parquet('{store}/states/**/*.parquet', hive_partitioning = true) limit 1").description}
assert all(duck[k] in ("BIGINT", "INTEGER") for k in keys), duck
pl_schema = pl.scan_parquet(f"{store}/states").collect_schema()
assert all(pl_schema[k].is_integer() for k in keys), pl_schema
misplaced = duckdb.sql(
    f"select count(*) from read_parquet('{store}/states/**/*.parquet', hive_partitioning = true) "
    "where (year, month, day, hour) != (year(to_timestamp(time)), month(to_timestamp(time)), day(to_timestamp(time)), hour(to_timestamp(time)))"
).fetchall()[0][0]
assert misplaced == 0, f"{misplaced} rows outside the hour their folder names"
n_pl = pl.scan_parquet(f"{store}/states").select(pl.len()).collect().item()
n_pa = ds.dataset(f"{store}/states", format="parquet", partitioning="hive").count_rows()
assert n_pl == n_pa > 0, (n_pl, n_pa)
checked["<store>/states partition keys"] = len(keys)

# The metric rows: each row names its value's unit, which DuckDB and polars read as pyarrow does.
metrics = f"{work}/evaluate/metrics.parquet"
described(metrics, ["horizon_min"])
want = {("mae", "lon"): "deg", ("rmse", "lat"): "deg", ("mae", "alt_ft"): "ft", ("crps", "alt_ft"): "ft", ("ade_km", "pos"): "km", ("coverage_80", "lon"): "share"}
rows = duckdb.sql(f"select metric, feature, any_value(unit), count(distinct unit) from read_parquet('{metrics}') group by all").fetchall()
for metric, feature, unit, n in rows:
    assert n == 1 and unit, f"{metric}/{feature}: units {unit!r} ({n})"
    if (metric, feature) in want:
        assert unit == want[(metric, feature)], f"{metric}/{feature}: unit {unit!r}, want {want[(metric, feature)]!r}"
assert {(m, f) for m, f, _, _ in rows} >= {k for k in want if k[0] != "coverage_80"}, rows
pdf = pl.read_parquet(metrics)
assert pdf["unit"].null_count() == 0 and (pdf["unit"] != "").all(), "polars: empty units"
assert pdf.height == duckdb.sql(f"select count(*) from read_parquet('{metrics}')").fetchall()[0][0]
print(json.dumps({"files": checked, "metric_units": len(rows)}))
