//! `pipeline query "SQL"`: polars SQL over a workdir's parquet artefacts and the raw store.
//!
//! Every table is a lazy scan, so a query reads only the columns and row groups it needs and
//! the store's Hive partitions (`year=`, `month=`, `day=`, `hour=`) are pruned by a `where` on them. Nothing here
//! names a domain: the tables are whatever parquet files the workdir's stages wrote.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use polars::prelude::*;
use polars::sql::SQLContext;

/// What `--out` writes, by the file's extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutFormat {
    Csv,
    Parquet,
}

impl OutFormat {
    pub fn of(path: &Path) -> Result<Self> {
        match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("csv") => Ok(Self::Csv),
            Some("parquet") => Ok(Self::Parquet),
            _ => bail!("--out {}: the file must end in .csv or .parquet", path.display()),
        }
    }
}

/// One queryable table: its name and what it scans.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub name: String,
    pub source: Source,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    File(PathBuf),
    /// A Hive-partitioned folder (the raw store), scanned with its `key=value` columns.
    Hive(PathBuf),
    /// A partition-wise stage's output folder (`clean/states/epoch_hour=H/…`), scanned with its
    /// integer `epoch_hour` column.
    Parts(PathBuf),
    /// Window splits read as one table, each file's stem as column `split` where it has none.
    Splits(Vec<PathBuf>),
}

impl Source {
    pub fn describe(&self) -> String {
        match self {
            Source::File(f) => f.display().to_string(),
            Source::Hive(root) => format!("{}/{}/**/*.parquet (Hive partitions)", root.display(), crate::opensky::store::STATES),
            Source::Parts(root) => format!("{}/**/*.parquet (Hive partitions)", root.display()),
            Source::Splits(fs) => fs.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(" + "),
        }
    }
}

/// Parquet files under `dir` (sorted), skipping hidden and `_`-prefixed entries (the store's
/// `_manifest/`, stage records, temp files) and the folders in `skip`.
fn parquet_files(dir: &Path, skip: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).with_context(|| format!("listing {}", d.display()))?;
        for e in entries {
            let e = e?;
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') || name.starts_with('_') {
                continue;
            }
            let p = e.path();
            // file_type does not follow symlinks: a link cycle cannot loop the walk.
            let ft = e.file_type()?;
            if ft.is_dir() {
                if !skip.iter().any(|s| s == &p) {
                    stack.push(p);
                }
            } else if ft.is_file() && name.ends_with(".parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The folder above a file's `epoch_hour=` partition folder, if it lies in one.
fn part_root(f: &Path) -> Option<PathBuf> {
    f.ancestors()
        .find(|a| a.file_name().is_some_and(|n| n.to_string_lossy().starts_with("epoch_hour=")))
        .and_then(|a| a.parent())
        .map(Path::to_path_buf)
}

fn table_name(rel: &Path) -> String {
    let s = rel.with_extension("").to_string_lossy().into_owned();
    s.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '_' }).collect()
}

/// The tables of a workdir and a store. Each artefact is a table named by its path
/// (`resample/points.parquet` → `resample_points`) and by its file name alone, which names
/// the latest stage's file where several stages wrote one (`points` = resample's, `metrics` =
/// report's copy of evaluate's); `windows` is every split under `window/` together; `store`
/// is the raw store. `stage_order` is the pipeline's stage list.
/// The tables of a store (`store`) and of a workdir; either alone will do.
pub fn tables(w: Option<&Path>, store: Option<&Path>, stage_order: &[&str]) -> Result<Vec<Table>> {
    let mut out = Vec::new();
    if let Some(s) = store {
        if !s.is_dir() {
            bail!("--store {}: no such folder", s.display());
        }
        if parquet_files(&s.join(crate::opensky::store::STATES), &[])?.is_empty() {
            let legacy = if s.read_dir()?.flatten().any(|e| e.file_name().to_string_lossy().starts_with("date=")) {
                " (a store of the layout before states/: any `pipeline ingest` into it moves its hours there)"
            } else {
                " (is it a store written by `pipeline ingest`?)"
            };
            bail!("--store {}: no parquet files under {}/{legacy}", s.display(), crate::opensky::store::STATES);
        }
        out.push(Table { name: "store".into(), source: Source::Hive(s.to_path_buf()) });
    }
    if let Some(w) = w {
        workdir_tables(w, store, stage_order, &mut out)?;
    }
    if out.is_empty() {
        bail!(
            "no tables{}: give --workdir (a pipeline's work folder) or --store",
            w.map(|w| format!(" under {}", w.display())).unwrap_or_default()
        );
    }
    Ok(out)
}

/// A workdir's tables: every parquet artefact by its path and by its file name, `windows`.
fn workdir_tables(w: &Path, store: Option<&Path>, stage_order: &[&str], out: &mut Vec<Table>) -> Result<()> {
    if !w.is_dir() {
        bail!("--workdir {}: no such folder", w.display());
    }
    let skip: Vec<PathBuf> = store.map(|s| s.to_path_buf()).into_iter().chain([w.join("store")]).collect();
    // The files of a partition-wise stage's folder are one table, named after the folder.
    let mut units: Vec<(PathBuf, Source)> = Vec::new();
    for f in parquet_files(w, &skip)? {
        match part_root(&f) {
            Some(r) if units.iter().any(|(p, _)| p == &r) => {}
            Some(r) => units.push((r.clone(), Source::Parts(r))),
            None => units.push((f.clone(), Source::File(f))),
        }
    }
    // A file name held by several stages names the latest stage's file (stage order as given;
    // unknown folders after the known ones): resample's points, not segment's.
    let rank = |f: &PathBuf| {
        let top = f
            .strip_prefix(w)
            .ok()
            .and_then(|r| r.components().next())
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .unwrap_or_default();
        stage_order.iter().position(|s| *s == top).unwrap_or(stage_order.len())
    };
    // Several files of one name in the latest stage (window/<maze>/train) leave the name out:
    // it would silently mean one of them.
    let mut latest: BTreeMap<String, (usize, Vec<&Source>)> = BTreeMap::new();
    let mut windows = Vec::new();
    for (f, src) in &units {
        let rel = f.strip_prefix(w).unwrap_or(f);
        out.push(Table { name: table_name(rel), source: src.clone() });
        let stem = table_name(Path::new(f.file_name().unwrap_or_default()));
        if rel.starts_with("window") && matches!(stem.as_str(), "train" | "val" | "test") && matches!(src, Source::File(_)) {
            windows.push(f.clone());
        }
        let r = rank(f);
        let e = latest.entry(stem).or_insert((r, Vec::new()));
        match r.cmp(&e.0) {
            std::cmp::Ordering::Greater => *e = (r, vec![src]),
            std::cmp::Ordering::Equal => e.1.push(src),
            std::cmp::Ordering::Less => {}
        }
    }
    let mut taken: Vec<String> = out.iter().map(|t| t.name.clone()).collect();
    taken.push("windows".into());
    for (stem, (_, fs)) in latest {
        if let ([src], false) = (fs.as_slice(), taken.contains(&stem)) {
            out.push(Table { name: stem, source: (*src).clone() });
        }
    }
    if !windows.is_empty() {
        out.push(Table { name: "windows".into(), source: Source::Splits(windows) });
    }
    Ok(())
}

fn scan(path: &Path, args: ScanArgsParquet) -> Result<LazyFrame> {
    let p = path.to_str().with_context(|| format!("{}: the path is not UTF-8", path.display()))?;
    LazyFrame::scan_parquet(PlRefPath::from(p), args).map_err(|e| anyhow::anyhow!("scanning {}: {e}", path.display()))
}

fn frame(source: &Source) -> Result<LazyFrame> {
    match source {
        Source::File(f) => scan(f, ScanArgsParquet::default()),
        Source::Parts(root) => {
            let hive_options = HiveOptions { enabled: Some(true), ..HiveOptions::new_enabled() };
            scan(&root.join("**/*.parquet"), ScanArgsParquet { hive_options, ..Default::default() })
        }
        Source::Hive(root) => {
            // The store's `states/` folder: integer partition keys (year, month, day, hour), read
            // as DuckDB and pyarrow read them; the manifest and the lock beside it are not data.
            let hive_options = HiveOptions { enabled: Some(true), try_parse_dates: true, ..HiveOptions::new_enabled() };
            scan(&root.join(crate::opensky::store::STATES).join("**/*.parquet"), ScanArgsParquet { hive_options, ..Default::default() })
        }
        Source::Splits(files) => {
            let mut parts = Vec::new();
            for f in files {
                let lf = scan(f, ScanArgsParquet::default())?;
                let schema = lf.clone().collect_schema().map_err(|e| anyhow::anyhow!("reading the schema of {}: {e}", f.display()))?;
                let split = f.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
                parts.push(if schema.contains("split") { lf } else { lf.with_column(lit(split).alias("split")) });
            }
            Ok(concat_lf_diagonal(parts, UnionArgs::default())?)
        }
    }
}

/// Runs `sql` over the tables; the error names the tables there are when the query fails.
pub fn run(tables: &[Table], sql: &str) -> Result<DataFrame> {
    let mut ctx = SQLContext::new();
    for t in tables {
        ctx.register(&t.name, frame(&t.source)?);
    }
    let names: Vec<&str> = tables.iter().map(|t| t.name.as_str()).collect();
    let lf = ctx.execute(sql).map_err(|e| anyhow::anyhow!("{e} (tables: {})", names.join(", ")))?;
    lf.collect().map_err(|e| anyhow::anyhow!("running the query: {e} (tables: {})", names.join(", ")))
}

/// Writes the result atomically (a temp file renamed into place): a failed write leaves what
/// was at `path` before.
pub fn write(df: &mut DataFrame, path: &Path) -> Result<()> {
    let format = OutFormat::of(path)?;
    crate::engine::util::write_atomic(path, |f| {
        match format {
            OutFormat::Csv => CsvWriter::new(f).include_header(true).finish(df)?,
            OutFormat::Parquet => {
                ParquetWriter::new(f).with_compression(ParquetCompression::Zstd(None)).finish(df)?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(ts: &[Table]) -> Vec<&str> {
        ts.iter().map(|t| t.name.as_str()).collect()
    }

    #[test]
    fn a_name_two_stages_wrote_is_the_later_ones_and_one_several_files_share_is_left_out() {
        let d = tempfile::tempdir().unwrap();
        for f in [
            "segment/points/epoch_hour=7/part.parquet",
            "segment/points/epoch_hour=8/part.parquet",
            "resample/points.parquet",
            "window/umaze/train.parquet",
            "window/large/train.parquet",
            "evaluate/metrics.parquet",
            "evaluate/_stage.parquet",
            "evaluate/.x.parquet.tmp-1",
        ] {
            let p = d.path().join(f);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, b"").unwrap();
        }
        let ts = tables(Some(d.path()), None, &["segment", "resample", "window", "evaluate"]).unwrap();
        let n = names(&ts);
        let points = ts.iter().find(|t| t.name == "points").unwrap();
        assert_eq!(points.source, Source::File(d.path().join("resample/points.parquet")));
        assert!(!n.contains(&"train"), "train would mean one maze's windows: {n:?}");
        let seg = ts.iter().find(|t| t.name == "segment_points").unwrap();
        assert_eq!(seg.source, Source::Parts(d.path().join("segment/points")), "one table for the parts");
        for want in ["segment_points", "resample_points", "window_umaze_train", "window_large_train", "metrics", "windows"] {
            assert!(n.contains(&want), "{want} missing: {n:?}");
        }
        assert!(!n.iter().any(|t| t.contains("stage") || t.contains("tmp")), "{n:?}");
        let windows = ts.iter().find(|t| t.name == "windows").unwrap();
        assert!(matches!(&windows.source, Source::Splits(fs) if fs.len() == 2));
        assert!(tables(Some(&d.path().join("none")), None, &[]).is_err());
    }
}
