//! End-to-end tests of the `pipeline` binary on the real OpenSky recordings in `../shared/data`.
//! One test binary on purpose (each extra binary relinks polars-sized dependency trees).
//! Python with pyarrow and duckdb is required (`.ci/run` installs them): analysts read our
//! parquet with them, so the tests do too.

use std::collections::HashSet;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A model configuration small enough for tests (seconds on 2 cores).
const TINY_MODELS: &str = "[models]\nreplicas = 1\nsampling_steps = 2\nddpm_sampling_steps = 2\neval_windows = 12\nsteps_study = [1, 2]\nsteps_study_windows = 4\n[models.unet]\ndim = 8\ndim_mults = [1, 2]\n[models.train]\nsteps = 6\nbatch_size = 8\nval_every = 3\nval_windows = 16\ncheckpoint_every = 3\nema_start = 2\n[models.flightbert]\nd_model = 16\nn_layers = 1\nd_ff = 32\nsteps = 5\nbatch_size = 8\n";

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_pipeline")
}

fn shared() -> PathBuf {
    let p = std::env::var("TCFM_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/opensky"));
    assert!(p.join("savan").is_dir(), "real data not found at {} (set TCFM_SHARED_DATA)", p.display());
    p
}

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

fn pipeline(args: &[&str]) -> Output {
    Command::new(exe()).arg("--no-progress").args(args).output().unwrap()
}

fn ok(out: &Output) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "pipeline failed ({:?})\nstdout:\n{stdout}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs a Python snippet (with duckdb/pyarrow) and returns its stdout.
fn python(code: &str, args: &[&str]) -> String {
    let out = Command::new("python3").arg("-c").arg(code).args(args).output().expect("python3 is needed by the tests");
    assert!(out.status.success(), "python failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// (rows, distinct (icao24, time)) of a store, as DuckDB reads it.
fn store_counts(store: &Path) -> (u64, u64) {
    let out = python(
        "import duckdb,sys; print(*duckdb.connect().execute(f\"select count(*), count(distinct (icao24, time)) from read_parquet('{sys.argv[1]}/**/*.parquet', hive_partitioning=true)\").fetchone())",
        &[s(store)],
    );
    let v: Vec<u64> = out.split_whitespace().map(|x| x.parse().unwrap()).collect();
    (v[0], v[1])
}

/// Rows in the OpenSky files themselves, counted independently with Python's tarfile/gzip/csv.
fn rows_in_files(dir: &Path) -> u64 {
    python(
        "import sys,tarfile,gzip,csv,io,glob\nn=0\nfor f in glob.glob(sys.argv[1]+'/*.tar'):\n  t=tarfile.open(f)\n  for m in t.getmembers():\n    r=csv.reader(io.TextIOWrapper(gzip.open(t.extractfile(m)),'utf-8'))\n    next(r); n+=sum(1 for _ in r)\nprint(n)",
        &[s(dir)],
    )
    .parse()
    .unwrap()
}

fn line<'a>(stdout: &'a str, prefix: &str) -> &'a str {
    stdout.lines().find(|l| l.starts_with(prefix)).unwrap_or_else(|| panic!("no {prefix:?} line in:\n{stdout}"))
}

fn count_in(line: &str, key: &str) -> u64 {
    let i = line.find(&format!("{key} ")).unwrap_or_else(|| panic!("no {key:?} in {line:?}"));
    line[i + key.len() + 1..].split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
}

#[test]
fn savan_gives_its_18_flights_and_windows_match_the_raw_rows() {
    let d = tmp();
    let (store, work) = (d.path().join("store"), d.path().join("work"));
    let savan = shared().join("savan");
    let out = ok(&pipeline(&["ingest", "dump", s(&savan), "--store", s(&store)]));
    let expected_rows = rows_in_files(&savan);
    assert!(out.contains(&format!("{expected_rows} rows read, {expected_rows} stored")), "{out}");
    let out = ok(&pipeline(&["run", "forecast", "--store", s(&store), "--workdir", s(&work), "--until", "window"]));
    assert_eq!(count_in(line(&out, "segment:"), "flights"), 18, "{out}");
    // Every stage prints one summary line with rows in/out and its time.
    for st in ["clean:", "segment:", "resample:", "window:"] {
        let l = line(&out, st);
        assert!(l.contains("rows in") && l.contains(" out") && l.ends_with(" s"), "{l}");
    }
    let n_flights = python(
        "import duckdb,sys; print(duckdb.connect().execute(f\"select count(distinct flight_id) from read_parquet('{sys.argv[1]}/segment/points/*/*.parquet')\").fetchone()[0])",
        &[s(&work)],
    );
    assert_eq!(n_flights, "18");
    let check = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/check_windows.py");
    let out = Command::new("python3").arg(&check).arg(&work).arg(&store).output().unwrap();
    assert!(out.status.success(), "window check failed:\n{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    // Re-running with nothing changed skips every stage; a new window config re-runs only window.
    let rcfg = d.path().join("reports.toml");
    fs::write(&rcfg, format!("[run]\nreports_dir = {:?}\n{TINY_MODELS}", s(&d.path().join("reports")))).unwrap();
    ok(&pipeline(&["run", "forecast", "--config", s(&rcfg), "--store", s(&store), "--workdir", s(&work)]));
    let again = ok(&pipeline(&["run", "forecast", "--config", s(&rcfg), "--store", s(&store), "--workdir", s(&work)]));
    for st in ["clean:", "segment:", "resample:", "window:", "train:", "evaluate:", "report:"] {
        assert!(line(&again, st).ends_with("(up to date, skipped)"), "{again}");
    }
    #[cfg(feature = "query")]
    query_reads_the_store_and_every_artefact(&store, &work, expected_rows);
    // Every column's unit and meaning travel with the files, read back by pyarrow, DuckDB and polars.
    let check = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/check_metadata.py");
    let out = Command::new("python3").arg(&check).arg(&work).arg(&store).output().unwrap();
    assert!(
        out.status.success(),
        "metadata check failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );

    let cfg = d.path().join("stride.toml");
    fs::write(&cfg, format!("[run]\nreports_dir = {:?}\n[window]\nstride = 5\n{TINY_MODELS}", s(&d.path().join("reports")))).unwrap();
    let third = ok(&pipeline(&["run", "forecast", "--config", s(&cfg), "--store", s(&store), "--workdir", s(&work)]));
    assert!(line(&third, "resample:").ends_with("(up to date, skipped)"), "{third}");
    let w1 = count_in(line(&again, "window:"), "train_windows");
    assert!(again.contains("evaluate:") && again.contains("report:"), "{again}");
    let w5 = count_in(line(&third, "window:"), "train_windows");
    assert!(!line(&third, "window:").ends_with("skipped)") && w5 * 4 < w1, "stride 5 must cut the windows ~5×: {w1} → {w5}");

    // Turned copies retrain the models (and only they change), on the windows and 2 copies of each.
    let aug = d.path().join("augment.toml");
    let models = TINY_MODELS.replacen("[models]\n", "[models]\naugment = \"rotations\"\naugment_copies = 2\n", 1);
    fs::write(&aug, format!("[run]\nreports_dir = {:?}\n[window]\nstride = 5\n{models}", s(&d.path().join("reports")))).unwrap();
    let fourth = ok(&pipeline(&["run", "forecast", "--config", s(&aug), "--store", s(&store), "--workdir", s(&work)]));
    assert!(line(&fourth, "window:").ends_with("(up to date, skipped)"), "{fourth}");
    let train = fourth.lines().find(|l| l.starts_with("train:") && l.contains(" rows in")).unwrap_or_default();
    let trained_on: u64 = train.split_whitespace().nth(1).and_then(|n| n.parse().ok()).unwrap_or(0);
    assert!(count_in(train, "turned_copies") == 2 * w5 && trained_on == 3 * w5, "{train}");
    let md = fs::read_to_string(work.join("report/report.md")).unwrap();
    assert!(
        md.contains("trained on the train windows and 2 turned and mirrored copies of each"),
        "the report must say what the models learnt from"
    );

    // The first-step, history and spread options together: the models retrain, each card
    // carries a spread factor per future step and feature fitted on the validation windows
    // (and, where one paid for itself there, a floor, never negative),
    // the encoder sees motion in each window's heading frame with its speed, and the Findings
    // judge the first step.
    let lev = d.path().join("levers.toml");
    let models = TINY_MODELS.replacen(
        "[models]\n",
        "[models]\ntarget = \"kinematic\"\nhistory = \"motion\"\nframe = \"heading_and_speed\"\nspread = \"coverage_and_floor\"\n",
        1,
    );
    fs::write(&lev, format!("[run]\nreports_dir = {:?}\n[window]\nstride = 5\n{models}", s(&d.path().join("reports")))).unwrap();
    let fifth = ok(&pipeline(&["run", "forecast", "--config", s(&lev), "--store", s(&store), "--workdir", s(&work)]));
    let train = fifth.lines().find(|l| l.starts_with("train:") && l.contains(" rows in")).unwrap_or_default();
    assert!(count_in(train, "tcfm_spread_windows") > 0 && count_in(train, "ddpm_spread_windows") > 0, "{train}");
    for m in ["tcfm", "ddpm"] {
        let card: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(work.join(format!("train/{m}/model.json"))).unwrap()).unwrap();
        let spread = card["spread"].as_array().expect("a fitted spread in the card");
        assert_eq!(spread.len() as u64, card["horizon"].as_u64().unwrap(), "{m}: one factor triple per future step");
        assert!(spread.iter().flat_map(|f| f.as_array().unwrap()).all(|v| v.as_f64().is_some_and(|v| v > 0.0 && v.is_finite())));
        if let Some(floors) = card.get("spread_floor").and_then(|f| f.as_array()) {
            assert_eq!(floors.len(), spread.len(), "{m}: one floor triple per future step");
            assert!(floors.iter().flat_map(|f| f.as_array().unwrap()).all(|v| v.as_f64().is_some_and(|v| v >= 0.0 && v.is_finite())));
        }
        assert_eq!(card["target"]["history"], "motion");
        let frame = &card["target"]["heading"];
        assert!(frame["speed_scale"].as_f64().is_some_and(|v| v > frame["floor_km"].as_f64().unwrap()), "{frame}");
    }
    let md = fs::read_to_string(work.join("report/report.md")).unwrap();
    assert!(md.contains("First step (30 s ahead), T-CFM's MAE over constant velocity's"), "the Findings judge the first step");
}

/// `pipeline query` (feature `query`) on a full forecast workdir: its answers are DuckDB's and pyarrow's on the
/// same files; the store's `hour=` partition is an integer that prunes; bad SQL and a bad
/// `--out` are clear errors that leave an existing file alone.
#[cfg(feature = "query")]
fn query_reads_the_store_and_every_artefact(store: &Path, work: &Path, raw_rows: u64) {
    let q = |sql: &str| ok(&pipeline(&["query", "--workdir", s(work), "--store", s(store), sql]));
    let listed = ok(&pipeline(&["query", "--workdir", s(work), "--store", s(store), "--tables"]));
    for t in ["store ", "states ", "flights ", "resample_points ", "segment_points ", "windows ", "metrics ", "window_errors "] {
        assert!(listed.lines().any(|l| l.starts_with(t)), "table {t:?} missing:\n{listed}");
    }
    // A name two stages wrote is the later stage's file.
    assert!(listed.lines().any(|l| l.starts_with("points ") && l.ends_with("resample/points.parquet")), "{listed}");
    let n: u64 = q("select count(*) as n from store")
        .lines()
        .filter_map(|l| l.trim_matches(|c| c == '│' || c == ' ').parse().ok())
        .next()
        .expect("a count");
    assert_eq!(n, raw_rows, "the store table must hold every stored row");
    // hour is an integer partition: arithmetic on it works and a filter on it prunes to that hour.
    let d = tempfile::tempdir().unwrap();
    let hours = d.path().join("hours.csv");
    ok(&pipeline(&[
        "query",
        "--workdir",
        s(work),
        "--store",
        s(store),
        "--out",
        s(&hours),
        "select hour + 0 as h, count(*) as n from store group by hour order by h",
    ]));
    let ours = fs::read_to_string(&hours).unwrap();
    let theirs = python(
        "import sys,glob,re,collections,pyarrow.parquet as pq\nc=collections.Counter()\nfor f in glob.glob(sys.argv[1]+'/states/year=*/month=*/day=*/hour=*/*.parquet'):\n  c[int(re.search('hour=([0-9]+)',f).group(1))]+=pq.read_metadata(f).num_rows\nprint('h,n'); [print(f'{h},{c[h]}') for h in sorted(c)]",
        &[s(store)],
    );
    assert_eq!(ours.trim(), theirs.trim());
    // An artefact's answer is DuckDB's on the same file, written as parquet that pyarrow reads.
    let per_flight = d.path().join("per_flight.parquet");
    ok(&pipeline(&[
        "query",
        "--workdir",
        s(work),
        "--out",
        s(&per_flight),
        "select flight_id, count(*) as n, max(alt_m) as top from resample_points group by flight_id order by flight_id",
    ]));
    let a = python("import sys,pyarrow.parquet as pq; t=pq.read_table(sys.argv[1]).to_pylist(); print([(r['flight_id'],r['n'],round(r['top'],3)) for r in t])", &[s(&per_flight)]);
    let b = python(
        "import sys,duckdb; print([(f,n,round(t,3)) for f,n,t in duckdb.sql(f\"select flight_id, count(*), max(alt_m) from read_parquet('{sys.argv[1]}/resample/points.parquet') group by 1 order by 1\").fetchall()])",
        &[s(work)],
    );
    assert_eq!(a, b);
    let by_split = d.path().join("splits.csv");
    ok(&pipeline(&[
        "query",
        "--workdir",
        s(work),
        "--out",
        s(&by_split),
        "select split, count(*) as n, count(distinct window_id) as ids from windows group by split order by split",
    ]));
    let theirs = python("import sys,pyarrow.parquet as pq\nprint('split,n,ids')\nfor sp in ['test','train','val']:\n  n=pq.read_metadata(f'{sys.argv[1]}/window/{sp}.parquet').num_rows; print(f'{sp},{n},{n}')", &[s(work)]);
    assert_eq!(fs::read_to_string(&by_split).unwrap().trim(), theirs.trim());
    // Errors: an unknown table is named with the ones there are; a bad --out keeps the old file.
    let bad = pipeline(&["query", "--workdir", s(work), "select * from no_such_table"]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("no_such_table") && err.contains("flights"), "{err}");
    let bad = pipeline(&["query", "--workdir", s(work), "--out", s(&per_flight), "select nonsense("]);
    assert!(!bad.status.success());
    assert_eq!(a, python("import sys,pyarrow.parquet as pq; t=pq.read_table(sys.argv[1]).to_pylist(); print([(r['flight_id'],r['n'],round(r['top'],3)) for r in t])", &[s(&per_flight)]));
    let bad = pipeline(&["query", "--workdir", s(work), "--out", s(&d.path().join("x.txt")), "select 1 as one"]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains(".csv or .parquet"));
}

/// The T-CFM authors' data with their committed split (`pipelines/forecast-n202ga.toml`, the
/// inputs given as a pattern that leaves `segments.csv` out): windows come only from their
/// segments, their test segments are exactly our test split, and an edit of the split file
/// re-runs the window stage.
#[test]
fn n202ga_runs_on_the_authors_segments_and_split() {
    let d = tmp();
    let n202 = shared().join("n202ga");
    let split = d.path().join("segments.csv");
    fs::copy(n202.join("segments.csv"), &split).unwrap();
    let base = fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/forecast-n202ga.toml")).unwrap();
    let cfg_text = base
        .replace("\"../shared/data/opensky/n202ga/states_*.csv.tar\"", &format!("{:?}", format!("{}/states_*.csv.tar", s(&n202))))
        .replace("\"../shared/data/opensky/n202ga/segments.csv\"", &format!("{:?}", s(&split)));
    assert!(cfg_text.contains(s(&split)) && cfg_text.contains("states_*"), "the shipped config's paths changed:\n{base}");
    let cfg = d.path().join("n2.toml");
    fs::write(&cfg, &cfg_text).unwrap();
    let work = d.path().join("work");
    let out = ok(&pipeline(&["run", "forecast", "--config", s(&cfg), "--workdir", s(&work), "--until", "window"]));
    assert!(line(&out, "ingest:").starts_with("ingest: 71 files (71 new, 0 already stored, 0 failed)"), "{out}");
    let got = python(
        "import duckdb,sys\nw=sys.argv[1]\nfor sp in ('train','test'):\n    print(sp, duckdb.sql(f\"select count(*), string_agg(distinct flight_id, ',' order by flight_id) from read_parquet('{w}/window/{sp}.parquet')\").fetchall()[0])",
        &[s(&work)],
    );
    let authors_test = [9, 13, 15, 17, 21, 29, 34, 36];
    let test_line = got.lines().find(|l| l.starts_with("test")).unwrap();
    for seg in 0..37 {
        let id = format!("segment_{seg}");
        let in_test = test_line.split(['\'', ',']).any(|x| x == id);
        // segment_21 (70 rows) and segment_29 (34 rows) are too short for one 10 + 60 window.
        assert_eq!(in_test, authors_test.contains(&seg) && seg != 21 && seg != 29, "segment {seg}: {got}");
    }
    assert_eq!((count_in(line(&out, "window:"), "train_windows"), count_in(line(&out, "window:"), "val_windows")), (456, 0), "{out}");
    // `window.split_file_val` holds 15 % of the authors' train segments out for validation (a
    // seeded hash: 1, 11 and 30, which is too short for a window); the test segments stay.
    let held = d.path().join("n2-val.toml");
    assert!(cfg_text.contains("split_file_val = 0.0 "), "the shipped config's split_file_val changed:\n{cfg_text}");
    fs::write(&held, cfg_text.replace("split_file_val = 0.0 ", "split_file_val = 0.15 ")).unwrap();
    let w_val = d.path().join("w-val");
    let val_run = ok(&pipeline(&["run", "forecast", "--config", s(&held), "--workdir", s(&w_val), "--until", "window"]));
    let counts = |o: &str| ["train_windows", "val_windows", "test_windows"].map(|k| count_in(line(o, "window:"), k));
    assert_eq!(counts(&val_run), [376, 80, 142], "{val_run}");
    let val_ids = python(
        "import duckdb,sys\nprint(duckdb.sql(f\"select string_agg(distinct flight_id, ',' order by flight_id) from read_parquet('{sys.argv[1]}/window/val.parquet')\").fetchall()[0][0])",
        &[s(&w_val)],
    );
    assert_eq!(val_ids, "segment_1,segment_11", "{val_ids}");
    // The README's readers of the raw store: integer partition keys in DuckDB, pyarrow and
    // polars without a type hint, each reading `states/` as it is, every stored row.
    let hive = python(
        "import duckdb,sys,pyarrow.dataset as ds,polars as pl\ns=sys.argv[1]+'/states'\n\
         print(*duckdb.sql(f\"select typeof(hour), typeof(day), count(*) from read_parquet('{s}/**/*.parquet', hive_partitioning = true) group by all\").fetchall())\n\
         t=ds.dataset(s, format='parquet', partitioning='hive').to_table()\nprint(t.schema.field('hour').type, t.schema.field('day').type, t.num_rows)\n\
         p=pl.scan_parquet(s).collect()\nprint(p.schema['hour'], p.schema['month'], p.height)",
        &[s(&work.join("store"))],
    );
    assert_eq!(hive, "('BIGINT', 'BIGINT', 2875)\nint32 int32 2875\nInt64 Int64 2875", "{hive}");
    assert_eq!(count_in(line(&out, "window:"), "test_windows"), 142, "{out}");
    // Moving segment 0 to test changes the split: window re-runs, the earlier stages do not.
    let edited =
        fs::read_to_string(&split).unwrap().replacen("N202GA,1646163720,1646167560,65,train", "N202GA,1646163720,1646167560,65,test", 1);
    fs::write(&split, edited).unwrap();
    let again = ok(&pipeline(&["run", "forecast", "--config", s(&cfg), "--workdir", s(&work), "--until", "window"]));
    assert!(line(&again, "resample:").ends_with("(up to date, skipped)") && !line(&again, "window:").ends_with("skipped)"), "{again}");
    // A bad split file is named with its line.
    fs::write(&split, "segment,icao24,callsign,start_time,end_time,rows,split\n0,a19a08,N202GA,1646163720,1646167560,65,holdout\n")
        .unwrap();
    let bad = pipeline(&["run", "forecast", "--config", s(&cfg), "--workdir", s(&work), "--until", "window"]);
    assert_eq!(bad.status.code(), Some(1));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("segments.csv:2: split holdout is not train, val or test"), "{err}");
    // An input pattern that matches nothing is an error naming it, not an empty run.
    let pat = format!("{}/states_1999-*.csv.tar", s(&n202));
    let none = pipeline(&["ingest", "dump", &pat, "--store", s(&d.path().join("st"))]);
    assert_eq!(none.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&none.stderr).contains(&format!("{pat}: the pattern matches no file")),
        "{}",
        String::from_utf8_lossy(&none.stderr)
    );
}

#[test]
fn report_holds_the_models_table_and_flat_metrics() {
    let d = tmp();
    let work = d.path().join("work");
    let cfg = d.path().join("c.toml");
    // Two trainings of every learnt model (`models.replicas`): evaluation seeds 0 and 2 sample
    // the first, seed 1 the second.
    let two = TINY_MODELS.replacen("replicas = 1", "replicas = 2", 1);
    fs::write(&cfg, format!("[run]\nreports_dir = {:?}\n{two}", s(&d.path().join("reports")))).unwrap();
    let out = ok(&pipeline(&["run", "forecast", "--config", s(&cfg), "--input", s(&shared().join("savan")), "--workdir", s(&work)]));
    // The report's own place is printed; the copy under reports_dir was asked for by the config.
    assert!(out.lines().any(|l| l == format!("report file: {}", s(&work.join("report/report.html")))), "{out}");
    let copied_line = out.lines().find(|l| l.starts_with("report copied to ")).expect("copy printed");
    let copied = PathBuf::from(&copied_line["report copied to ".len()..]).join("report.md");
    assert!(copied.starts_with(d.path().join("reports")), "{copied:?}");
    let md = fs::read_to_string(&copied).unwrap();
    assert_eq!(md, fs::read_to_string(work.join("report/report.md")).unwrap());
    for needle in [
        "| constant_velocity |",
        "| kalman_cv |",
        "| tcfm |",
        "| ddpm |",
        "| flightbert |",
        "Accuracy and time vs sampling steps",
        "lon (deg) 15 min",
        "alt (ft) 30 min",
        "commit:",
        "store fingerprint",
    ] {
        assert!(md.contains(needle), "{needle} missing from report:\n{md}");
    }
    // The steps each U-Net was actually trained for (its checkpoint's), not only the config's cap.
    let step = |m: &str| {
        serde_json::from_str::<serde_json::Value>(&fs::read_to_string(work.join("train").join(m).join("state.json")).unwrap()).unwrap()
            ["step"]
            .as_u64()
            .unwrap()
    };
    let trained = format!("(trained: T-CFM {}, DDPM {} steps; FlightBERT-style: the weights of step", step("tcfm"), step("ddpm"));
    assert!(md.contains(&trained), "{trained} missing from report:\n{}", &md[..800.min(md.len())]);
    assert!(md.contains("was trained 2 times"), "the seeds' spread says it holds two trainings:\n{}", &md[..1200.min(md.len())]);
    for m in ["tcfm/ema.bpk", "ddpm/ema.bpk", "flightbert/model.bpk"] {
        let (first, second) = (fs::read(work.join("train").join(m)).unwrap(), fs::read(work.join("train/replicas/1").join(m)).unwrap());
        assert_ne!(first, second, "{m}: the second training has its own seed");
    }
    assert!(!work.join("train/replicas/2").exists());
    // The HTML report: the same tables plus the charts (error vs horizon, 3 maps, the reliability
    // diagram at 15 and 30 min, steps study).
    let html = fs::read_to_string(copied.with_file_name("report.html")).unwrap();
    assert!(
        html.starts_with("<!doctype html>") && html.contains("<table>") && html.contains("| tcfm |") == false,
        "tables rendered as HTML"
    );
    assert_eq!(html.matches("<svg").count(), 7, "error-vs-horizon, three maps, two reliability diagrams and the steps charts");
    assert!(html.contains("Reliability: central-band coverage against its nominal level") && html.contains("nominal central band (%)"));
    for needle in [
        "Geodesic error of the mean forecast vs horizon",
        "history, truth and forecasts",
        "ADE (mean of K) vs sampling steps",
        "<td>tcfm</td>",
    ] {
        assert!(html.contains(needle), "{needle} missing from report.html");
    }
    // `pipeline predict` on a real test history, as CSV and as JSON.
    let w = &read_windows(&work.join("window/test.parquet")).unwrap()[0];
    let csv: String = std::iter::once("lon,lat,alt_m".to_string())
        .chain(w.history.iter().map(|p| format!("{},{},{}", p[0], p[1], p[2])))
        .collect::<Vec<_>>()
        .join("\n");
    let hist_csv = d.path().join("h.csv");
    fs::write(&hist_csv, csv).unwrap();
    let hist_json = d.path().join("h.json");
    fs::write(&hist_json, serde_json::json!({"history": w.history}).to_string()).unwrap();
    for (model, file) in [("tcfm", &hist_csv), ("ddpm", &hist_json)] {
        let out = ok(&pipeline(&["predict", "--model", s(&work.join("train").join(model)), "--history", s(file), "--k", "4"]));
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v["model"], model);
        let samples = v["samples"].as_array().unwrap();
        assert_eq!(samples.len(), 4);
        assert_eq!(v["k"], 4);
        for smp in samples {
            let pts = smp.as_array().unwrap();
            assert_eq!(pts.len(), 60);
            let (lon, lat) = (pts[0]["lon"].as_f64().unwrap(), pts[0]["lat"].as_f64().unwrap());
            assert_eq!(
                (pts[0]["offset_s"].as_i64(), pts[59]["offset_s"].as_i64()),
                (Some(30), Some(1800)),
                "time offsets after the last history point"
            );
            let last = w.history[9];
            assert!(
                (lon - last[0]).abs() < 2.0 && (lat - last[1]).abs() < 2.0,
                "{model}: first step far from the history: {lon}, {lat} vs {last:?}"
            );
        }
        // The per-step summary is the samples' own mean, inside nested bands.
        let st = &v["steps"][29];
        let mean_lat = samples.iter().map(|smp| smp[29]["lat"].as_f64().unwrap()).sum::<f64>() / 4.0;
        assert!((st["lat"].as_f64().unwrap() - mean_lat).abs() < 1e-9, "{st}");
        let band = |b: &str, i: usize| st[b]["lat"][i].as_f64().unwrap();
        assert!(
            band("band_95", 0) <= band("band_80", 0)
                && band("band_80", 0) <= band("band_50", 0)
                && band("band_50", 1) <= band("band_80", 1)
                && band("band_80", 1) <= band("band_95", 1),
            "{st}"
        );
    }
    let tcfm = work.join("train/tcfm");
    let summary = ok(&pipeline(&["predict", "--model", s(&tcfm), "--history", s(&hist_csv), "--k", "3", "--format", "csv"]));
    assert_eq!(summary.lines().count(), 61, "a header and one row per future step");
    assert!(summary.starts_with("offset_s,lon,lat,alt_m,") && summary.lines().nth(1).unwrap().starts_with("30,"), "{summary}");
    let long = ok(&pipeline(&["predict", "--model", s(&tcfm), "--history", s(&hist_csv), "--k", "3", "--format", "samples-csv"]));
    assert_eq!(long.lines().count(), 1 + 3 * 60);
    // What a user gets wrong is named, never forecast silently or with a backtrace.
    let predict_err = |args: &[&str], needle: &str| {
        let out = pipeline(&[&["predict"][..], args].concat());
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(needle) && !err.contains("panicked"), "{args:?}: {err}");
    };
    predict_err(&["--model", s(&tcfm), "--history", s(&cfg)], "no column \"lon\"");
    predict_err(&["--model", s(&tcfm), "--history", s(&hist_csv), "--k", "0"], "--k must be at least 1");
    predict_err(&["--model", s(&work.join("train/flightbert")), "--history", s(&hist_csv)], "FlightBERT-style");
    predict_err(&["--model", s(&work.join("window")), "--history", s(&hist_csv)], "not a trained U-Net model folder");
    let feet: String = std::iter::once("lon,lat,alt_m".to_string())
        .chain(w.history.iter().map(|p| format!("{},{},{}", p[0], p[1], p[2] / 0.3048 + 30_000.0)))
        .collect::<Vec<_>>()
        .join("\n");
    let hist_ft = d.path().join("h-ft.csv");
    fs::write(&hist_ft, feet).unwrap();
    predict_err(&["--model", s(&tcfm), "--history", s(&hist_ft)], "feet?");
    // A history far from the training flights is forecast, with a warning on stderr and in the JSON.
    let east: String = std::iter::once("lon,lat,alt_m".to_string())
        .chain(w.history.iter().map(|p| format!("{},{},{}", p[0] + 100.0, p[1], p[2])))
        .collect::<Vec<_>>()
        .join("\n");
    let hist_east = d.path().join("h-east.csv");
    fs::write(&hist_east, east).unwrap();
    let out = pipeline(&["predict", "--model", s(&tcfm), "--history", s(&hist_east), "--k", "2"]);
    assert_eq!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stderr).contains("warning: lon of the history"), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["warnings"][0].as_str().unwrap().contains("outside the training flights"), "{v}");
    // A reader that stops early (`| head -1`) ends the output without a panic.
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_pipeline"))
        .args(["predict", "--model", s(&tcfm), "--history", s(&hist_csv), "--k", "50", "--format", "samples-csv"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"), "{}", String::from_utf8_lossy(&out.stderr));
    // Flat metrics rows, read by pyarrow: 5 models × 3 seeds × 2 aggregates × (3 features × 3 horizons × 2 + ADE + FDE).
    let got = python(
        "import pyarrow.parquet as pq,sys\nt=pq.read_table(sys.argv[1]).to_pylist()\nprint(len(t), sorted(t[0].keys()))\n\
         m={(r['model'],r['seed'],r['aggregate'],r['metric'],r['feature'],r['horizon_min']):r['value'] for r in t}\n\
         cv=[m[('constant_velocity',0,'mean_of_k','mae','lat',h)] for h in (0.0,15.0,30.0)]\nprint(cv[0] < cv[1] < cv[2], m[('kalman_cv',2,'best_of_k','fde_km','pos',30.0)] > 0)\n\
         print(all(abs(m[(d,1,'ensemble','crps',f,15.0)] - m[(d,1,'mean_of_k','mae',f,15.0)]) < 1e-9 for d in ('kalman_cv','flightbert') for f in ('lon','alt_ft')),\n\
               all(m[(g,0,'ensemble','crps','lat',30.0)] > 0 for g in ('tcfm','ddpm')),\n\
               all(0 <= m[(g,s,'ensemble',x,f,30.0)] <= 1 for g in ('tcfm','ddpm') for s in (0,1,2) for x in ('coverage_80',) for f in ('lon','lat','alt_ft')),\n\
               all(m[(g,s,'ensemble',f'coverage_{a}',f,h)] <= m[(g,s,'ensemble',f'coverage_{b}',f,h)] for g in ('tcfm','ddpm') for s in (0,1,2) for f in ('lon','lat','alt_ft') for h in (15.0,30.0) for a,b in zip((10,20,30,40,50,60,70,80,90),(20,30,40,50,60,70,80,90,95))),\n\
               all(0 <= m[(g,s,'ensemble','implausible_share','pos',30.0)] <= 1 for g in ('tcfm','ddpm','tcfm_steps_study') for s in (0,1,2)),\n\
               all(max(e) <= m[(g,s,'ensemble','implausible_share','pos',30.0)] <= sum(e) + 1e-12 for g in ('tcfm','ddpm') for s in (0,1,2) for e in [[m[(g,s,'ensemble','implausible_share',f,30.0)] for f in ('ground_speed','vertical_rate','turn_rate')]]),\n\
               not any(r['metric'] in ('coverage_80','implausible_share') for r in t if r['model'] in ('constant_velocity','kalman_cv','flightbert')))",
        &[s(&work.join("evaluate/metrics.parquet"))],
    );
    let mut lines = got.lines();
    // + the sampling-steps studies: 2 models × 2 step counts × 3 seeds × 2 aggregates × 20;
    // + the distribution rows: 5 models × 3 seeds × 9 CRPS, the 2 samplers × 3 seeds × (9 × 10
    // coverages, one per central band, + 4 implausible shares: beyond any limit and beyond
    // each), the studies × 103 (CRPS, coverages, implausible shares).
    assert_eq!(
        lines.next().unwrap(),
        "3015 ['aggregate', 'feature', 'horizon_min', 'k', 'metric', 'model', 'sampling_steps', 'seed', 'unit', 'value']"
    );
    assert_eq!(lines.next().unwrap(), "True True", "constant-velocity error must grow with the horizon");
    // A point forecast's CRPS is its MAE; coverage and implausible shares are shares, only for
    // samplers; a wider central band covers at least as much.
    assert_eq!(lines.next().unwrap(), "True True True True True True True");
    // FlightBERT-style is deterministic, so its seeds differ only by training: seed 1 (the second
    // training) differs from seed 0, and seed 2 is the first training's again.
    let fb = python(
        "import pyarrow.parquet as pq,sys\nt=pq.read_table(sys.argv[1]).to_pandas()\n\
         f=t[(t.model=='flightbert')&(t.metric=='mae')].sort_values(['aggregate','feature','horizon_min'])\n\
         v={s:list(f[f.seed==s].value) for s in (0,1,2)}\nprint(len(v[0]), v[0]==v[2], v[0]!=v[1])",
        &[s(&work.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(fb.trim(), "18 True True", "{fb}");
    // The per-window scores, every seed, are the metric rows' own: their means are the rows'
    // CRPS and coverage, and the report's goal cells carry intervals over the test flights.
    let per_window = python(
        "import pyarrow.parquet as pq,sys\nw=pq.read_table(sys.argv[1]).to_pandas()\nt=pq.read_table(sys.argv[2]).to_pandas()\n\
         def row(g,x,f,h): return t[(t.model==g)&(t['aggregate']=='ensemble')&(t.metric==x)&(t.feature==f)&(t.horizon_min==h)].value.mean()\n\
         ok=[abs(w[(w.model==g)&(w.horizon_min==h)][c].astype(float).mean()-row(g,x,f,h)) for g in ('tcfm','ddpm','kalman_cv') for h in sorted(w.horizon_min.unique())[1:]\n\
             for (c,x,f) in (('crps_lat','crps','lat'),('crps_alt_ft','crps','alt_ft'))+((('in_band_80_alt_ft','coverage_80','alt_ft'),('in_band_80_lon','coverage_80','lon')) if g!='kalman_cv' else ())]\n\
         print(len(ok), all(x<1e-9 for x in ok), [int(v) for v in sorted(w[w.model=='tcfm'].seed.unique())], [int(v) for v in sorted(w[w.model=='kalman_cv'].seed.unique())], [int(v) for v in sorted(w[w.model=='flightbert'].seed.unique())])",
        &[s(&work.join("evaluate/window_errors.parquet")), s(&work.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(per_window.trim(), "20 True [0, 1, 2] [0] [0, 1, 2]", "{per_window}");
    assert!(md.contains("In brackets: the 90 % interval of the same number when the") && md.contains("(1000 draws"), "{md}");
    assert!(
        md.contains("The distribution, not only its mean")
            && md.contains("## Calibration: the truth inside the samples' central bands")
            && md.contains("| tcfm | 95 % |")
            && md.contains("implausible steps")
            && md.contains("beyond speed / vertical / turn"),
        "distribution table missing:\n{md}"
    );
    // Judging on validation windows re-runs evaluate only (evaluation settings retrain
    // nothing), says so in the report, and an unknown split name is an error.
    fs::write(&cfg, format!("[run]\nreports_dir = {:?}\n[evaluate]\nsplit = \"val\"\nseeds = 2\n{two}", s(&d.path().join("reports"))))
        .unwrap();
    let out = ok(&pipeline(&["run", "forecast", "--config", s(&cfg), "--input", s(&shared().join("savan")), "--workdir", s(&work)]));
    assert!(line(&out, "train:").contains("up to date, skipped") && !line(&out, "evaluate:").contains("skipped"), "{out}");
    let md = fs::read_to_string(work.join("report/report.md")).unwrap();
    let val_windows = read_windows(&work.join("window/val.parquet")).unwrap().len();
    assert!(
        md.contains(&format!(
            "Validation (evaluate.split = \"val\": for judging model choices, not a result) split: {val_windows} windows"
        )),
        "{}",
        &md[..400.min(md.len())]
    );
    // FlightBERT-style's decoding is read at evaluation: FlightBERT++'s thresholds instead of
    // the expected changes retrain nothing (no validation chose its weights here), and only its
    // rows move, on longitude and latitude; the altitude is thresholded either way.
    let fb_rows = "import pyarrow.parquet as pq,sys\nt=pq.read_table(sys.argv[1]).to_pandas()\n\
         t=t[t['aggregate']=='mean_of_k'].sort_values(['model','seed','metric','feature','horizon_min'])\n\
         for g in ('flightbert','tcfm'):\n    print(g, ' '.join(f'{f}:{v!r}' for f,v in zip(t[t.model==g].feature, t[t.model==g].value)))";
    let expected = python(fb_rows, &[s(&work.join("evaluate/metrics.parquet"))]);
    fs::write(
        &cfg,
        format!(
            "[run]\nreports_dir = {:?}\n[evaluate]\nsplit = \"val\"\nseeds = 2\n{two}decode = \"thresholds\"\n",
            s(&d.path().join("reports"))
        ),
    )
    .unwrap();
    let out = ok(&pipeline(&["run", "forecast", "--config", s(&cfg), "--input", s(&shared().join("savan")), "--workdir", s(&work)]));
    assert!(line(&out, "train:").contains("up to date, skipped") && !line(&out, "evaluate:").contains("skipped"), "{out}");
    let thresholds = python(fb_rows, &[s(&work.join("evaluate/metrics.parquet"))]);
    let rows = |text: &str, g: &str| -> Vec<String> {
        text.lines().find(|l| l.starts_with(&format!("{g} "))).unwrap().split(' ').skip(1).map(str::to_string).collect()
    };
    assert_eq!(rows(&expected, "tcfm"), rows(&thresholds, "tcfm"), "T-CFM's rows must not move");
    let (a, b) = (rows(&expected, "flightbert"), rows(&thresholds, "flightbert"));
    let moved = |f: &str| a.iter().zip(&b).filter(|(x, y)| x.starts_with(f) && x != y).count();
    assert!(moved("lon:") > 0 && moved("lat:") > 0 && moved("alt_ft:") == 0, "{a:?}\n{b:?}");
    fs::write(&cfg, "[evaluate]\nsplit = \"holdout\"\n").unwrap();
    let bad = pipeline(&["run", "forecast", "--config", s(&cfg), "--workdir", s(&work)]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("holdout"), "{}", String::from_utf8_lossy(&bad.stderr));

    evaluate_scores_trained_models_on_another_store(d.path(), &work);
}

/// `pipeline evaluate`: models trained on savan (`work`) scored on every window of a store they
/// never saw (the committed ga sample), with their own normalisation and nothing retrained.
fn evaluate_scores_trained_models_on_another_store(d: &Path, work: &Path) {
    let cfg = d.join("e.toml");
    fs::write(&cfg, format!("[run]\nreports_dir = {:?}\n{TINY_MODELS}", s(&d.join("reports")))).unwrap();
    // Nine hours of the committed ga sample (three aircraft-days), so every window scores in seconds.
    let ga = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/opensky/ga");
    let hours: Vec<String> = ["2017-12-01-1[2-6]", "2018-05-30-1[67]", "2020-06-25-0[89]"]
        .iter()
        .map(|h| ga.join(format!("states_{h}.csv.tar")).to_string_lossy().into_owned())
        .collect();
    let ework = d.join("eval-ga");
    let weights = fs::read(work.join("train/tcfm/ema.bpk")).unwrap();
    let mut args = vec!["evaluate", "--model", s(work), "--workdir", s(&ework), "--config", s(&cfg), "--input"];
    args.extend(hours.iter().map(String::as_str));
    let out = ok(&pipeline(&args));
    assert!(line(&out, "ingest:").contains("9 files"), "{out}");
    assert!(line(&out, "train:").contains("files_copied") && !out.contains("final loss"), "nothing is trained:\n{out}");
    assert_eq!(fs::read(ework.join("train/tcfm/ema.bpk")).unwrap(), weights);
    // Every training of the models comes along, whatever this config's own `models.replicas`.
    assert_eq!(
        fs::read(ework.join("train/replicas/1/tcfm/ema.bpk")).unwrap(),
        fs::read(work.join("train/replicas/1/tcfm/ema.bpk")).unwrap()
    );
    let all: usize =
        ["train", "val", "test"].iter().map(|sp| read_windows(&ework.join(format!("window/{sp}.parquet"))).unwrap().len()).sum();
    assert!(all > 12, "ga gives windows in every split: {all}");
    let md = fs::read_to_string(ework.join("report/report.md")).unwrap();
    assert!(
        md.contains(&format!("Every split: {all} windows")) && md.contains(&format!("those of `{}`", work.display())),
        "{}",
        &md[..900.min(md.len())]
    );
    let models = python(
        "import pyarrow.parquet as pq,sys\nprint(sorted({r['model'] for r in pq.read_table(sys.argv[1]).to_pylist()}))",
        &[s(&ework.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(models, "['constant_velocity', 'ddpm', 'ddpm_steps_study', 'flightbert', 'kalman_cv', 'tcfm', 'tcfm_steps_study']");
    // Every scored window knows how far apart the raw reports around its last history point
    // were (the resample stage's `source_gap_s` there); ga reports every few seconds, so no
    // window is scored apart.
    let gaps = python(
        "import pyarrow.parquet as pq,sys\n\
         w=pq.read_table(sys.argv[1]).to_pandas(); p=pq.read_table(sys.argv[2]).to_pandas(); r=pq.read_table(sys.argv[3]).to_pandas()\n\
         g=w.merge(p, how='left', left_on=['flight_id','forecast_time'], right_on=['flight_id','time']).source_gap_s\n\
         print(len(w), int(w.last_point_source_gap_s.notna().sum()), bool((w.last_point_source_gap_s == g).all()), \
         int((w.last_point_source_gap_s > 30).sum()), int(r.metric.str.contains('last_reported').sum()))",
        &[
            s(&ework.join("evaluate/window_errors.parquet")),
            s(&ework.join("resample/points.parquet")),
            s(&ework.join("evaluate/metrics.parquet")),
        ],
    );
    let v: Vec<&str> = gaps.split_whitespace().collect();
    assert!(v[0] != "0" && v[0] == v[1] && v[2] == "True", "every window's gap is the resampled point's: {gaps}");
    assert!(v[3].parse::<f64>().unwrap() < 0.1 * v[0].parse::<f64>().unwrap() && v[4] == "0", "{gaps}");
    // The scored forecast is the trained model's own: `pipeline predict` with the same model,
    // seed and steps on the first scored window gives the same samples (a normalisation fitted
    // on ga, not savan, would move every point).
    let examples: serde_json::Value = serde_json::from_str(&fs::read_to_string(ework.join("evaluate/examples.json")).unwrap()).unwrap();
    let hist = d.join("ga-h.json");
    fs::write(&hist, serde_json::json!({"history": examples[0]["history"]}).to_string()).unwrap();
    let pred: serde_json::Value = serde_json::from_str(&ok(&pipeline(&[
        "predict",
        "--model",
        s(&work.join("train/tcfm")),
        "--history",
        s(&hist),
        "--k",
        "10",
        "--seed",
        "0",
        "--steps",
        "2",
    ])))
    .unwrap();
    let named = |v: &serde_json::Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|s| s.as_array().unwrap().iter().flat_map(|p| ["lon", "lat", "alt_m"].map(|f| p[f].as_f64().unwrap())))
            .collect()
    };
    let flat = |v: &serde_json::Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|s| s.as_array().unwrap().iter().flat_map(|p| p.as_array().unwrap().iter().map(|x| x.as_f64().unwrap())))
            .collect()
    };
    let (a, b) = (named(&pred["samples"]), flat(&examples[0]["forecasts"]["tcfm"]));
    assert_eq!(a.len(), b.len());
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-6 * x.abs().max(1.0)), "evaluate's T-CFM samples differ from predict's");
    // Another config than the models': refused before any stage, naming the key; and the
    // models' own workdir is refused with its windows untouched.
    let bad = pipeline(&["evaluate", "--model", s(work), "--input", s(&ga), "--workdir", s(&d.join("eval-bad"))]);
    assert!(
        !bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("models.unet") && !d.join("eval-bad").exists(),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let before = fs::read(work.join("window/train.parquet")).unwrap();
    let bad = pipeline(&["evaluate", "--model", s(work), "--input", s(&ga), "--workdir", s(work), "--config", s(&cfg)]);
    assert!(
        !bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("own workdir"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    assert_eq!(fs::read(work.join("window/train.parquet")).unwrap(), before);
    // A plain run into the evaluation's workdir trains its own models there, and its report no
    // longer speaks of adopted ones.
    let out = ok(&pipeline(&["run", "forecast", "--config", s(&cfg), "--input", s(&ga), "--workdir", s(&ework)]));
    assert!(out.contains("final loss"), "{out}");
    let md = fs::read_to_string(ework.join("report/report.md")).unwrap();
    assert!(!md.contains("Models not trained here") && md.contains("Test split:"), "{}", &md[..600.min(md.len())]);
    assert!(!ework.join("train/envelope.json").exists() && !ework.join("evaluate/adopted.json").exists());
    assert!(!ework.join("train/replicas").join("1").exists(), "the adopted second training is not scored beside one trained here");
}

#[test]
fn ingest_is_idempotent_and_rows_stay_unique_across_overlapping_sources() {
    let d = tmp();
    let store = d.path().join("store");
    let ga = shared().join("ga");
    let files: Vec<PathBuf> =
        fs::read_dir(&ga).unwrap().map(|e| e.unwrap().path()).filter(|p| p.to_string_lossy().contains("2017-12-01")).collect();
    assert!(files.len() >= 3);
    let mut args = vec!["ingest", "dump"];
    args.extend(files.iter().map(|p| s(p)));
    args.extend(["--store", s(&store)]);
    let first = ok(&pipeline(&args));
    let (rows, keys) = store_counts(&store);
    assert_eq!(rows, keys);
    assert!(first.contains(&format!("{rows} stored")), "{first}");
    let second = ok(&pipeline(&args));
    assert!(second.contains(&format!("0 new, {} already stored", files.len())), "{second}");
    assert_eq!(store_counts(&store), (rows, keys));

    // The same rows in another format (plain CSV, extra column, other row order): new content, no new rows.
    let csv = d.path().join("overlap.csv");
    python(
        "import sys,tarfile,gzip,io\nt=tarfile.open(sys.argv[1]); m=t.getmembers()[0]\nlines=gzip.open(t.extractfile(m)).read().decode().splitlines()\nout=[lines[0]+',serials']+[l+',' for l in reversed(lines[1:])]\nopen(sys.argv[2],'w').write('\\n'.join(out)+'\\n')",
        &[s(&files[0]), s(&csv)],
    );
    let third = ok(&pipeline(&["ingest", "dump", s(&csv), "--store", s(&store)]));
    assert!(third.contains("1 new") && third.contains(" 0 stored"), "{third}");
    assert_eq!(store_counts(&store), (rows, keys));

    // One file under two names in one run: stored once, and the summary says so.
    let twin = d.path().join("twin.csv");
    fs::copy(&csv, &twin).unwrap();
    let store2 = d.path().join("store2");
    let both = ok(&pipeline(&["ingest", "dump", s(&csv), s(&twin), "--store", s(&store2)]));
    let (rows2, _) = store_counts(&store2);
    assert!(
        both.contains("2 files (1 new, 1 already stored") && both.contains(&format!(" {rows2} rows read, {rows2} stored")),
        "rows counted once: {both}"
    );
}

#[test]
fn bad_files_are_named_and_skipped_and_malformed_rows_kept_aside() {
    let d = tmp();
    let (input, store) = (d.path().join("in"), d.path().join("store"));
    fs::create_dir_all(&input).unwrap();
    let savan = shared().join("savan");
    let mut real: Vec<PathBuf> = fs::read_dir(&savan).unwrap().map(|e| e.unwrap().path()).collect();
    real.sort();
    fs::copy(&real[0], input.join("states_2022-03-16-09.csv.tar")).unwrap();
    let bytes = fs::read(&real[1]).unwrap();
    fs::write(input.join("states_truncated.csv.tar"), &bytes[..bytes.len() / 3]).unwrap();
    fs::write(input.join("states_badgzip.csv.gz"), b"\x1f\x8b\x08\x00this is not deflate data at all").unwrap();
    // A tar whose member escapes its folder, and a CSV with broken rows among real ones.
    python(
        "import sys,tarfile,io\nsrc=tarfile.open(sys.argv[1]); m=src.getmembers()[0]; data=src.extractfile(m).read()\nt=tarfile.open(sys.argv[2],'w'); i=tarfile.TarInfo('../evil.csv.gz'); i.size=len(data); t.addfile(i, io.BytesIO(data)); t.close()",
        &[s(&real[2]), s(&input.join("states_evil.csv.tar"))],
    );
    let header = "time,icao24,lat,lon,velocity,heading,vertrate,callsign,onground,alert,spi,squawk,baroaltitude,geoaltitude,lastposupdate,lastcontact";
    let good = "1647421385,39b415,43.21407,6.774968,84.369,100.555,7.8029,SAVAN17 ,False,,,4720,3535.68,3733.8,1647421383.84,1647421385.0";
    fs::write(
        input.join("broken_rows.csv"),
        format!("{header}\n{good}\n1647421386,39b415,forty-three,6.77652,84.369,100.211,7.8029,SAVAN17 ,False,,,4720,3535.68,,1647421385.372,1647421386.0\n1647421387,39b415,43.2\n"),
    )
    .unwrap();
    // A named pipe named like a dump: never opened (it would block), but counted as skipped.
    assert!(std::process::Command::new("mkfifo").arg(input.join("states_pipe.csv.tar")).status().unwrap().success());
    let out = pipeline(&["ingest", "dump", s(&input), "--store", s(&store)]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(2), "partial success exits 2\n{stdout}\n{stderr}");
    for name in ["states_truncated.csv.tar", "states_badgzip.csv.gz", "states_evil.csv.tar", "states_pipe.csv.tar"] {
        assert_eq!(stderr.lines().filter(|l| l.contains(name)).count(), 1, "{name} reported once:\n{stderr}");
        assert!(stderr.lines().any(|l| l.contains("skipped") && l.contains(name)), "{name} not reported:\n{stderr}");
    }
    assert!(stderr.contains("unsafe path"), "{stderr}");
    assert!(stdout.contains("4 failed") && stdout.contains("2 rejected"), "{stdout}");
    assert!(stderr.contains("named pipe"), "{stderr}");
    assert!(!stderr.contains('\u{1b}'), "no colour codes when stderr is not a terminal:\n{stderr:?}");
    // `ingest list` (what the cluster driver splits into tasks) names the files that dump read,
    // and the pipe it skipped, with the same exit status.
    let listed = pipeline(&["ingest", "list", s(&input)]);
    let seen: usize = stdout.split_whitespace().nth(1).and_then(|n| n.parse().ok()).expect("files seen");
    let names = String::from_utf8_lossy(&listed.stdout).lines().map(str::to_owned).collect::<Vec<_>>();
    assert_eq!((listed.status.code(), names.len()), (Some(2), seen - 1), "{names:?}");
    assert!(names.iter().all(|n| !n.contains("states_pipe")) && names.iter().any(|n| n.ends_with("states_evil.csv.tar")), "{names:?}");
    assert!(String::from_utf8_lossy(&listed.stderr).contains("states_pipe.csv.tar"));
    // The good tar and the good CSV row are stored (the CSV row repeats the tar's first row: stored once).
    let expected = rows_in_files(&{
        let one = d.path().join("one");
        fs::create_dir_all(&one).unwrap();
        fs::copy(&real[0], one.join("a.csv.tar")).unwrap();
        one
    });
    assert_eq!(store_counts(&store), (expected, expected));
    let rejects: Vec<PathBuf> = fs::read_dir(store.join("_rejects")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(rejects.len(), 1);
    let text = fs::read_to_string(&rejects[0]).unwrap();
    assert!(text.contains("broken_rows.csv") && text.contains("field lat: invalid number") && text.contains("forty-three"), "{text}");
    assert!(text.contains(",3,") && text.contains(",4,") && text.contains("expected 16 fields, found 3"), "line numbers kept: {text}");
    // `run forecast` over the same folder also says so with exit status 2 (the rest is stored).
    let run = pipeline(&["run", "forecast", "--input", s(&input), "--workdir", s(&d.path().join("w")), "--until", "ingest"]);
    assert_eq!(run.status.code(), Some(2), "run forecast with skipped inputs: {}", String::from_utf8_lossy(&run.stderr));
    assert!(String::from_utf8_lossy(&run.stderr).contains("states_badgzip.csv.gz"));
}

#[test]
fn killed_ingest_leaves_every_row_once_after_a_rerun() {
    let savan = shared().join("savan");
    let expected = rows_in_files(&savan);
    for delay_ms in [10u64, 40, 90, 160, 250] {
        let d = tmp();
        let store = d.path().join("store");
        let mut child = Command::new(exe())
            .args(["--no-progress", "ingest", "dump", s(&savan), "--store", s(&store)])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(delay_ms));
        let _ = child.kill(); // SIGKILL: no cleanup runs
        let _ = child.wait();
        ok(&pipeline(&["ingest", "dump", s(&savan), "--store", s(&store)]));
        assert_eq!(store_counts(&store), (expected, expected), "after a kill at {delay_ms} ms");
        let leftovers: Vec<String> = walk(&store).into_iter().filter(|n| n.contains(".tmp-")).collect();
        assert!(leftovers.is_empty(), "temp files left: {leftovers:?}");
    }
}

/// The scheduled-ingestion case: one more hour recomputes clean and segment for that hour only,
/// a late hour in the middle recomputes from the start, and either way every artefact from
/// segment to the windows equals a run from scratch on the same store (all columns, as pyarrow
/// reads them). No flight already assigned changes split.
#[test]
fn one_more_hour_recomputes_that_hour_and_equals_a_run_from_scratch() {
    let mut files: Vec<PathBuf> = fs::read_dir(shared().join("savan")).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    let (last, middle) = (files.pop().unwrap(), files.remove(files.len() / 2));
    let d = tmp();
    let (store, work, fresh) = (d.path().join("store"), d.path().join("work"), d.path().join("fresh"));
    let ingest = |fs_: &[&Path]| {
        let mut args = vec!["ingest", "dump"];
        args.extend(fs_.iter().map(|f| s(f)));
        args.extend(["--store", s(&store)]);
        ok(&pipeline(&args));
    };
    let run = |w: &Path| ok(&pipeline(&["run", "forecast", "--store", s(&store), "--workdir", s(w), "--until", "window"]));
    ingest(&files.iter().map(PathBuf::as_path).collect::<Vec<_>>());
    let first = run(&work);
    // A partition-wise stage's line ends "{R of N hours reused} in … s".
    let reused = |l: &str| -> (u64, u64) {
        let t = l.split('{').nth(1).unwrap_or_default();
        let n: Vec<u64> = t.split_whitespace().filter_map(|w| w.parse().ok()).collect();
        (n[0], n[1])
    };
    let (n, hours) = reused(line(&first, "clean:"));
    assert!(hours >= 10 && n == 0, "{first}");
    let split_of = |w: &Path| {
        python(
            "import sys,json,pyarrow.parquet as pq\nm={}\nfor sp in ['train','val','test']:\n  for f in pq.read_table(f'{sys.argv[1]}/window/{sp}.parquet',columns=['flight_id']).column(0).to_pylist(): m[f]=sp\nprint(json.dumps(m,sort_keys=True))",
            &[s(w)],
        )
    };
    let before: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&split_of(&work)).unwrap();

    ingest(&[&last]);
    let second = run(&work);
    for st in ["clean:", "segment:"] {
        assert_eq!(reused(line(&second, st)), (hours, hours + 1), "{second}");
    }
    let same = |w: &Path, f: &Path| {
        python(
            "import sys,glob,os,pyarrow.parquet as pq\na,b=sys.argv[1],sys.argv[2]\nfs=sorted(os.path.relpath(f,a) for f in glob.glob(a+'/segment/points/*/*.parquet'))\nassert fs==sorted(os.path.relpath(f,b) for f in glob.glob(b+'/segment/points/*/*.parquet')), 'segment parts differ'\nfs+=['resample/points.parquet','resample/flights.parquet','window/train.parquet','window/val.parquet','window/test.parquet']\nbad=[f for f in fs if not pq.read_table(os.path.join(a,f)).equals(pq.read_table(os.path.join(b,f)))]\nprint(len(fs), bad)",
            &[s(w), s(f)],
        )
    };
    let scratch = run(&fresh);
    assert_eq!(reused(line(&scratch, "clean:")), (0, hours + 1), "{scratch}");
    let cmp = same(&work, &fresh);
    assert!(cmp.ends_with(" []"), "incremental and from-scratch artefacts differ: {cmp}");
    let after: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&split_of(&work)).unwrap();
    let moved: Vec<&String> = before.keys().filter(|f| after.get(*f).is_some_and(|sp| sp != &before[*f])).collect();
    assert!(moved.is_empty(), "flights changed split: {moved:?}");

    // A late hour in the middle: the state carried into the hours after it changes, so clean
    // recomputes from the start; the result still equals a run from scratch.
    ingest(&[&middle]);
    let third = run(&work);
    assert_eq!(reused(line(&third, "clean:")), (0, hours + 2), "{third}");
    fs::remove_dir_all(&fresh).unwrap();
    run(&fresh);
    let cmp = same(&work, &fresh);
    assert!(cmp.ends_with(" []"), "after a late middle hour: {cmp}");
    // `--force` recomputes every hour.
    let forced = ok(&pipeline(&["run", "forecast", "--store", s(&store), "--workdir", s(&work), "--until", "segment", "--force"]));
    for st in ["clean:", "segment:"] {
        assert_eq!(reused(line(&forced, st)), (0, hours + 2), "{forced}");
    }
}

fn walk(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p.to_string_lossy().into_owned());
        }
    }
    out
}

#[test]
fn every_shared_set_runs_through_window_without_panic() {
    for set in ["savan", "ga", "paris", "noisy", "n202ga", "api"] {
        let d = tmp();
        let out = Command::new(exe())
            .args(["--no-progress", "run", "forecast", "--until", "window", "--input"])
            .arg(shared().join(set))
            .arg("--workdir")
            .arg(d.path())
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("panicked"), "{set}: {stderr}");
        let ingest = line(&stdout, "ingest:");
        if set == "n202ga" {
            // Its segments.csv (the authors' split, not state vectors) is named, skipped, and says so in the exit status.
            assert_eq!(out.status.code(), Some(2), "{set}: {stderr}");
            assert!(ingest.contains(" 1 failed") && stderr.contains("segments.csv"), "{set}: {ingest}\n{stderr}");
        } else {
            assert!(out.status.success(), "{set}: {stdout}\n{stderr}");
            assert!(ingest.contains(" 0 failed"), "{set}: {ingest}");
        }
        let clean = line(&stdout, "clean:");
        // Every row that went in is either out or counted under a rule.
        let rows_in = clean.split(' ').nth(1).unwrap().parse::<u64>().unwrap();
        let rows_out = clean.split(" out").next().unwrap().rsplit(' ').next().unwrap().parse::<u64>().unwrap();
        // The per-rule counts in (…) add up to the rows removed; changed values stay apart in […].
        let removed = clean.split(" (").nth(1).map_or("", |r| r.split(')').next().unwrap_or(""));
        let dropped: u64 =
            removed.split(", ").filter(|p| !p.is_empty()).map(|p| p.rsplit(' ').next().unwrap().parse::<u64>().unwrap()).sum();
        assert_eq!(rows_in, rows_out + dropped, "{set}: {clean}");
        assert!(!removed.contains("altitude") || !removed.contains("replaced"), "{set}: {clean}");
        assert!(d.path().join("window/metadata.json").is_file(), "{set}");
    }
}

// ---------------------------------------------------------------------------------------------
// REST API: a real HTTP server on loopback replays the recorded snapshots and injects faults.

struct Replay {
    snapshots: Vec<Vec<u8>>,
    next: usize,
    request: usize,
    token_gen: u32,
    tokens_issued: u32,
    faults: Vec<&'static str>,
    seen_secret_in_query: bool,
}

fn snapshots() -> Vec<Vec<u8>> {
    let mut files: Vec<PathBuf> = fs::read_dir(shared().join("api")).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    files.iter().map(|f| fs::read(f).unwrap()).collect()
}

/// Serves `/token` and `/api/states/all`. `faults[i]` decides the i-th states request:
/// "ok", "500", "429", "slow", "truncated", "401" (the token is revoked first).
fn serve(faults: Vec<&'static str>, auth: bool) -> (String, Arc<Mutex<Replay>>) {
    let server = Arc::new(tiny_http::Server::http("127.0.0.1:0").unwrap());
    let url = format!("http://{}", server.server_addr().to_ip().unwrap());
    let state = Arc::new(Mutex::new(Replay {
        snapshots: snapshots(),
        next: 0,
        request: 0,
        token_gen: 0,
        tokens_issued: 0,
        faults,
        seen_secret_in_query: false,
    }));
    let st = state.clone();
    std::thread::spawn(move || {
        for mut req in server.incoming_requests() {
            let st = st.clone();
            std::thread::spawn(move || {
                let url = req.url().to_string();
                if url.contains("secret") {
                    st.lock().unwrap().seen_secret_in_query = true;
                }
                if url.starts_with("/token") {
                    let mut body = String::new();
                    req.as_reader().read_to_string(&mut body).unwrap();
                    let mut g = st.lock().unwrap();
                    if !(body.contains("client_id=tester")
                        && body.contains("client_secret=s3cr3t-value")
                        && body.contains("grant_type=client_credentials"))
                    {
                        drop(g);
                        let _ = req.respond(tiny_http::Response::from_string("{}").with_status_code(401));
                        return;
                    }
                    g.token_gen += 1;
                    g.tokens_issued += 1;
                    let tok = format!("{{\"access_token\":\"tok{}\",\"expires_in\":1800,\"token_type\":\"Bearer\"}}", g.token_gen);
                    drop(g);
                    let _ = req.respond(tiny_http::Response::from_string(tok));
                    return;
                }
                let authz = req.headers().iter().find(|h| h.field.equiv("Authorization")).map(|h| h.value.to_string());
                let mut g = st.lock().unwrap();
                let fault = g.faults.get(g.request).copied().unwrap_or("ok");
                g.request += 1;
                if auth && authz.as_deref() != Some(&format!("Bearer tok{}", g.token_gen)) {
                    drop(g);
                    let _ = req.respond(tiny_http::Response::from_string("Unauthorized").with_status_code(401));
                    return;
                }
                let remaining = tiny_http::Header::from_bytes("X-Rate-Limit-Remaining", (4000 - g.request).to_string()).unwrap();
                let idx = g.next.min(g.snapshots.len() - 1);
                let body = g.snapshots[idx].clone();
                match fault {
                    "500" => {
                        drop(g);
                        let _ = req.respond(tiny_http::Response::from_string("oops").with_status_code(500));
                    }
                    "429" => {
                        drop(g);
                        let h = tiny_http::Header::from_bytes("X-Rate-Limit-Retry-After-Seconds", "1").unwrap();
                        let _ = req.respond(tiny_http::Response::from_string("slow down").with_status_code(429).with_header(h));
                    }
                    "401" => {
                        g.token_gen += 1; // the client's token expires now
                        drop(g);
                        let _ = req.respond(tiny_http::Response::from_string("Unauthorized").with_status_code(401));
                    }
                    "slow" => {
                        drop(g);
                        std::thread::sleep(Duration::from_millis(1500));
                        let _ = req.respond(tiny_http::Response::from_data(body));
                    }
                    "truncated" => {
                        drop(g);
                        let _ = req.respond(tiny_http::Response::from_data(body[..body.len() / 2].to_vec()).with_header(remaining));
                    }
                    _ => {
                        g.next += 1;
                        drop(g);
                        let _ = req.respond(tiny_http::Response::from_data(body).with_header(remaining));
                    }
                }
            });
        }
    });
    (url, state)
}

fn api_rows_expected() -> u64 {
    let mut keys = HashSet::new();
    for snap in snapshots() {
        let v: serde_json::Value = serde_json::from_slice(&snap).unwrap();
        let t = v["time"].as_i64().unwrap();
        for st in v["states"].as_array().unwrap() {
            keys.insert((st[0].as_str().unwrap().to_string(), t));
        }
    }
    keys.len() as u64
}

#[test]
fn api_poll_that_gives_up_stores_what_it_fetched_and_says_what_it_spent() {
    let (url, state) = serve(vec!["ok", "ok", "500", "500", "500", "500", "500"], true);
    let d = tmp();
    let store = d.path().join("store");
    let out = Command::new(exe())
        .args([
            "--no-progress",
            "ingest",
            "api",
            "--store",
            s(&store),
            "--bbox",
            "48.0,1.5,49.5,3.5",
            "--every",
            "0",
            "--count",
            "10",
            "--max-retries",
            "2",
        ])
        .args(["--api-url", &format!("{url}/api"), "--token-url", &format!("{url}/token"), "--backoff-ms", "10", "--flush-every", "50"])
        .env("OPENSKY_CLIENT_ID", "tester")
        .env("OPENSKY_CLIENT_SECRET", "s3cr3t-value")
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.status.code(), Some(1), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("2 snapshots") && stdout.contains("2 retries") && stdout.contains("credits spent"),
        "the summary is printed: {stdout}"
    );
    assert!(stderr.contains("after 3 failed attempts (2 retries)"), "--max-retries 2 means two retries: {stderr}");
    assert_eq!(state.lock().unwrap().request, 2 + 3, "two good requests, then one attempt and two retries");
    assert_eq!(fs::read_dir(store.join("_manifest")).unwrap().count(), 2, "the fetched snapshots are stored");
}

#[test]
fn api_poll_survives_faults_and_stores_every_snapshot_once() {
    let faults = vec!["ok", "500", "ok", "429", "ok", "slow", "ok", "truncated", "ok", "401", "ok", "500", "500", "ok"];
    let (url, state) = serve(faults, true);
    let d = tmp();
    let store = d.path().join("store");
    let t0 = Instant::now();
    let out = Command::new(exe())
        .args(["--no-progress", "ingest", "api", "--store", s(&store), "--bbox", "48.0,1.5,49.5,3.5", "--every", "0", "--count", "30"])
        .args([
            "--api-url",
            &format!("{url}/api"),
            "--token-url",
            &format!("{url}/token"),
            "--timeout",
            "0.5",
            "--backoff-ms",
            "50",
            "--flush-every",
            "7",
        ])
        .env("OPENSKY_CLIENT_ID", "tester")
        .env("OPENSKY_CLIENT_SECRET", "s3cr3t-value")
        .output()
        .unwrap();
    let stdout = ok(&out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(t0.elapsed() < Duration::from_secs(60));
    assert!(stdout.contains("30 snapshots"), "{stdout}");
    assert!(
        stdout.contains("429: 1") && stdout.contains("5xx: 3") && stdout.contains("timeouts: 1") && stdout.contains("bad bodies: 1"),
        "{stdout}"
    );
    let manifests = fs::read_dir(store.join("_manifest")).unwrap().count();
    assert_eq!(manifests, 30, "one manifest entry per snapshot");
    let expected = api_rows_expected();
    assert_eq!(store_counts(&store), (expected, expected));
    assert!(state.lock().unwrap().tokens_issued >= 2, "the 401 must make the client fetch a new token");
    // The secret never leaves the process except in the token request body.
    assert!(!state.lock().unwrap().seen_secret_in_query);
    assert!(!stdout.contains("s3cr3t") && !stderr.contains("s3cr3t"));
    for f in walk(&store) {
        let bytes = fs::read(&f).unwrap();
        assert!(!bytes.windows(12).any(|w| w == b"s3cr3t-value"), "secret written to {f}");
    }
    assert!(
        !store.join("_spool").exists()
            || fs::read_dir(store.join("_spool")).unwrap().filter(|e| e.as_ref().unwrap().path().is_file()).count() == 0
    );

    // A second run repeats the last snapshot (the server has no newer one): nothing is added.
    let again = ok(&Command::new(exe())
        .args([
            "--no-progress",
            "ingest",
            "api",
            "--store",
            s(&store),
            "--every",
            "0",
            "--count",
            "2",
            "--api-url",
            &format!("{url}/api"),
            "--token-url",
            &format!("{url}/token"),
        ])
        .env("OPENSKY_CLIENT_ID", "tester")
        .env("OPENSKY_CLIENT_SECRET", "s3cr3t-value")
        .output()
        .unwrap());
    assert!(again.contains("0 snapshots (2 repeats skipped)"), "{again}");
    assert_eq!(store_counts(&store), (expected, expected));
}

#[test]
fn api_poll_never_spends_more_than_its_credit_budget() {
    let (url, state) = serve(vec![], false);
    let d = tmp();
    let store = d.path().join("store");
    // A 4°×4° box costs 1 credit per call; a budget of 5 allows five calls out of ten asked for.
    let stdout = ok(&Command::new(exe())
        .args([
            "--no-progress",
            "ingest",
            "api",
            "--store",
            s(&store),
            "--bbox",
            "47,0,51,4",
            "--every",
            "0",
            "--count",
            "10",
            "--credits",
            "5",
        ])
        .args(["--api-url", &format!("{url}/api")])
        .env_remove("OPENSKY_CLIENT_ID")
        .output()
        .unwrap());
    assert!(stdout.contains("5 credits spent") && stdout.contains("credit budget of 5 reached"), "{stdout}");
    assert_eq!(state.lock().unwrap().request, 5, "no request beyond the budget reached the server");
    assert_eq!(fs::read_dir(store.join("_manifest")).unwrap().count(), 5);
}

#[test]
fn a_second_writer_is_refused_while_the_store_is_locked() {
    let (url, _state) = serve(vec!["slow", "slow", "slow"], false);
    let d = tmp();
    let store = d.path().join("store");
    let mut poller = Command::new(exe())
        .args([
            "--no-progress",
            "ingest",
            "api",
            "--store",
            s(&store),
            "--every",
            "0",
            "--count",
            "1",
            "--timeout",
            "5",
            "--api-url",
            &format!("{url}/api"),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let out = pipeline(&["ingest", "dump", s(&shared().join("savan")), "--store", s(&store)]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr.contains("being written by another job"), "{stderr}");
    assert!(poller.wait().unwrap().success());
    // Once the first job is gone the lock is free again.
    ok(&pipeline(&["ingest", "dump", s(&shared().join("savan")), "--store", s(&store)]));
    let _ = std::io::stdout().flush();
}

// ---------------------------------------------------------------------------------------------
// T-CFM on real windows, through the library.

use tcfm_pipeline::domains::forecast::models::target::{absolute_window_set, window_set};
use tcfm_pipeline::domains::forecast::stages::window::{read_windows, WindowMetadata};
use tcfm_pipeline::engine::models::cfm::{cfm_sample, Cfm};
use tcfm_pipeline::engine::models::train::{train, TrainConfig};
use tcfm_pipeline::engine::models::unet::UnetConfig;

fn savan_windows() -> (tempfile::TempDir, Vec<tcfm_pipeline::domains::forecast::data::Window>, WindowMetadata) {
    let d = tmp();
    let work = d.path().join("w");
    ok(&pipeline(&["run", "forecast", "--input", s(&shared().join("savan")), "--workdir", s(&work), "--until", "window"]));
    let meta: WindowMetadata = serde_json::from_str(&fs::read_to_string(work.join("window/metadata.json")).unwrap()).unwrap();
    let w = read_windows(&work.join("window/train.parquet")).unwrap();
    (d, w, meta)
}

fn tiny_unet() -> UnetConfig {
    UnetConfig { dim: 8, dim_mults: vec![1, 2], ..UnetConfig::default() }
}

#[test]
fn flightbert_keeps_the_weights_of_its_best_validation_and_stops_on_patience() {
    use tcfm_pipeline::domains::forecast::models::flightbert::{train_flightbert, validation_ade_km, FlightBertConfig};
    let (_d, windows, meta) = savan_windows();
    let step_s = meta.step_s as f64;
    let split = |w: &[tcfm_pipeline::domains::forecast::data::Window]| {
        (w.iter().map(|w| w.history.clone()).collect::<Vec<_>>(), w.iter().map(|w| w.future.clone()).collect::<Vec<_>>())
    };
    // Train on the first windows, validate on the last ones (other flights).
    let n = windows.len();
    let ((th, tf), (vh, vf)) = (split(&windows[..n / 2]), split(&windows[n - 64..]));
    let device = burn::prelude::Device::flex();
    // A rate this high overfits and oscillates quickly, so the best validation is not the last.
    let cfg = FlightBertConfig {
        d_model: 16,
        n_heads: 2,
        n_layers: 1,
        d_ff: 32,
        steps: 300,
        batch_size: 16,
        lr: 1e-2,
        seed: 3,
        val_every: 0,
        patience: 0,
        decode: Default::default(),
    };
    let (_, plain) = train_flightbert(&cfg, &th, &tf, (&vh, &vf), step_s, &device).unwrap();
    assert!(plain.validation.is_empty() && plain.kept_step == 300, "without validation the last weights are kept");
    let with_val = FlightBertConfig { val_every: 10, patience: 3, ..cfg.clone() };
    let (fb, fit) = train_flightbert(&with_val, &th, &tf, (&vh, &vf), step_s, &device).unwrap();
    // Validation draws nothing: the training curve is the plain one up to where it stopped.
    assert_eq!(&plain.curve[..fit.curve.len()], &fit.curve[..]);
    let (best_step, best) = fit.validation.iter().cloned().fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
    assert_eq!(fit.kept_step, best_step);
    // Stopped by patience, before the last step: the last three validations did not beat the
    // best by 0.1 %, and the weights kept are older than the last ones.
    assert!(fit.curve.len() < cfg.steps && fit.kept_step < fit.curve.len(), "{:?}", fit.validation);
    assert!(fit.validation.iter().rev().take(3).all(|&(_, v)| v >= best * (1.0 - 1e-3)), "{:?}", fit.validation);
    // The weights returned are the best validation's: their ADE on the same windows is it.
    let again = validation_ade_km(&fb, &vh, &vf, step_s).unwrap();
    assert!((again - best).abs() <= 1e-9 * best, "kept weights score {again} km, the best validation was {best} km");
}

#[test]
fn models_trained_side_by_side_equal_those_trained_one_after_the_other() {
    use tcfm_pipeline::engine::models::train::{train_jobs, TrainJob};
    use tcfm_pipeline::engine::models::unet::FlatParams;
    let (d, windows, meta) = savan_windows();
    let norm = meta.normalisation.clone().unwrap();
    let (ts, vs) = (absolute_window_set(&windows[..64], &norm), absolute_window_set(&windows[64..96], &norm));
    let cfg = TrainConfig {
        steps: 12,
        batch_size: 8,
        accumulate: 2,
        val_every: 4,
        val_windows: 16,
        ema_start: 2,
        checkpoint_every: 6,
        ..TrainConfig::default()
    };
    let objs = [tcfm_pipeline::engine::models::Generative::Tcfm, tcfm_pipeline::engine::models::Generative::Ddpm]
        .map(|m| m.objective(0.0, 20, Default::default(), 0.0));
    let unet = tiny_unet();
    let run = |side_by_side: bool, folder: &str| {
        let jobs: Vec<TrainJob> = objs
            .iter()
            .map(|o| TrainJob {
                obj: o.as_ref(),
                unet: &unet,
                cfg: &cfg,
                train_set: &ts,
                val_set: &vs,
                dir: d.path().join(folder).join(o.name()),
                label: String::new(),
            })
            .collect();
        train_jobs(&jobs, tcfm_pipeline::engine::models::DeviceKind::Flex, false, side_by_side).unwrap()
    };
    let (one_by_one, side) = (run(false, "sequential"), run(true, "side"));
    for (a, b) in one_by_one.iter().zip(&side) {
        let curve =
            |t: &tcfm_pipeline::engine::models::train::Trained| t.curve.iter().map(|p| (p.step, p.train, p.val)).collect::<Vec<_>>();
        assert_eq!(curve(a), curve(b), "the loss curves differ");
        assert!(FlatParams::of(&a.net).values == FlatParams::of(&b.net).values, "the trained weights differ");
    }
    // The two models are not one model twice (the comparison could not pass by accident).
    assert!(FlatParams::of(&one_by_one[0].net).values != FlatParams::of(&one_by_one[1].net).values);
}

#[test]
fn tiny_tcfm_overfits_real_windows_resumes_exactly_and_samples_in_range() {
    let (d, windows, meta) = savan_windows();
    let norm = meta.normalisation.clone().unwrap();
    // A handful of real windows, spread over the flights.
    let few: Vec<_> = (0..8).map(|i| windows[i * windows.len() / 8].clone()).collect();
    let set = absolute_window_set(&few, &norm);
    let device = burn::prelude::Device::flex();
    let flex = tcfm_pipeline::engine::models::DeviceKind::Flex;
    let fused = tcfm_pipeline::engine::models::train::TrainPath::Fused;
    let cfg = TrainConfig {
        steps: 400,
        batch_size: 8,
        accumulate: 2,
        lr: 3e-3,
        lr_schedule: Default::default(),
        ema_decay: 0.0,
        ema_start: 0,
        val_every: 0,
        val_windows: 8,
        checkpoint_every: 50,
        seed: 7,
        patience: 0,
    };
    let obj = Cfm::default();
    // Two training curves are one: the same steps, losses equal to float rounding.
    let same_curve = |x: &[tcfm_pipeline::engine::models::train::LossPoint], y: &[tcfm_pipeline::engine::models::train::LossPoint]| {
        assert_eq!(x.len(), y.len());
        for (a, b) in x.iter().zip(y) {
            assert!(
                a.step == b.step && (a.train - b.train).abs() <= 1e-6 * b.train.abs().max(1e-3),
                "step {}: {} vs {}",
                a.step,
                a.train,
                b.train
            );
        }
    };
    let full = train(&obj, &tiny_unet(), &cfg, &set, &set, flex, fused, &d.path().join("full"), false).unwrap();
    let first: f64 = full.curve[..10].iter().map(|p| p.train).sum::<f64>() / 10.0;
    let last: f64 = full.curve[390..].iter().map(|p| p.train).sum::<f64>() / 10.0;
    assert!(last < 0.5 * first, "the loss must fall on 8 windows: {first:.4} -> {last:.4}");

    // Stop at 50 steps, then resume to the end: the same curve, step for step.
    let part = d.path().join("part");
    train(&obj, &tiny_unet(), &TrainConfig { steps: 50, ..cfg.clone() }, &set, &set, flex, fused, &part, false).unwrap();
    let resumed = train(&obj, &tiny_unet(), &cfg, &set, &set, flex, fused, &part, false).unwrap();
    assert_eq!(resumed.resumed_from, Some(50));
    assert_eq!(resumed.curve.len(), full.curve.len());
    // Other windows in the same folder start afresh: a checkpoint of other data is never resumed.
    let other = absolute_window_set(&windows[..8], &norm);
    let fresh = train(&obj, &tiny_unet(), &TrainConfig { steps: 60, ..cfg.clone() }, &other, &other, flex, fused, &part, false).unwrap();
    assert_eq!(fresh.resumed_from, None, "resumed a checkpoint trained on other windows");
    // And a finished checkpoint of the same objective with other settings is trained afresh;
    // the very same one is reused, with its validation loss at the one-step start beside the other.
    let settings = d.path().join("settings");
    let short = TrainConfig { steps: 20, val_every: 10, ..cfg.clone() };
    let plain = train(&obj, &tiny_unet(), &short, &set, &set, flex, fused, &settings, false).unwrap();
    let end = plain.curve.last().unwrap();
    assert!(end.val.is_some() && end.val_start.is_some() && end.val != end.val_start, "{end:?}");
    let shared = Cfm { one_step_share: 0.5, ..Cfm::default() };
    assert_eq!(
        train(&shared, &tiny_unet(), &short, &set, &set, flex, fused, &settings, false).unwrap().resumed_from,
        None,
        "resumed a checkpoint of another one-step share"
    );
    let data = Cfm { prediction: tcfm_pipeline::engine::models::cfm::CfmPrediction::Data, ..Cfm::default() };
    assert_eq!(
        train(&data, &tiny_unet(), &short, &set, &set, flex, fused, &settings, false).unwrap().resumed_from,
        None,
        "resumed a checkpoint of another prediction"
    );
    assert_eq!(train(&data, &tiny_unet(), &short, &set, &set, flex, fused, &settings, false).unwrap().resumed_from, Some(20));
    same_curve(&resumed.curve, &full.curve);

    // With patience, training stops once validation (on other windows: it overfits these 8)
    // stops improving, and a re-run resumes into the stop instead of training on.
    let stop = TrainConfig { val_every: 10, patience: 3, ..cfg.clone() };
    let stopped = train(&obj, &tiny_unet(), &stop, &set, &other, flex, fused, &d.path().join("stop"), false).unwrap();
    let at = stopped.curve.last().unwrap().step;
    assert!(at < cfg.steps && stop.plateaued(&stopped.curve), "stopped at {at} of {}", cfg.steps);
    let vals: Vec<f64> = stopped.curve.iter().filter_map(|p| p.val).collect();
    let best = vals.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(vals[vals.len() - 3..].iter().all(|&v| v >= best * (1.0 - 1e-3)), "the last three validations did not improve: {vals:?}");
    let again = train(&obj, &tiny_unet(), &stop, &set, &other, flex, fused, &d.path().join("stop"), false).unwrap();
    assert_eq!((again.resumed_from, again.curve.len()), (Some(at), stopped.curve.len()), "a re-run after the stop trains nothing more");
    // A longer patience resumes the stopped run and trains on to where a run with it from the
    // start stops, loss for loss; a shorter one trains afresh.
    let longer = TrainConfig { patience: 6, ..stop.clone() };
    let resumed = train(&obj, &tiny_unet(), &longer, &set, &other, flex, fused, &d.path().join("stop"), false).unwrap();
    let direct = train(&obj, &tiny_unet(), &longer, &set, &other, flex, fused, &d.path().join("longer"), false).unwrap();
    assert_eq!(resumed.resumed_from, Some(at));
    assert!(direct.curve.len() > stopped.curve.len(), "patience 6 trains past patience 3's stop at {at}");
    same_curve(&resumed.curve, &direct.curve);
    let shorter = TrainConfig { patience: 2, ..stop.clone() };
    assert_eq!(train(&obj, &tiny_unet(), &shorter, &set, &other, flex, fused, &d.path().join("longer"), false).unwrap().resumed_from, None);

    // The fused CPU path (above) and burn's autodiff train the same model: same draws, losses
    // equal to float rounding at first, and still within a few per cent after 30 steps.
    let burn = train(
        &obj,
        &tiny_unet(),
        &TrainConfig { steps: 30, ..cfg.clone() },
        &set,
        &set,
        flex,
        tcfm_pipeline::engine::models::train::TrainPath::Burn,
        &d.path().join("burn"),
        false,
    )
    .unwrap();
    for (a, b) in burn.curve.iter().zip(&full.curve) {
        let tol = if a.step <= 3 { 1e-4 } else { 3e-2 };
        assert!((a.train - b.train).abs() <= tol * b.train, "step {}: burn's loss {} vs the fused path's {}", a.step, a.train, b.train);
    }

    // Samples of the trained model stay in (a margin around) the data range.
    let (cond, _, _) = set.batch(&[0, 1, 2, 3], &device);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
    let x = cfm_sample(&full.net, Default::default(), full.net.encode(&cond.repeat_each(5)), 4, set.h, 5, 20, &mut rng, None, &device);
    let v: Vec<f32> = x.into_data().try_to_vec::<f32>().unwrap();
    let inside = v.iter().filter(|x| x.is_finite() && x.abs() <= 1.2).count() as f64 / v.len() as f64;
    eprintln!("first {first:.4} last {last:.4} inside {inside:.4} max {}", v.iter().fold(0f32, |m, x| m.max(x.abs())));
    assert!(inside >= 0.99, "samples outside the normalised data range: {:.1} % inside [-1.2, 1.2]", inside * 100.0);
    // And a NaN learning rate is refused with a clear error, not trained through.
    let err =
        train(&obj, &tiny_unet(), &TrainConfig { steps: 3, lr: f64::NAN, ..cfg }, &set, &set, flex, fused, &d.path().join("nan"), false);
    let msg = err.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(
        msg.contains("training loss became NaN") && msg.contains("refusing"),
        "a NaN learning rate must stop training with a clear error, got {msg:?}"
    );
}

#[test]
fn inpainting_pins_states_at_every_step_for_cfm_and_ddpm_and_the_loss_skips_them() {
    use burn::prelude::{Tensor, TensorData};
    use tcfm_pipeline::engine::models::cfm::{Cfm, Pin};
    use tcfm_pipeline::engine::models::objective::Objective;
    let (_d, windows, meta) = savan_windows();
    let set = absolute_window_set(&windows[..2], meta.normalisation.as_ref().unwrap());
    let device = burn::prelude::Device::flex();
    let net = tcfm_pipeline::engine::models::unet::ConditionalUnet1d::new_seeded(&tiny_unet(), &device, 0);
    let (cond, future, _) = set.batch(&[0, 1], &device);
    // Pin the first and the last state (planning's start and goal) to per-window values.
    let (h, f) = (set.h, 3);
    let mut mask = vec![0f32; h * f];
    for ff in 0..f {
        mask[ff] = 1.0;
        mask[(h - 1) * f + ff] = 1.0;
    }
    let values: Vec<f32> = (0..2 * h * f).map(|i| if i < h * f { 0.25 } else { -0.5 }).collect();
    let pin = Pin {
        mask: Tensor::from_data(TensorData::new(mask.clone(), [1, h, f]), &device),
        values: Tensor::from_data(TensorData::new(values, [2, h, f]), &device),
    };
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(2);
    let sched = tcfm_pipeline::engine::models::ddpm::Schedule::cosine(20);
    // Both samplers at K = 3 with a pin, the noise drawn from `rng` in this order.
    let draw = |pin: &Pin, rng: &mut rand_chacha::ChaCha8Rng| {
        let enc = || net.encode(&cond.repeat_each(3));
        let ddpm = tcfm_pipeline::engine::models::ddpm::ddpm_sample;
        [
            ("cfm", cfm_sample(&net, Default::default(), enc(), 2, h, 3, 4, rng, Some(pin), &device)),
            ("ddpm", ddpm(&net, &sched, enc(), 2, h, 3, 5, rng, Some(pin), &device)),
        ]
    };
    for (name, x) in draw(&pin, &mut rng) {
        let v: Vec<f32> = x.into_data().try_to_vec::<f32>().unwrap();
        for s in 0..6 {
            let want = if s < 3 { 0.25 } else { -0.5 };
            for ff in 0..f {
                assert_eq!((v[(s * h) * f + ff], v[(s * h + h - 1) * f + ff]), (want, want), "{name}: sample {s} lost its pins");
            }
            assert!(v[(s * h + 30) * f] != want, "{name}: an unpinned state was pinned");
        }
    }
    // Per-row masks (tracking: only the windows detected at their start pin it): row 0 pins
    // its first state, row 1 nothing.
    let mut rows = vec![0f32; 2 * h * f];
    rows[..f].fill(1.0);
    let values: Vec<f32> = (0..2 * h * f).map(|i| if i < h * f { 0.25 } else { -0.5 }).collect();
    let per_row = Pin {
        mask: Tensor::from_data(TensorData::new(rows, [2, h, f]), &device),
        values: Tensor::from_data(TensorData::new(values, [2, h, f]), &device),
    };
    for (name, x) in draw(&per_row, &mut rng) {
        let v: Vec<f32> = x.into_data().try_to_vec::<f32>().unwrap();
        for s in 0..3 {
            assert!((0..f).all(|ff| v[s * h * f + ff] == 0.25), "{name}: row 0's sample {s} lost its pin");
            assert!(v[(s * h + h - 1) * f] != 0.25, "{name}: row 0's unpinned last state was pinned");
            assert!(v[(3 + s) * h * f] != -0.5, "{name}: row 1 (nothing pinned) was pinned");
        }
    }
    // The loss skips pinned entries (start and goal): it differs from the unmasked loss on the
    // same draws and stays finite.
    let m = Tensor::from_data(TensorData::new(mask.clone(), [1, h, f]), &device);
    let mut r1 = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
    let mut r2 = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
    let with = Cfm::default().loss(&net, future.clone(), &cond, Some(&m), &mut r1).into_scalar::<f32>();
    let without = Cfm::default().loss(&net, future, &cond, None, &mut r2).into_scalar::<f32>();
    assert!(with.is_finite() && with > 0.0 && (with - without).abs() > 1e-7, "masked {with} vs unmasked {without}");
    // The same mask given per row is the same loss (each free entry counted once).
    let both = Tensor::from_data(TensorData::new([mask.clone(), mask].concat(), [2, h, f]), &device);
    let mut r3 = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
    let (_, future, _) = set.batch(&[0, 1], &device);
    let per = Cfm::default().loss(&net, future, &cond, Some(&both), &mut r3).into_scalar::<f32>();
    assert!((per - with).abs() <= 1e-6 * with.abs(), "per-row mask {per} vs shared {with}");
}

#[test]
fn relative_target_shows_the_encoder_displacements_and_inverts_exactly() {
    use tcfm_pipeline::domains::forecast::models::target::TargetTransform;
    let (_d, windows, meta) = savan_windows();
    let norm = meta.normalisation.clone().unwrap();
    let target = TargetTransform::from_name("relative", &windows, &norm).unwrap();
    assert!(TargetTransform::from_name("sideways", &windows, &norm).unwrap_err().to_string().contains("models.target"));
    assert_eq!(target.history_features(), 6);
    let rel = window_set(&windows, &norm, &target);
    let abs = absolute_window_set(&windows, &norm);
    assert_eq!((rel.hf, abs.hf), (6, 3));
    let (t, h) = (rel.t, rel.h);
    let mut within = 0usize;
    for i in 0..rel.n {
        for j in 0..t {
            let r = &rel.history[(i * t + j) * 6..(i * t + j + 1) * 6];
            let a = &abs.history[(i * t + j) * 3..(i * t + j + 1) * 3];
            // The position half is the reference's input, unchanged.
            assert_eq!(&r[3..], a, "window {i} step {j}: positions");
            if j == t - 1 {
                assert_eq!(&r[..3], &[0.0, 0.0, 0.0], "the last point is its own origin");
            }
        }
        let oldest = &rel.history[i * t * 6..i * t * 6 + 3];
        within += oldest.iter().all(|v| v.abs() <= 1.0) as usize;
        // Model space → positions: the future comes back exactly.
        let r = norm.ranges();
        let hist_n = tcfm_pipeline::domains::forecast::models::target::normalised(&windows[i].history, &norm);
        let back = target.decode_future(&hist_n, h, |j, f| rel.future[(i * h + j) * 3 + f] as f64);
        for (jj, p) in windows[i].future.iter().enumerate().step_by(7) {
            for f in 0..3 {
                let b = r[f].denormalise(back[jj][f]);
                assert!((b - p[f]).abs() <= 1e-4 * p[f].abs().max(1.0), "window {i} step {jj} feature {f}: {b} vs {}", p[f]);
            }
        }
    }
    // The scale is the 99th percentile of the oldest displacement per feature: nearly all lie in ±1.
    assert!(within as f64 >= 0.95 * rel.n as f64, "{within} of {} windows within ±1", rel.n);

    // The residual target measures from the constant-velocity extrapolation (over 2 steps):
    // real futures still come back exactly, and on these flights the residual at 15 min is
    // smaller than the plain displacement for most windows (aircraft mostly fly straight).
    let res = TargetTransform::from_name("residual", &windows, &norm).unwrap();
    let res_set = window_set(&windows, &norm, &res);
    let (mut smaller, r) = (0usize, norm.ranges());
    for (i, w) in windows.iter().enumerate() {
        let hist_n = tcfm_pipeline::domains::forecast::models::target::normalised(&w.history, &norm);
        let n = hist_n.len();
        let back = res.decode_future(&hist_n, h, |j, f| res_set.future[(i * h + j) * 3 + f] as f64);
        for f in 0..2 {
            let o = res.origin(&hist_n, 29, f);
            assert!((o - (hist_n[n - 1][f] + 30.0 * (hist_n[n - 1][f] - hist_n[n - 3][f]) / 2.0)).abs() < 1e-12);
            let b = r[f].denormalise(back[29][f]);
            assert!((b - w.future[29][f]).abs() < 1e-4, "residual round trip {b} vs {}", w.future[29][f]);
        }
        let d = |o: [f64; 2]| ((r[0].normalise(w.future[29][0]) - o[0]).powi(2) + (r[1].normalise(w.future[29][1]) - o[1]).powi(2)).sqrt();
        smaller += (d([res.origin(&hist_n, 29, 0), res.origin(&hist_n, 29, 1)]) < d([hist_n[n - 1][0], hist_n[n - 1][1]])) as usize;
    }
    assert!(smaller * 2 > windows.len(), "constant velocity should beat standing still at 15 min: {smaller} of {}", windows.len());

    // The increments target measures each step from the one before: real futures come back
    // exactly through the running sum, and the same model-space error (±0.05 at every step, signs
    // drawn per step) moves a step's position relative to its neighbour less than with `relative`,
    // whose scale grows with the horizon: what makes sampled steps imply impossible speeds.
    let inc = TargetTransform::from_name("increments", &windows, &norm).unwrap();
    let inc_set = window_set(&windows, &norm, &inc);
    assert_eq!(inc.history_features(), 6);
    let (mut jump_rel, mut jump_inc) = (0.0, 0.0);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    for (i, w) in windows.iter().enumerate() {
        let hist_n = tcfm_pipeline::domains::forecast::models::target::normalised(&w.history, &norm);
        let back = inc.decode_future(&hist_n, h, |j, f| inc_set.future[(i * h + j) * 3 + f] as f64);
        for (j, p) in w.future.iter().enumerate() {
            for f in 0..3 {
                let b = r[f].denormalise(back[j][f]);
                assert!(
                    (b - p[f]).abs() <= 1e-4 * p[f].abs().max(1.0),
                    "increments round trip, window {i} step {j} feature {f}: {b} vs {}",
                    p[f]
                );
            }
        }
        let noise: Vec<f64> = (0..h * 3).map(|_| if rand::Rng::random_bool(&mut rng, 0.5) { 0.05 } else { -0.05 }).collect();
        for (t, set, jump) in [(&target, &rel, &mut jump_rel), (&inc, &inc_set, &mut jump_inc)] {
            let clean = t.decode_future(&hist_n, h, |j, f| set.future[(i * h + j) * 3 + f] as f64);
            let noisy = t.decode_future(&hist_n, h, |j, f| set.future[(i * h + j) * 3 + f] as f64 + noise[j * 3 + f]);
            let err: Vec<f64> = (0..h).map(|j| noisy[j][0] - clean[j][0]).collect();
            *jump += err.windows(2).map(|e| (e[1] - e[0]).abs()).sum::<f64>();
        }
    }
    assert!(jump_inc < 0.5 * jump_rel, "step-to-step error: increments {jump_inc} vs relative {jump_rel}");
    // `increments_position`: longitude and latitude as `increments`, the altitude as `relative`,
    // and the futures still come back exactly.
    let mix = TargetTransform::from_name("increments_position", &windows, &norm).unwrap();
    let mix_set = window_set(&windows, &norm, &mix);
    for i in (0..windows.len()).step_by(11) {
        for j in 0..h {
            let at = (i * h + j) * 3;
            assert_eq!(&mix_set.future[at..at + 2], &inc_set.future[at..at + 2], "window {i} step {j}: lon/lat as increments");
            assert_eq!(mix_set.future[at + 2], rel.future[at + 2], "window {i} step {j}: altitude as relative");
        }
        let hist_n = tcfm_pipeline::domains::forecast::models::target::normalised(&windows[i].history, &norm);
        let back = mix.decode_future(&hist_n, h, |j, f| mix_set.future[(i * h + j) * 3 + f] as f64);
        for (j, p) in windows[i].future.iter().enumerate() {
            for f in 0..3 {
                let b = r[f].denormalise(back[j][f]);
                assert!((b - p[f]).abs() <= 1e-4 * p[f].abs().max(1.0), "increments_position round trip, window {i} step {j} feature {f}");
            }
        }
    }

    // An altitude knee (1,000 ft): real futures still come back exactly, and the same
    // model-space error (±0.03 at 30 min) costs a level window's altitude far fewer feet than the
    // linear scale does, while the samples cannot leave the train windows' range.
    let knee = TargetTransform::from_name("increments_position", &windows, &norm).unwrap().with_altitude_knee(
        1000.0 / tcfm_pipeline::domains::forecast::metrics::FT_PER_M,
        &windows,
        &norm,
    );
    let knee_set = window_set(&windows, &norm, &knee);
    let (mut level, mut ft_linear, mut ft_knee) = (0usize, 0.0, 0.0);
    for (i, w) in windows.iter().enumerate() {
        let hist_n = tcfm_pipeline::domains::forecast::models::target::normalised(&w.history, &norm);
        let back = knee.decode_future(&hist_n, h, |j, f| knee_set.future[(i * h + j) * 3 + f] as f64);
        for (j, p) in w.future.iter().enumerate().step_by(5) {
            let b = r[2].denormalise(back[j][2]);
            assert!((b - p[2]).abs() <= 1e-4 * p[2].abs().max(1.0), "knee round trip, window {i} step {j}: {b} vs {}", p[2]);
        }
        if w.future.iter().all(|p| (p[2] - w.history[w.history.len() - 1][2]).abs() < 1.0) {
            level += 1;
            for (t, set, ft) in [(&mix, &mix_set, &mut ft_linear), (&knee, &knee_set, &mut ft_knee)] {
                let off = t.decode_future(&hist_n, h, |j, f| set.future[(i * h + j) * 3 + f] as f64 + if f == 2 { 0.03 } else { 0.0 });
                *ft += (r[2].denormalise(off[h - 1][2]) - w.future[h - 1][2]).abs() * tcfm_pipeline::domains::forecast::metrics::FT_PER_M;
            }
        }
        let wild = knee.decode_future(&hist_n, h, |_, f| if f == 2 { 50.0 } else { 0.0 });
        assert!(r[2].denormalise(wild[h - 1][2]) < 30_000.0, "a wild sample is clamped to the train range");
    }
    assert!(level > 0 && ft_knee < 0.5 * ft_linear, "{level} level windows: knee {ft_knee} ft vs linear {ft_linear} ft");

    // A model of this target forecasts in raw units with either sampler, on burn and on the
    // fused CPU path alike (they compute the same function).
    use tcfm_pipeline::domains::forecast::models::tcfm::TcfmForecaster;
    use tcfm_pipeline::domains::forecast::models::Forecaster;
    use tcfm_pipeline::engine::models::Sampler;
    let device = burn::prelude::Device::flex();
    let unet = tcfm_pipeline::domains::forecast::models::target::unet_for(&tiny_unet(), &target);
    assert_eq!(unet.history_dim, 6);
    let net = tcfm_pipeline::engine::models::unet::ConditionalUnet1d::new_seeded(&unet, &device, 3);
    let hist: Vec<Vec<[f64; 3]>> = windows.iter().step_by(windows.len() / 3).take(3).map(|w| w.history.clone()).collect();
    for sampler in [Sampler::Cfm(Default::default()), Sampler::Ddpm(tcfm_pipeline::engine::models::ddpm::Schedule::cosine(100))] {
        let ddpm = matches!(sampler, Sampler::Ddpm(_));
        // A kind that is not the CPU's makes the forecaster sample through burn (on the same device).
        use tcfm_pipeline::engine::models::DeviceKind;
        let mk =
            |sampler, kind: DeviceKind| TcfmForecaster::new(sampler, net.clone(), norm.clone(), target.clone(), 3, 2, kind, device.clone());
        let (fused, plain) = (
            mk(sampler, DeviceKind::Flex),
            mk(
                if ddpm {
                    Sampler::Ddpm(tcfm_pipeline::engine::models::ddpm::Schedule::cosine(100))
                } else {
                    Sampler::Cfm(Default::default())
                },
                DeviceKind::Wgpu,
            ),
        );
        assert!(fused.unet.fast.is_some() && plain.unet.fast.is_none());
        let (a, b) = (fused.forecast_batch(&hist, h, 30.0, 4, 9).unwrap(), plain.forecast_batch(&hist, h, 30.0, 4, 9).unwrap());
        assert_eq!((a.len(), a[0].len(), a[0][0].len()), (3, 4, h));
        for (wa, wb) in a.iter().zip(&b) {
            for (sa, sb) in wa.iter().zip(wb) {
                for (pa, pb) in sa.iter().zip(sb) {
                    assert!(pa.iter().all(|v| v.is_finite()));
                    assert!(
                        (pa[0] - pb[0]).abs() < 1e-3 && (pa[1] - pb[1]).abs() < 1e-3 && (pa[2] - pb[2]).abs() < 1.0,
                        "ddpm {ddpm}: fused {pa:?} vs burn {pb:?}"
                    );
                }
            }
        }
    }

    // A clock channel beside the future (`models.clock = "step"`): the same three features, then
    // τ pinned at every step; the U-Net grows to 4 channels and forecasts come back in raw units
    // on both paths.
    let clocked = target.clone().with_clock(tcfm_pipeline::domains::forecast::models::target::FutureClock::Step);
    let cs = window_set(&windows, &norm, &clocked);
    assert_eq!((cs.f, cs.future.len()), (4, rel.future.len() / 3 * 4));
    let mask = cs.pin_mask.as_ref().expect("the clock is pinned");
    assert_eq!(mask.len(), h * 4);
    for j in 0..h {
        assert_eq!(&mask[j * 4..j * 4 + 4], &[0.0, 0.0, 0.0, 1.0], "only the clock is pinned");
        for i in [0, rel.n - 1] {
            assert_eq!(&cs.future[(i * h + j) * 4..(i * h + j) * 4 + 3], &rel.future[(i * h + j) * 3..(i * h + j + 1) * 3]);
            assert!((cs.future[(i * h + j) * 4 + 3] - (2.0 * j as f32 / (h - 1) as f32 - 1.0)).abs() < 1e-6);
        }
    }
    let unet = tcfm_pipeline::domains::forecast::models::target::unet_for(&tiny_unet(), &clocked);
    assert_eq!(unet.transition_dim, 4);
    let net = tcfm_pipeline::engine::models::unet::ConditionalUnet1d::new_seeded(&unet, &device, 3);
    use tcfm_pipeline::engine::models::DeviceKind;
    let mk = |kind: DeviceKind| {
        TcfmForecaster::new(Sampler::Cfm(Default::default()), net.clone(), norm.clone(), clocked.clone(), 3, 2, kind, device.clone())
    };
    let (a, b) = (
        mk(DeviceKind::Flex).forecast_batch(&hist, h, 30.0, 4, 9).unwrap(),
        mk(DeviceKind::Wgpu).forecast_batch(&hist, h, 30.0, 4, 9).unwrap(),
    );
    assert_eq!((a.len(), a[0].len(), a[0][0].len()), (3, 4, h));
    for (pa, pb) in a.iter().flatten().flatten().zip(b.iter().flatten().flatten()) {
        assert!(
            pa.iter().all(|v| v.is_finite()) && (pa[0] - pb[0]).abs() < 1e-3 && (pa[1] - pb[1]).abs() < 1e-3,
            "clock: fused {pa:?} vs burn {pb:?}"
        );
    }
    // Decoded around the clock: a network that outputs 0 forecasts the relative target's
    // origin (the last history point) at every step; reading the clock as a feature would not.
    use tcfm_pipeline::engine::models::unet::FlatParams;
    let zero = FlatParams::write_into(&vec![0.0; FlatParams::of(&net).values.len()], net.clone());
    let still = TcfmForecaster::new(
        Sampler::Cfm(tcfm_pipeline::engine::models::cfm::CfmPrediction::Data),
        zero,
        norm.clone(),
        clocked.clone(),
        1,
        2,
        DeviceKind::Flex,
        device.clone(),
    );
    for (hw, samples) in hist.iter().zip(still.forecast_batch(&hist, h, 30.0, 2, 9).unwrap()) {
        let last = hw[hw.len() - 1];
        for p in samples.iter().flatten() {
            assert!(
                (p[0] - last[0]).abs() < 1e-6 && (p[1] - last[1]).abs() < 1e-6 && (p[2] - last[2]).abs() < 1e-2,
                "{p:?} vs the last point {last:?}"
            );
        }
    }
}

/// A tracking configuration small enough for tests.
fn tiny_tracking(dir: &Path) -> PathBuf {
    let text = format!(
        "[run]\nworkdir = \"{w}\"\nreports_dir = \"{r}\"\nterrain = \"{t}\"\n[simulate]\ntrain_seeds = [0, 12]\nval_seeds = [400, 403]\ntest_seeds = [500, 504]\n\
         [window]\ntrain_stride = 10\neval_stride = 20\n[models]\nsampling_steps = 2\nddpm_sampling_steps = 2\nreplicas = 2\n[models.unet]\ndim = 8\ndim_mults = [1, 2]\ntransition_dim = 2\nglobal_dim = 3\nhistory_dim = 6\n\
         [models.train]\nsteps = 4\nbatch_size = 8\naccumulate = 1\nval_every = 2\nval_windows = 8\ncheckpoint_every = 2\nema_start = 1\n\
         [evaluate]\nseeds = 2\nk = 4\neval_windows = 6\nsteps_study = [1, 3]\nsteps_study_windows = 2\nmap_windows = 1\n[evaluate.particle_filter]\nparticles = 40\n\
         [ablation]\ndatasets = [\"low\"]\nsteps = [1, 2]\nk = 3\n",
        w = s(&dir.join("work")),
        r = s(&dir.join("reports")),
        t = s(&Path::new(env!("CARGO_MANIFEST_DIR")).join("data/prisoner/forest.png")),
    );
    let p = dir.join("tracking.toml");
    fs::write(&p, text).unwrap();
    p
}

#[test]
fn tracking_runs_end_to_end_and_analysts_read_its_parquet() {
    let d = tmp();
    let cfg = tiny_tracking(d.path());
    let out = ok(&pipeline(&["run", "tracking", "--config", s(&cfg), "--dataset", "low"]));
    assert!(out.contains("simulate:") && out.contains("report:"), "{out}");
    let work = d.path().join("work");
    // Two trainings of ours (seeds 0 and 1: different weights), the published models once.
    for m in ["tcfm", "ddpm"] {
        let (first, second) = (
            fs::read(work.join("train/low").join(m).join("ema.bpk")).unwrap(),
            fs::read(work.join("train/low/replicas/1").join(m).join("ema.bpk")).unwrap(),
        );
        assert_ne!(first, second, "{m}: the second training has its own seed");
    }
    assert!(!work.join("train/low/replicas/2").exists() && !work.join("train/low/ablation/ref/replicas").exists());
    // Windows as the reference encodes them, read by DuckDB; train and test episodes disjoint.
    let got = python(
        "import duckdb,sys; c=duckdb.connect(); w=sys.argv[1]; \
         print(*c.execute(f\"select min(len(future_x)), max(len(future_y)), min(n_detections), max(n_detections), bool_and(len(detection_dt)=n_detections), bool_and(len(global)=3) from read_parquet('{w}/window/low/*.parquet')\").fetchone()); \
         print(c.execute(f\"select count(*) from (select seed from read_parquet('{w}/window/low/train.parquet') intersect select seed from read_parquet('{w}/window/low/test.parquet'))\").fetchone()[0]); \
         print(*c.execute(f\"select count(distinct seed), bool_and(x between 0 and 2427 and y between 0 and 2427), bool_and(detected = (detected_by is not null)), bool_and(detected = (reported_x is not null)) from read_parquet('{w}/simulate/low/episodes.parquet')\").fetchall()[0])",
        &[s(&work)],
    );
    let lines: Vec<&str> = got.lines().collect();
    assert_eq!(lines[0], "120 120 1 32 True True", "windows: {got}");
    assert_eq!(lines[1], "0", "train and test share episodes");
    let eps: Vec<&str> = lines[2].split_whitespace().collect();
    assert!(eps[0].parse::<u32>().unwrap() >= 15 && eps[1..] == ["True", "True", "True"], "episodes: {got}");
    // Flat metric rows with a dataset column: six models (ours, the published baselines, the
    // two baselines) × seeds × horizons × aggregates (mean and best of K, the samples' mean).
    let m = python(
        "import pyarrow.parquet as pq,sys; t=pq.read_table(sys.argv[1]).to_pylist(); main=[r for r in t if not r['model'].endswith('_steps_study') and r['model'] != 'simulator' and not r['aggregate'].startswith('ablation') and r['aggregate'] != 'ensemble']; \
         print(sorted({r['model'] for r in main}), sorted({r['horizon_min'] for r in main}), {r['dataset'] for r in t}, len(main), all(r['value'] >= 0 for r in t if r['aggregate'] != 'ablation_change'))",
        &[s(&work.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(
        m,
        "['cadence_ref', 'constant_velocity', 'ddpm', 'particle_filter', 'tcfm', 'tcfm_ref'] [0.0, 30.0, 60.0, 90.0, 120.0] {'low'} 180 True",
        "metrics: {m}"
    );
    // The samples as a distribution: an energy score per model, seed and horizon (a single
    // forecast's is its ADE; a sampler's is below its mean of K), the ADE of the samples' mean
    // (the same: a spread sampler's mean is nearer the truth than its samples on average) and
    // the bands' coverage per axis for the samplers only, shares in [0, 1] that grow with the band.
    let e = python(
        "import pyarrow.parquet as pq,sys; t=[r for r in pq.read_table(sys.argv[1]).to_pylist() if not r['model'].endswith('_steps_study')]; \
         ade={(r['model'],r['seed'],r['horizon_min']):r['value'] for r in t if r['aggregate']=='mean_of_k'}; \
         es={(r['model'],r['seed'],r['horizon_min']):r['value'] for r in t if r['metric']=='energy_score'}; \
         cov=[r for r in t if r['metric'].startswith('coverage_')]; c={(r['model'],r['seed'],r['feature'],r['horizon_min'],int(r['metric'][9:])):r['value'] for r in cov}; \
         sm={(r['model'],r['seed'],r['horizon_min']):r['value'] for r in t if r['aggregate']=='sample_mean'}; \
         print(sorted(es)==sorted(ade), all(abs(es[x]-ade[x])<1e-12 for x in es if x[0]=='constant_velocity'), all(es[x]<ade[x] for x in es if x[0] in ('tcfm','particle_filter') and x[2]>0)); \
         print(sorted(sm)==sorted(ade), all(abs(sm[x]-ade[x])<1e-12 for x in sm if x[0]=='constant_velocity'), all(sm[x]<ade[x] for x in sm if x[0] in ('tcfm','particle_filter') and x[2]>0)); \
         print(sorted({r['model'] for r in cov}), sorted({r['feature'] for r in cov}), sorted({r['unit'] for r in cov}), all(0<=v<=1 for v in c.values()), all(c[x[:4]+(10,)]<=c[x[:4]+(95,)] for x in c))",
        &[s(&work.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(
        e, "True True True\nTrue True True\n['cadence_ref', 'ddpm', 'particle_filter', 'tcfm', 'tcfm_ref'] ['x', 'y'] ['share'] True True",
        "distribution rows: {e}"
    );
    // The ablation: per family the reference, one variant per departure that applies to it
    // (DDPM already predicts the data) and ours, at each of the steps; every variant but the
    // reference has its change against the reference and a standard error at each horizon.
    let a = python(
        "import pyarrow.parquet as pq,sys; t=[r for r in pq.read_table(sys.argv[1]).to_pylist() if r['aggregate'].startswith('ablation')]; \
         m={(r['model'],r['sampling_steps']) for r in t if r['aggregate']=='ablation_mean_of_k'}; c={(r['model'],r['sampling_steps'],r['horizon_min']) for r in t if r['aggregate']=='ablation_change'}; \
         print(sorted({x for x,_ in m})); print(len(m), {n for _,n in m}, len(c), {r['k'] for r in t}, all(r['value']>=0 for r in t if r['aggregate']=='ablation_change_se'), ('tcfm_ref', 1, 0.0) in c)",
        &[s(&work.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(
        a,
        "['cadence_ref', 'cadence_ref+kinematic_target', 'cadence_ref+motion_tokens', 'cadence_ref+relative_target', 'cadence_ref+start_pin', 'ddpm', 'tcfm', 'tcfm_ref', 'tcfm_ref+data_prediction', 'tcfm_ref+kinematic_target', 'tcfm_ref+motion_tokens', 'tcfm_ref+relative_target', 'tcfm_ref+start_pin']\n26 {1, 2} 110 {3} True False",
        "ablation rows: {a}"
    );
    // One detection_rate row per dataset: the mean over episodes of the share of minutes after
    // the first in which anyone saw the fugitive, as DuckDB computes it from the episodes.
    let dr = python(
        "import duckdb,sys,pyarrow.parquet as pq; w=sys.argv[1]; \
         print(round(duckdb.sql(f\"select avg(r) from (select seed, avg(detected::int) r from read_parquet('{w}/simulate/low/episodes.parquet') where t_min > 0 group by seed)\").fetchall()[0][0], 9)); \
         t=[r for r in pq.read_table(w+'/evaluate/metrics.parquet').to_pylist() if r['metric']=='detection_rate']; \
         print(len(t), t[0]['model'], t[0]['dataset'], t[0]['unit'], round(t[0]['value'], 9))",
        &[s(&work)],
    );
    let (want, got_row) = dr.split_once('\n').unwrap();
    assert!(want.parse::<f64>().unwrap() > 0.0, "{dr}");
    assert_eq!(got_row, format!("1 simulator low share {want}"), "{dr}");
    let md = fs::read_to_string(work.join("report/report.md")).unwrap();
    assert!(md.contains("## Table I layout") && md.contains("| low | tcfm |") && md.contains("detection rate"), "{md}");
    assert!(
        md.contains("## The samples as a distribution")
            && md.contains("T-CFM's energy score against constant_velocity")
            && md.contains("T-CFM's samples' mean (ADE) against constant_velocity"),
        "{md}"
    );
    // The paper's Table I beside ours, the ablation table and the claims with a verdict each.
    assert!(md.contains("| low | paper | T-CFM | 0.055 |") && md.contains("| low | ours | tcfm_ref |"), "{md}");
    assert!(
        md.contains("| `tcfm_ref+start_pin` | + start_pin |")
            && md.contains("| `ddpm` | ours: + kinematic_target, start_pin, motion_tokens |"),
        "{md}"
    );
    let claim = md.lines().find(|l| l.starts_with("| low: T-CFM beats the particle filter")).expect("the particle-filter claim");
    assert!(
        claim.ends_with("holds** |") || claim.ends_with("holds only with our departures |") || claim.ends_with("**does not hold** |"),
        "{claim}"
    );
    let html = fs::read_to_string(work.join("report/report.html")).unwrap();
    assert!(html.matches("<svg").count() >= 3, "charts and a map");
    // A re-run skips every stage; a changed evaluation setting re-evaluates without retraining.
    let again = ok(&pipeline(&["run", "tracking", "--config", s(&cfg), "--dataset", "low"]));
    assert_eq!(again.matches("up to date, skipped").count(), 5, "{again}");
    // --reuse takes the stages up to window as they stand; train on is checked as usual.
    let reused = ok(&pipeline(&["run", "tracking", "--config", s(&cfg), "--dataset", "low", "--reuse", "window"]));
    assert_eq!((reused.matches("(reused: made").count(), reused.matches("up to date, skipped").count()), (2, 3), "{reused}");
    let text = fs::read_to_string(&cfg).unwrap().replace("eval_windows = 6", "eval_windows = 5");
    fs::write(&cfg, text).unwrap();
    let third = ok(&pipeline(&["run", "tracking", "--config", s(&cfg), "--dataset", "low"]));
    assert!(third.lines().any(|l| l.starts_with("train:") && l.contains("skipped")), "evaluation settings must not retrain: {third}");
    assert!(third.lines().any(|l| l.starts_with("evaluate:") && !l.contains("skipped")), "{third}");
    // Unknown names are errors, not defaults.
    let bad = pipeline(&["run", "tracking", "--config", s(&cfg), "--dataset", "extreme"]);
    let why = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && why.contains("unknown dataset \"extreme\"") && why.contains("`high`") && why.contains("`all`"),
        "{why}"
    );
}

/// A planning configuration small enough for tests (U-Maze only, H = 128): the one `.ci/run`
/// also runs, under a [run] section of this test's own directories.
fn tiny_planning(dir: &Path) -> PathBuf {
    let tiny = fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/planning_tiny.toml")).unwrap();
    let text = format!(
        "[run]\nworkdir = \"{w}\"\nreports_dir = \"{r}\"\nmazes = [\"umaze\"]\n{tiny}",
        w = s(&dir.join("work")),
        r = s(&dir.join("reports"))
    );
    let p = dir.join("planning.toml");
    fs::write(&p, text).unwrap();
    p
}

#[test]
fn planning_runs_end_to_end_and_analysts_read_its_parquet() {
    let d = tmp();
    let cfg = tiny_planning(d.path());
    let out = ok(&pipeline(&["run", "planning", "--config", s(&cfg)]));
    assert!(out.contains("expert score") && out.contains("report:"), "{out}");
    let work = d.path().join("work");
    // The stream inside the maze, path ids in order; every window's stream rows pursue one goal
    // (trip windows), some padded at rest past the arrival, some longer trips resampled to H.
    let got = python(
        "import duckdb,sys; c=duckdb.connect(); w=sys.argv[1]; \
         print(*c.execute(f\"select count(*), bool_and(x between 0.3 and 3.4 and y between 0.3 and 3.4), bool_and(abs(ux) <= 1 and abs(uy) <= 1) from read_parquet('{w}/simulate/umaze/stream.parquet')\").fetchone()); \
         print(c.execute(f\"select count(*) from (select step, path, lag(path) over (order by step) as prev from read_parquet('{w}/simulate/umaze/stream.parquet')) where path < prev\").fetchone()[0]); \
         print(*c.execute(f\"select count(*), bool_and(stream_rows >= 1), bool_or(stream_rows < horizon) and bool_or(stream_rows > horizon), bool_and(goals = 1) from (select w.start_step, w.stream_rows, w.horizon, count(distinct (s.goal_x, s.goal_y)) as goals from read_parquet('{w}/window/umaze/*.parquet') w join read_parquet('{w}/simulate/umaze/stream.parquet') s on s.step between w.start_step and w.start_step + w.stream_rows - 1 group by all)\").fetchone())",
        &[s(&work)],
    );
    let lines: Vec<&str> = got.lines().collect();
    assert_eq!(lines[0], "30000 True True", "stream: {got}");
    assert_eq!(lines[1], "0", "path ids never decrease");
    assert!(
        lines[2].ends_with("True True True") && lines[2].split_whitespace().next().unwrap().parse::<u32>().unwrap() >= 100,
        "windows: {got}"
    );
    // Flat metric rows: planning's keys (maze, task, study, episodes), then the shared columns,
    // each described, with a unit per row; scores at N = 1 and N = T = 64.
    let m = python(
        "import pyarrow.parquet as pq,sys; t=pq.read_table(sys.argv[1]).to_pylist(); main=[r for r in t if r['study']=='main' and r['metric']=='score']; \
         print(sorted({r['model'] for r in main}), sorted({r['task'] for r in main}), sorted({r['sampling_steps'] for r in main if r['model']=='tcfm'}), {r['maze'] for r in t}, len(main), all(r['episodes']==4 for r in main)); \
         w=[r for r in t if r['metric'] in ('through_wall_share','in_wall_step_share')]; print(len(w), sorted({r['model'] for r in w}), all(0 <= r['value'] <= 1 for r in w)); \
         s=pq.read_schema(sys.argv[1]); print(s.names[:5], all((f.metadata or {}).get(b'description') for f in s), sorted({(r['metric'], r['unit']) for r in t if r['metric'] in ('score','seconds_per_plan','through_wall_share')}))",
        &[s(&work.join("evaluate/metrics.parquet"))],
    );
    // Beside each planner's score, the share of its plans that pass through a wall.
    assert_eq!(
        m,
        "['ddpm', 'ddpm+replanning', 'expert', 'retrieval', 'tcfm', 'tcfm+replanning'] ['multi', 'single'] [1, 64] {'umaze'} 16 True\n20 ['ddpm', 'retrieval', 'tcfm'] True\n\
         ['maze', 'task', 'study', 'episodes', 'model'] True [('score', 'normalised_score'), ('seconds_per_plan', 's'), ('through_wall_share', 'share')]",
        "metrics: {m}"
    );
    // One row per main-study episode: its distance through the maze, score and arrival, which
    // average to the metric rows' scores.
    let e = python(
        "import duckdb,sys; c=duckdb.connect(); e,m=sys.argv[1:]; \
         print(*c.execute(f\"select count(*), min(maze_moves) >= 0 and max(maze_moves) <= 6, bool_and((plan_steps_in_wall is null) = (model = 'expert' or model like '%+replanning')), bool_and(steps_to_goal is not null or score < 0), count(distinct episode) from read_parquet('{e}')\").fetchone()); \
         print(c.execute(f\"select count(*) from (select task, model, sampling_steps, avg(score) s from read_parquet('{e}') group by all) a join read_parquet('{m}') b using (task, model, sampling_steps) where b.metric = 'score' and b.study = 'main' and abs(a.s - b.value) < 1e-9\").fetchone()[0])",
        &[s(&work.join("evaluate/episodes.parquet")), s(&work.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(e, "64 True True True 4\n16", "episodes: {e}");
    // The closed loop (our planners at N = 1, planned again every 50 steps): its change against
    // the same planner's open loop is the mean of the per-episode differences.
    let cl = python(
        "import duckdb,sys; c=duckdb.connect(); e,m=sys.argv[1:]; \
         print(*c.execute(f\"select count(*), bool_and(abs(a.d - b.value) < 1e-9) from (select v.task, v.model, avg(v.score - r.score) d from read_parquet('{e}') v join read_parquet('{e}') r on r.task = v.task and r.episode = v.episode and r.sampling_steps = 1 and r.model = replace(v.model, '+replanning', '') where v.model like '%+replanning' group by all) a join read_parquet('{m}') b using (task, model) where b.metric = 'score_change' and b.study = 'replanning'\").fetchone())",
        &[s(&work.join("evaluate/episodes.parquet")), s(&work.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(cl, "4 True", "closed-loop rows: {cl}");
    let md = fs::read_to_string(work.join("report/report.md")).unwrap();
    assert!(
        md.contains("## Table IV layout")
            && md.contains("| umaze | single |")
            && md.contains("expert score")
            && md.contains("Plans inside walls")
            && md.contains("| expert (same episodes) | retrieval |"),
        "{md}"
    );
    assert!(
        md.contains("## Score by the start's distance from the goal") && md.contains("| maze | task | moves | episodes | expert |"),
        "{md}"
    );
    assert!(
        md.contains("## Closed loop: one-step plans made again every 50 control steps\n\nThe tables above")
            && md.contains(" judged open loop only.\n\n| maze | task | T-CFM open loop | T-CFM closed loop |"),
        "the closed loop's section, its table a markdown table: {md}"
    );
    // The report says how training drew its times (the default moves half to the one-step start).
    assert!(
        md.contains("50 % of the training draws at the time a one-step plan starts from")
            && md.contains("pinned at the ends: the start observation at step 0 and [goal, 0, 0]"),
        "{md}"
    );
    let html = fs::read_to_string(work.join("report/report.html")).unwrap();
    assert!(html.matches("<svg").count() >= 3, "a chart and the maze pictures");
    // The pictures draw the retrieval baseline's plan beside the planners': it runs from the
    // start to the goal, and its executed path starts at the start too.
    let maps: serde_json::Value = serde_json::from_str(&fs::read_to_string(work.join("evaluate/maps.json")).unwrap()).unwrap();
    let maps = maps.as_array().unwrap();
    assert!(!maps.is_empty());
    for m in maps {
        let near =
            |p: &serde_json::Value, q: &serde_json::Value| (0..2).all(|d| (p[d].as_f64().unwrap() - q[d].as_f64().unwrap()).abs() < 1e-6);
        let r =
            m["plans"].as_array().unwrap().iter().find(|p| p[0] == "retrieval" && p[1] == 0).expect("a retrieval plan on every picture");
        let (plan, path) = (r[2].as_array().unwrap(), r[3].as_array().unwrap());
        assert!(near(&plan[0], &m["start"]) && near(plan.last().unwrap(), &m["goal"]) && near(&path[0], &m["start"]), "{r}");
    }
    assert!(html.contains(">retrieval<"), "the pictures' legend names retrieval");
    // A re-run skips every stage; a changed evaluation setting re-evaluates without retraining.
    let again = ok(&pipeline(&["run", "planning", "--config", s(&cfg)]));
    assert_eq!(again.matches("up to date, skipped").count(), 5, "{again}");
    // --reuse takes the stages up to train as they stand (an older binary's would do too).
    let reused = ok(&pipeline(&["run", "planning", "--config", s(&cfg), "--reuse", "train"]));
    assert_eq!((reused.matches("(reused: made").count(), reused.matches("up to date, skipped").count()), (3, 2), "{reused}");
    let bad = pipeline(&["run", "planning", "--config", s(&cfg), "--reuse", "fit"]);
    let why = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && why.contains("unknown stage \"fit\" for --reuse; stages: simulate, window, train"), "{why}");
    let text = fs::read_to_string(&cfg).unwrap().replace("episodes = 4\n", "episodes = 3\n");
    fs::write(&cfg, text).unwrap();
    let third = ok(&pipeline(&["run", "planning", "--config", s(&cfg), "--multi-task"]));
    assert!(third.lines().any(|l| l.starts_with("train:") && l.contains("skipped")), "evaluation settings must not retrain: {third}");
    assert!(
        third.lines().any(|l| l.starts_with("evaluate: umaze multi")) && !third.contains("evaluate: umaze single"),
        "--multi-task: {third}"
    );
    let bad = pipeline(&["run", "planning", "--config", s(&cfg), "--maze", "huge"]);
    let why = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && why.contains("unknown maze \"huge\"") && why.contains("`large`") && why.contains("`all`"), "{why}");

    // The published planners and the ablation on U-Maze: Diffuser's path windows are cut beside
    // the trip windows, every variant is planned on the main episodes, its change against its
    // family's published planner is the mean of the per-episode differences, and the report
    // judges the paper's claims.
    let text = fs::read_to_string(&cfg).unwrap() + "\n[ablation]\nmazes = [\"umaze\"]\n";
    fs::write(&cfg, text).unwrap();
    let fourth = ok(&pipeline(&["run", "planning", "--config", s(&cfg)]));
    assert!(fourth.contains("umaze_paths_train") && fourth.contains("ablation/ref+trip_windows"), "{fourth}");
    let paths = python(
        "import pyarrow.parquet as pq,sys; t=pq.read_table(sys.argv[1]).to_pylist(); print(len(t) > 0, all(r['stream_rows'] == r['horizon'] for r in t))",
        &[s(&work.join("window/umaze/paths/train.parquet"))],
    );
    assert_eq!(paths, "True True", "Diffuser's windows are H-step stretches: {paths}");
    let a = python(
        "import duckdb,sys; c=duckdb.connect(); e,m=sys.argv[1:]; \
         print(sorted({r[0] for r in c.execute(f\"select distinct model from read_parquet('{m}') where study = 'main' and metric = 'score'\").fetchall()})); \
         print(c.execute(f\"select count(*) from read_parquet('{m}') where study = 'steps_study' and metric = 'score' and model in ('tcfm_ref', 'diffuser_ref')\").fetchone()[0]); \
         print(*c.execute(f\"select count(*), bool_and(abs(a.d - b.value) < 1e-9) from (select v.task, v.model, v.sampling_steps, avg(v.score - r.score) d from read_parquet('{e}') v join read_parquet('{e}') r on r.task = v.task and r.episode = v.episode and r.sampling_steps = v.sampling_steps and r.model = (case when v.model like 'tcfm%' then 'tcfm_ref' else 'diffuser_ref' end) where v.model like '%+%' and v.model not like '%+replanning' group by all) a join read_parquet('{m}') b using (task, model, sampling_steps) where b.metric = 'score_change' and b.study = 'ablation'\").fetchone()); \
         print(c.execute(f\"select count(*) from read_parquet('{m}') where metric = 'score_vs_expert' and model = 'tcfm_ref' and value is not null\").fetchone()[0])",
        &[s(&work.join("evaluate/episodes.parquet")), s(&work.join("evaluate/metrics.parquet"))],
    );
    assert_eq!(
        a,
        "['ddpm', 'ddpm+replanning', 'diffuser_ref', 'diffuser_ref+context_channels', 'diffuser_ref+one_step_draws', 'diffuser_ref+trip_windows', 'expert', 'retrieval', 'tcfm', 'tcfm+replanning', 'tcfm_ref', 'tcfm_ref+context_channels', 'tcfm_ref+data_prediction', 'tcfm_ref+one_step_draws', 'tcfm_ref+trip_windows']\n4\n28 True\n4",
        "ablation rows: {a}"
    );
    let md = fs::read_to_string(work.join("report/report.md")).unwrap();
    for want in [
        "## The paper's claims, checked",
        "| Diffuser collapses at N = 1 and T-CFM does not",
        "| T-CFM at N = 1 matches Diffuser at N = T",
        "## The paper's Table IV beside ours",
        "| umaze | single | paper: Diffuser, T-CFM (N = 256) | 50.7 ± 6.7 | 106.7 ± 2.7 | 112.5 ± 11.2 | 122.1 ± 1.4 |",
        "## Ablation: the published planners",
        "| `tcfm_ref+data_prediction` | + data_prediction |",
    ] {
        assert!(md.contains(want), "the report lacks {want:?}: {md}");
    }
    // Each claim line ends with a verdict.
    let verdicts = md.lines().filter(|l| l.starts_with("| Diffuser collapses") || l.starts_with("| T-CFM at N = 1")).count();
    assert_eq!(verdicts, 4, "two claims on U-Maze, each task: {md}");
}

/// Every flag and argument of every command says what it is for in `--help`.
#[test]
fn every_flag_has_help_text() {
    let commands: &[&[&str]] = &[
        &["ingest", "dump"],
        &["ingest", "api"],
        &["run"],
        &["evaluate"],
        &["predict"],
        &["query"],
        &["list"],
        &["bench", "etl"],
        &["bench", "models"],
        &["bench", "tracking"],
    ];
    for cmd in commands {
        let help = ok(&pipeline(&[&cmd[..], &["--help"]].concat()));
        // An entry without help is a line holding only the flag (and its value name) that the
        // next line does not describe either (clap's long form puts the text on the next line).
        let is_flag = |l: &str| {
            let t = l.trim();
            (t.starts_with('-') || t.starts_with('<') || t.starts_with('['))
                && t.split_whitespace().all(|w| w.starts_with('-') || w.starts_with('<') || w.starts_with('[') || w.ends_with(','))
        };
        let lines: Vec<&str> = help.lines().collect();
        let bare: Vec<&str> = lines
            .iter()
            .enumerate()
            .filter(|(i, l)| is_flag(l) && lines.get(i + 1).is_none_or(|n| n.trim().is_empty() || is_flag(n)))
            .map(|(_, l)| *l)
            .collect();
        assert!(bare.is_empty(), "`pipeline {}` has flags without help: {bare:?}\n{help}", cmd.join(" "));
    }
}

/// A tiny forecast run for the serve tests: 2-min histories and futures (4 points at 30 s), so
/// that the 5 minutes of recorded API snapshots give full histories and observed futures.
fn tiny_short_run(d: &Path) -> PathBuf {
    let work = d.join("short");
    let cfg = d.join("short.toml");
    fs::write(&cfg, format!("[window]\nhistory = 4\nfuture = 4\n{TINY_MODELS}")).unwrap();
    ok(&pipeline(&[
        "run",
        "forecast",
        "--config",
        s(&cfg),
        "--input",
        s(&shared().join("savan")),
        "--workdir",
        s(&work),
        "--until",
        "train",
    ]));
    work
}

/// A `pipeline serve` child; killed when dropped.
struct Server {
    child: std::process::Child,
    addr: String,
}

impl Server {
    fn start(args: &[&str], env: &[(&str, &str)]) -> Self {
        let mut child = Command::new(exe())
            .arg("--no-progress")
            .arg("serve")
            .args(args)
            .args(["--listen", "127.0.0.1:0"])
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
        let addr =
            line.split("http://").nth(1).and_then(|r| r.split('/').next()).unwrap_or_else(|| panic!("no address in {line:?}")).to_string();
        Self { child, addr }
    }
    fn get(&self, path: &str) -> (u16, String) {
        let r = reqwest::blocking::get(format!("http://{}{path}", self.addr)).unwrap();
        (r.status().as_u16(), r.text().unwrap())
    }
    fn json(&self, path: &str) -> serde_json::Value {
        serde_json::from_str(&self.get(path).1).unwrap()
    }
    fn wait_for(&self, what: &str, timeout: Duration, f: impl Fn(&Self) -> bool) {
        let t0 = Instant::now();
        while !f(self) {
            assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Server {
    /// Kills the server (as a crash would) and returns what it logged.
    fn kill(mut self) -> String {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let mut err = String::new();
        std::io::Read::read_to_string(&mut self.child.stderr.take().unwrap(), &mut err).unwrap();
        err
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("tcfm_serve_{name} ")))
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
        .parse()
        .unwrap()
}

/// `serve --replay` of the recorded API snapshots with one corrupt snapshot among them: every
/// aircraft with a full history is forecast (K samples per aircraft, the bands ordered, the
/// GeoJSON valid), the corrupt one is counted and skipped, the forecast store is read back by
/// DuckDB, and `pipeline verify` gives exactly the errors that DuckDB computes against the
/// batch pipeline's own resampled positions of the same recording.
#[test]
fn serve_replays_snapshots_and_verify_scores_them_as_the_batch_pipeline_would() {
    let d = tmp();
    let work = tiny_short_run(d.path());
    let replay = d.path().join("replay");
    fs::create_dir_all(&replay).unwrap();
    for e in fs::read_dir(shared().join("api")).unwrap() {
        let p = e.unwrap().path();
        fs::copy(&p, replay.join(p.file_name().unwrap())).unwrap();
    }
    let good = fs::read(replay.join("states_all_1633608701.json")).unwrap();
    fs::write(replay.join("states_all_1633608701.json"), &good[..good.len() / 2]).unwrap();
    let fs_dir = d.path().join("forecasts");
    // A live server over the replay: the GeoJSON and the metrics as a client sees them.
    {
        let srv = Server::start(&["--model", s(&work), "--replay", s(&replay), "--speed", "0", "--k", "6"], &[]);
        srv.wait_for("the replay's end", Duration::from_secs(60), |s| s.json("/healthz")["replay_done"] == true);
        let fc = srv.json("/api/forecasts");
        assert_eq!(fc["type"], "FeatureCollection");
        assert_eq!(fc["stale"], false, "a finished replay is not a failing source");
        let feats = fc["features"].as_array().unwrap();
        let of = |k: &str| feats.iter().filter(|f| f["properties"]["kind"] == k).collect::<Vec<_>>();
        let (aircraft, fans, means, bands) = (of("aircraft"), of("samples"), of("mean"), of("band_80"));
        let forecast: Vec<_> = aircraft.iter().filter(|a| a["properties"]["forecast"] == true).collect();
        assert!(forecast.len() >= 5 && aircraft.len() > forecast.len(), "{} aircraft, {} forecast", aircraft.len(), forecast.len());
        assert_eq!((fans.len(), means.len(), bands.len()), (forecast.len(), forecast.len(), forecast.len()));
        for f in &fans {
            let lines = f["geometry"]["coordinates"].as_array().unwrap();
            assert_eq!(lines.len(), 6, "K = 6 samples");
            assert!(lines.iter().all(|l| l.as_array().unwrap().len() == 5), "the last history point and 4 future steps");
        }
        for m in &means {
            for st in m["properties"]["steps"].as_array().unwrap() {
                for feat in ["lon", "lat", "alt_m"] {
                    let b = |l: &str, i: usize| st[l][feat][i].as_f64().unwrap();
                    assert!(
                        b("band_95", 0) <= b("band_80", 0)
                            && b("band_80", 0) <= b("band_50", 0)
                            && b("band_50", 1) <= b("band_80", 1)
                            && b("band_80", 1) <= b("band_95", 1)
                    );
                }
            }
        }
        for a in &aircraft {
            let c = a["geometry"]["coordinates"].as_array().unwrap();
            assert!((1.0..5.0).contains(&c[0].as_f64().unwrap()) && (47.5..50.0).contains(&c[1].as_f64().unwrap()), "around Paris: {c:?}");
        }
        let light = srv.json("/api/forecasts?fans=false");
        assert!(light["features"].as_array().unwrap().iter().all(|f| f["properties"]["kind"] != "samples"));
        let m = srv.get("/metrics").1;
        assert_eq!(metric(&m, "bad_snapshots_total"), 1.0, "{m}");
        assert_eq!(metric(&m, "snapshots_total"), 29.0);
        assert!(metric(&m, "forecasts_total") >= forecast.len() as f64 && metric(&m, "cycles_total") >= 10.0, "{m}");
        assert_eq!(srv.get("/healthz").0, 200);
        assert!(srv.get("/").1.contains("<svg id=\"map\""));
    }
    // The same replay into a forecast store.
    let out = ok(&pipeline(&[
        "serve",
        "--model",
        s(&work),
        "--replay",
        s(&replay),
        "--speed",
        "0",
        "--k",
        "6",
        "--once",
        "--out",
        s(&fs_dir),
        "--listen",
        "127.0.0.1:0",
    ]));
    assert!(out.contains("replay done: 29 snapshots (1 unreadable"), "{out}");
    let counts = python(
        "import duckdb,sys; r=duckdb.sql(f\"select count(distinct icao24), count(distinct sample), max(offset_s), count(distinct cycle_time), min(time - issue_time) from read_parquet('{sys.argv[1]}/**/*.parquet', hive_partitioning=true)\").fetchall()[0]; print(*r)",
        &[s(&fs_dir)],
    );
    let v: Vec<&str> = counts.split_whitespace().collect();
    assert!(v[0].parse::<u32>().unwrap() >= 5 && v[1] == "6" && v[2] == "120", "{counts}");
    // A history that gained no grid point keeps its forecast: each (aircraft, issue time) is
    // drawn by one cycle only, though cycles come every 10 s and grid points every 30 s.
    let redrawn = python(
        "import duckdb,sys; print(duckdb.sql(f\"select count(*) from (select icao24, issue_time from read_parquet('{sys.argv[1]}/**/*.parquet', hive_partitioning=true) group by all having count(distinct cycle_time) > 1)\").fetchall()[0][0])",
        &[s(&fs_dir)],
    );
    assert_eq!(redrawn, "0");
    // verify, and the same errors from DuckDB over the batch pipeline's resampled flights.
    let scored_at_first = |out: &str| -> u64 {
        // "scored …: N at 0 min, M at 2 min": forecasts observed at the first step.
        out.split("scored (observed at every step up to the horizon): ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap()
    };
    let v_out = pipeline(&["verify", "--forecasts", s(&fs_dir), "--store", s(&replay)]);
    let every = scored_at_first(&ok(&v_out));
    assert!(
        String::from_utf8_lossy(&v_out.stderr).contains("skipping")
            && String::from_utf8_lossy(&v_out.stderr).contains("states_all_1633608701.json")
    );
    let verified = ok(&pipeline(&[
        "verify",
        "--forecasts",
        s(&fs_dir),
        "--store",
        s(&replay),
        "--whole-future",
        "--out",
        s(&d.path().join("v.parquet")),
    ]));
    let scored = scored_at_first(&verified);
    assert!(scored >= 20 && every > scored, "every observed first step ({every}) counts, not only whole windows ({scored}): {verified}");
    let batch = d.path().join("batch");
    let cfg = d.path().join("short.toml");
    let run = pipeline(&["run", "forecast", "--config", s(&cfg), "--input", s(&replay), "--workdir", s(&batch), "--until", "resample"]);
    assert_eq!(run.status.code(), Some(2), "done, the corrupt snapshot skipped: {}", String::from_utf8_lossy(&run.stderr));
    let duck = python(
        r#"
import duckdb, sys
fs, batch, v = sys.argv[1:4]
truth = f"""select split_part(flight_id, '_', 1) icao24, time, lon, lat, alt_m from read_parquet('{batch}/resample/points.parquet') where source_gap_s <= 120"""
q = f"""
with f as (select * from read_parquet('{fs}/**/*.parquet', hive_partitioning=true)),
m as (select cycle_time, icao24, issue_time, offset_s, time, avg(lon) lon, avg(lat) lat, avg(alt_m) alt_m from f group by all),
j as (select m.*, t.lon tlon, t.lat tlat, t.alt_m talt from m join ({truth}) t using (icao24, time)),
whole as (select cycle_time, icao24, issue_time from j group by all having count(*) = 4)
select count(*), avg(abs(lon - tlon)), avg(abs(lat - tlat)) from j join whole using (cycle_time, icao24, issue_time) where offset_s = 30
"""
n, lon, lat = duckdb.sql(q).fetchall()[0]
ours = dict(((r[0], r[1]), r[2]) for r in duckdb.sql(f"select feature, aggregate, value from read_parquet('{v}') where metric = 'mae' and horizon_min = 0").fetchall())
print(n, lon, lat, ours[('lon', 'mean_of_k')], ours[('lat', 'mean_of_k')])
"#,
        &[s(&fs_dir), s(&batch), s(&d.path().join("v.parquet"))],
    );
    let x: Vec<f64> = duck.split_whitespace().map(|t| t.parse().unwrap()).collect();
    assert_eq!(x[0] as u64, scored, "the batch grid's whole windows, as DuckDB finds them: {duck}");
    assert!((x[1] - x[3]).abs() < 1e-12 && (x[2] - x[4]).abs() < 1e-12, "verify's mean-of-K MAE at the first step equals DuckDB's: {duck}");
}

/// `serve --api` against a local OpenSky server that fails: while polls fail (5xx past the
/// retries) `/healthz` says degraded and the GeoJSON keeps the last forecasts marked stale, a 429
/// is waited out, nothing crashes; killed and restarted, the server stores what it had spooled,
/// resumes its tracks from the raw store and shows its last cycle from the forecast store.
#[test]
fn serve_api_degrades_on_faults_and_resumes_after_a_kill() {
    let d = tmp();
    let work = tiny_short_run(d.path());
    let mut faults = vec!["ok"; 14];
    faults.extend(["500"; 6]);
    faults.push("429");
    let (url, state) = serve(faults, false);
    let (raw, fs_dir) = (d.path().join("raw"), d.path().join("forecasts"));
    let args = [
        "--model",
        s(&work),
        "--api",
        "--store",
        s(&raw),
        "--out",
        s(&fs_dir),
        "--api-url",
        &format!("{url}/api"),
        "--token-url",
        &format!("{url}/token"),
        "--every",
        "1",
        "--max-retries",
        "1",
        "--backoff-ms",
        "50",
        "--timeout",
        "2",
        "--k",
        "4",
    ]
    .map(String::from);
    let args: Vec<&str> = args.iter().map(|a| a.as_str()).collect();
    let srv = Server::start(&args, &[]);
    let forecasts = |s: &Server| metric(&s.get("/metrics").1, "forecasts_total");
    srv.wait_for("forecasts", Duration::from_secs(40), |s| forecasts(s) > 0.0 && s.get("/healthz").0 == 200);
    srv.wait_for("degraded", Duration::from_secs(40), |s| s.get("/healthz").0 == 503);
    let h = srv.json("/healthz");
    assert_eq!(h["status"], "degraded");
    assert!(h["reason"].as_str().unwrap().contains("source failing"), "{h}");
    let fc = srv.json("/api/forecasts");
    assert_eq!(fc["stale"], true);
    assert!(fc["features"].as_array().unwrap().iter().any(|f| f["properties"]["kind"] == "samples"), "the last forecasts stay on the page");
    assert!(metric(&srv.get("/metrics").1, "degraded") == 1.0 && metric(&srv.get("/metrics").1, "source_errors_total") >= 1.0);
    srv.wait_for("recovery after the 429", Duration::from_secs(40), |s| s.get("/healthz").0 == 200);
    let before = forecasts(&srv);
    srv.wait_for("forecasts again", Duration::from_secs(20), |s| forecasts(s) > before);
    assert_eq!(srv.json("/api/forecasts")["stale"], false);
    let log = srv.kill();
    assert!(log.contains("rate limited (429)"), "{log}");
    // Restarted: the spooled snapshots go into the store, the tracks resume from it.
    let served_before = state.lock().unwrap().next;
    let srv = Server::start(&args, &[]);
    let first = srv.json("/api/forecasts");
    assert!(
        first["published"].as_u64().unwrap() >= 1 && !first["features"].as_array().unwrap().is_empty(),
        "the last cycle is shown at once"
    );
    srv.wait_for("a new cycle", Duration::from_secs(20), |s| metric(&s.get("/metrics").1, "cycles_total") >= 1.0);
    let log = srv.kill();
    let resumed = log.lines().find(|l| l.contains("resumed")).unwrap_or_else(|| panic!("{log}"));
    assert!(!resumed.contains("resumed 0 aircraft"), "{resumed}");
    // Every snapshot served before the kill is in the store once.
    let (rows, unique) = store_counts(&raw);
    assert_eq!(rows, unique);
    let mut keys = HashSet::new();
    for snap in &snapshots()[..served_before] {
        let v: serde_json::Value = serde_json::from_slice(snap).unwrap();
        for st in v["states"].as_array().unwrap() {
            keys.insert((st[0].as_str().unwrap().to_string(), v["time"].as_i64().unwrap()));
        }
    }
    assert!(rows >= keys.len() as u64, "{rows} stored rows, {} served before the kill", keys.len());
}
