//! The raw store: typed OpenSky state vectors as Hive-partitioned parquet.
//!
//! ```text
//! <store>/states/year=Y/month=M/day=D/hour=H/part-<batch>.parquet
//!                                                        rows of that UTC hour, sorted by (icao24, time)
//! <store>/_manifest/<sha256>.json                        one per ingested source, written last
//! <store>/_rejects/<batch>.csv                           malformed rows with file, line and reason
//! <store>/_spool/*.json                                  REST snapshots fetched but not yet ingested
//! <store>/.lock                                          held (flock) by the one job writing the store
//! ```
//!
//! The partition keys are unpadded integers, so that DuckDB, pyarrow and polars all read them as
//! integers (DuckDB reads `hour=07` as text, pyarrow a date as text), and `states/` holds parquet
//! only, so that a reader may scan that folder as it is (polars refuses a folder with other
//! files). Stores written before this layout (`<store>/date=YYYY-MM-DD/hour=HH/`) stay readable;
//! the next job that writes the store moves their hours into `states/` ([`Store::migrate_legacy`]).
//!
//! Crash safety: every file is written to a temp name and renamed. A source's manifest entry is
//! written only after its parts, and part names derive from the source's content hash, so a
//! re-run after a kill rewrites the same part instead of adding a second copy. Rows are unique on
//! (icao24, time): a batch skips keys already present in other parts of the same hour.

use std::collections::{HashMap, HashSet};
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, Context, Result};
use arrow_array::{Array, Int64Array, StringArray};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::engine::parquet::{write_parquet_batches_atomic, Codec};
use crate::engine::util;
use crate::opensky::record::{batch_to_rows, parse_icao, rows_to_batch, StateRow};
use crate::opensky::source::{read_source, Reject, SourceKind};

pub struct Store {
    pub root: PathBuf,
    partition_locks: Mutex<HashMap<PathBuf, Arc<Mutex<()>>>>,
}

/// Exclusive right to write a store; released when dropped or when the process dies (flock).
pub struct StoreLock {
    _file: File,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ManifestEntry {
    pub sha256: String,
    pub source: String,
    pub kind: SourceKind,
    pub bytes: u64,
    pub batch: String,
    pub rows_read: u64,
    pub rows_stored: u64,
    pub duplicates: u64,
    pub rejects: u64,
    pub partitions: Vec<String>,
    pub ingested_at: String,
}

#[derive(Debug, Default, Clone, Serialize)]
pub struct IngestSummary {
    pub files_seen: usize,
    pub files_ingested: usize,
    pub files_already_stored: usize,
    pub files_failed: Vec<(String, String)>,
    pub rows_read: u64,
    pub rows_stored: u64,
    pub duplicates: u64,
    pub rejects: u64,
    pub rejects_by_reason: std::collections::BTreeMap<String, u64>,
}

impl IngestSummary {
    pub fn merge(&mut self, o: IngestSummary) {
        self.files_seen += o.files_seen;
        self.files_ingested += o.files_ingested;
        self.files_already_stored += o.files_already_stored;
        self.files_failed.extend(o.files_failed);
        self.rows_read += o.rows_read;
        self.rows_stored += o.rows_stored;
        self.duplicates += o.duplicates;
        self.rejects += o.rejects;
        for (k, v) in o.rejects_by_reason {
            *self.rejects_by_reason.entry(k).or_default() += v;
        }
    }

    /// Counts inputs skipped before reading (named like inputs but not regular files) as seen
    /// and failed, as a file that fails to read is.
    pub fn add_skipped(&mut self, skipped: Vec<(String, String)>) {
        self.files_seen += skipped.len();
        self.files_failed.extend(skipped);
    }

    pub fn line(&self) -> String {
        let mut s = format!(
            "ingest: {} files ({} new, {} already stored, {} failed), {} rows read, {} stored, {} duplicates, {} rejected",
            self.files_seen,
            self.files_ingested,
            self.files_already_stored,
            self.files_failed.len(),
            self.rows_read,
            self.rows_stored,
            self.duplicates,
            self.rejects
        );
        if !self.rejects_by_reason.is_empty() {
            let parts: Vec<String> = self.rejects_by_reason.iter().map(|(k, v)| format!("{k}: {v}")).collect();
            s.push_str(&format!(" ({})", parts.join(", ")));
        }
        s
    }
}

/// One source's rows, parsed and ready to commit.
pub struct ParsedSource {
    pub sha256: String,
    pub source: String,
    pub kind: SourceKind,
    pub bytes: u64,
    pub rows: Vec<StateRow>,
    pub rejects: Vec<Reject>,
}

/// A UTC hour partition of the store.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Partition {
    pub hour: i64,
    pub dir: PathBuf,
}

/// The reason of a reject without its details (the invalid value), for per-reason counts.
pub fn reason_class(reason: &str) -> String {
    match reason.find(':') {
        Some(i) => reason[..i].to_string(),
        None => reason.split(',').next().unwrap_or(reason).to_string(),
    }
}

/// The folder under the store root that holds the state vectors (parquet only).
pub const STATES: &str = "states";

/// The folder of one UTC hour (hours since the epoch), relative to the store root.
pub fn partition_rel(hour: i64) -> String {
    use chrono::{Datelike, Timelike};
    let dt = chrono::DateTime::from_timestamp(hour * 3600, 0).unwrap_or_default();
    format!("{STATES}/year={}/month={}/day={}/hour={}", dt.year(), dt.month(), dt.day(), dt.hour())
}

/// The integer after `key=` in a partition folder's name.
fn key_value(dir: &Path, key: &str) -> Result<i64> {
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    name.strip_prefix(key)
        .and_then(|v| v.strip_prefix('='))
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| anyhow!("bad partition folder {}: expected {key}=<integer>", dir.display()))
}

/// Hours since the epoch of a UTC date and hour; None for a date that does not exist.
fn epoch_hour(year: i64, month: i64, day: i64, hour: i64) -> Option<i64> {
    let d = chrono::NaiveDate::from_ymd_opt(i32::try_from(year).ok()?, u32::try_from(month).ok()?, u32::try_from(day).ok()?)?;
    (0..24).contains(&hour).then(|| d.and_hms_opt(0, 0, 0).unwrap_or_default().and_utc().timestamp() / 3600 + hour)
}

impl Store {
    pub fn open(root: &Path) -> Result<Self> {
        fs::create_dir_all(root).with_context(|| format!("creating store {}", root.display()))?;
        Ok(Self { root: root.to_path_buf(), partition_locks: Mutex::new(HashMap::new()) })
    }

    /// Whether `root` is a raw store (it has a manifest), not a folder of OpenSky files.
    pub fn holds(root: &Path) -> bool {
        root.join("_manifest").is_dir()
    }

    /// Opens a store that must already exist (for readers).
    pub fn open_existing(root: &Path) -> Result<Self> {
        anyhow::ensure!(root.is_dir(), "store {} does not exist", root.display());
        Self::open(root)
    }

    pub fn lock(&self) -> Result<StoreLock> {
        let path = self.root.join(".lock");
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                return Err(anyhow!("store {} is being written by another job (lock {} is held)", self.root.display(), path.display()))
            }
            Err(fs::TryLockError::Error(e)) => return Err(anyhow!(e).context(format!("locking {}", path.display()))),
        }
        // Leftovers of a killed writer can only be ours to clean once we hold the lock.
        let removed = util::remove_stale_temps(&self.root)?;
        if removed > 0 {
            tracing::info!("removed {removed} temp files left by an interrupted run");
        }
        let lock = StoreLock { _file: file };
        // Before anything is written: a new hour must not land beside its legacy twin.
        self.migrate_legacy(&lock)?;
        Ok(lock)
    }

    fn manifest_path(&self, sha: &str) -> PathBuf {
        self.root.join("_manifest").join(format!("{sha}.json"))
    }

    pub fn has_source(&self, sha: &str) -> bool {
        self.manifest_path(sha).is_file()
    }

    pub fn manifest(&self) -> Result<Vec<ManifestEntry>> {
        let dir = self.root.join("_manifest");
        let mut out = Vec::new();
        if !dir.is_dir() {
            return Ok(out);
        }
        let mut paths: Vec<PathBuf> = fs::read_dir(&dir)?.filter_map(|e| e.ok().map(|e| e.path())).collect();
        paths.sort();
        for p in paths {
            if p.extension().is_some_and(|e| e == "json") {
                let text = fs::read_to_string(&p)?;
                out.push(serde_json::from_str(&text).with_context(|| format!("parsing manifest {}", p.display()))?);
            }
        }
        Ok(out)
    }

    /// Changes whenever a source is added: the stage cache of `run forecast` keys on it.
    pub fn fingerprint(&self) -> Result<String> {
        let dir = self.root.join("_manifest");
        let mut names: Vec<String> = match fs::read_dir(&dir) {
            Ok(rd) => rd.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect(),
            Err(_) => Vec::new(),
        };
        names.retain(|n| n.ends_with(".json"));
        names.sort();
        Ok(util::fingerprint(names))
    }

    /// Ingests files (each its own batch), in parallel; a file that fails is reported and skipped.
    /// Files are hashed first: a content met twice in one run (one file under two names) is
    /// stored once and counted once as new, the other as already stored.
    pub fn ingest_files(&self, files: &[PathBuf], show_progress: bool) -> Result<IngestSummary> {
        let hashed: Vec<(&PathBuf, std::io::Result<String>)> = files.par_iter().map(|p| (p, util::sha256_file(p))).collect();
        let mut total = IngestSummary::default();
        let mut seen = std::collections::HashMap::new();
        let mut todo = Vec::new();
        for (path, sha) in hashed {
            match sha {
                // Named once, by the caller, with the other skipped files.
                Err(e) => {
                    total.merge(IngestSummary {
                        files_seen: 1,
                        files_failed: vec![(path.display().to_string(), e.to_string())],
                        ..Default::default()
                    });
                }
                Ok(sha) => match seen.get(&sha) {
                    Some(first) => {
                        tracing::info!("{}: same content as {first}, stored once", path.display());
                        total.merge(IngestSummary { files_seen: 1, files_already_stored: 1, ..Default::default() });
                    }
                    None => {
                        seen.insert(sha.clone(), path.display().to_string());
                        todo.push((path, sha));
                    }
                },
            }
        }
        let pb = if show_progress { Some(util::progress(todo.len() as u64, "ingest")) } else { None };
        let results: Vec<Result<IngestSummary>> = todo
            .par_iter()
            .map(|(path, sha)| {
                let r = self.ingest_file(path, sha);
                if let Some(pb) = &pb {
                    pb.inc(1);
                }
                r
            })
            .collect();
        if let Some(pb) = pb {
            pb.finish_and_clear();
        }
        for r in results {
            total.merge(r?);
        }
        Ok(total)
    }

    fn ingest_file(&self, path: &Path, sha: &str) -> Result<IngestSummary> {
        let mut s = IngestSummary { files_seen: 1, ..Default::default() };
        let name = path.display().to_string();
        if self.has_source(sha) {
            s.files_already_stored = 1;
            return Ok(s);
        }
        let sha = sha.to_string();
        let mut rows = Vec::new();
        let rejects = match read_source(path, &mut |r| rows.push(r)) {
            Ok(r) => r,
            Err(e) => {
                s.files_failed.push((name, format!("{e:#}")));
                return Ok(s);
            }
        };
        let bytes = fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        let kind = SourceKind::of(path).unwrap_or(SourceKind::Csv);
        let parsed = ParsedSource { sha256: sha.clone(), source: name, kind, bytes, rows, rejects };
        s.merge(self.commit_batch(&sha[..16], vec![parsed])?);
        Ok(s)
    }

    /// Stores parsed sources as one batch: parts first, rejects next, manifest entries last.
    pub fn commit_batch(&self, batch: &str, sources: Vec<ParsedSource>) -> Result<IngestSummary> {
        let mut summary = IngestSummary::default();
        let mut rows: Vec<StateRow> = Vec::new();
        let mut rejects: Vec<(String, Reject)> = Vec::new();
        let mut metas = Vec::new();
        for src in sources {
            summary.files_ingested += 1;
            summary.rows_read += (src.rows.len() + src.rejects.len()) as u64;
            summary.rejects += src.rejects.len() as u64;
            for r in &src.rejects {
                *summary.rejects_by_reason.entry(reason_class(&r.reason)).or_default() += 1;
            }
            metas.push((src.sha256, src.source.clone(), src.kind, src.bytes, src.rows.len() as u64, src.rejects.len() as u64));
            rows.extend(src.rows);
            rejects.extend(src.rejects.into_iter().map(|r| (src.source.clone(), r)));
        }
        // (hour, icao24, time), ties in input order (so dedup keeps a key's first row). The keys
        // are sorted, not the rows: moving 136-byte rows in the sort cost more than the sort.
        let group = |r: &StateRow| ((r.time.div_euclid(3600) as u64) << 24) | r.icao24 as u64;
        let mut order: Vec<(u64, i64, usize)> = rows.iter().enumerate().map(|(i, r)| (group(r), r.time, i)).collect();
        order.sort_unstable();
        let sorted: Vec<StateRow> = order.into_iter().map(|(_, _, i)| rows[i].clone()).collect();
        // Free the unsorted batch now rather than hold two copies through the writes.
        drop(rows);
        let mut rows = sorted;
        let before = rows.len();
        rows.dedup_by_key(|r| (r.icao24, r.time));
        let mut duplicates = (before - rows.len()) as u64;

        let mut partitions = Vec::new();
        let mut stored = 0u64;
        let mut start = 0;
        while start < rows.len() {
            let hour = rows[start].time.div_euclid(3600);
            let end = start + rows[start..].iter().take_while(|r| r.time.div_euclid(3600) == hour).count();
            let (kept, dups) = self.write_part(hour, batch, &rows[start..end])?;
            stored += kept;
            duplicates += dups;
            partitions.push(partition_rel(hour));
            start = end;
        }

        if !rejects.is_empty() {
            let dest = self.root.join("_rejects").join(format!("{batch}.csv"));
            util::write_atomic(&dest, |f| {
                let mut w = csv::Writer::from_writer(f);
                w.write_record(["source", "member", "line", "reason", "raw"])?;
                for (src, r) in &rejects {
                    w.write_record([src.as_str(), &r.member, &r.line.to_string(), &r.reason, &r.raw])?;
                }
                w.flush()?;
                Ok(())
            })?;
        }

        let now = util::now_iso();
        let n_sources = metas.len() as u64;
        for (sha, source, kind, bytes, n_rows, n_rej) in metas {
            let entry = ManifestEntry {
                sha256: sha.clone(),
                source,
                kind,
                bytes,
                batch: batch.to_string(),
                rows_read: n_rows + n_rej,
                // Per-batch figures: a batch of several snapshots shares its parts.
                rows_stored: if n_sources == 1 { stored } else { n_rows },
                duplicates: if n_sources == 1 { duplicates } else { 0 },
                rejects: n_rej,
                partitions: partitions.clone(),
                ingested_at: now.clone(),
            };
            util::write_json_atomic(&self.manifest_path(&sha), &entry)?;
        }
        summary.rows_stored = stored;
        summary.duplicates = duplicates;
        Ok(summary)
    }

    /// Adds the sources another store holds and this one lacks: the shards that a cluster's
    /// ingest tasks wrote (`scale/ray_pipeline.py`). Each source goes through the same per-hour
    /// dedup as an ingest (a key already stored here is left out), its rejects are copied, and
    /// its manifest entry is written last, so a merge killed half way is completed by the next,
    /// and a source two shards both hold is stored once.
    pub fn merge_from(&self, shard: &Store, _lock: &StoreLock) -> Result<IngestSummary> {
        let (ours, theirs) = (fs::canonicalize(&self.root)?, fs::canonicalize(&shard.root)?);
        anyhow::ensure!(ours != theirs, "store {} cannot be merged into itself", shard.root.display());
        let mut by_batch: std::collections::BTreeMap<String, Vec<ManifestEntry>> = Default::default();
        let mut total = IngestSummary::default();
        for e in shard.manifest()? {
            total.files_seen += 1;
            if self.has_source(&e.sha256) {
                total.files_already_stored += 1;
            } else {
                by_batch.entry(e.batch.clone()).or_default().push(e);
            }
        }
        let results: Vec<Result<IngestSummary>> =
            by_batch.into_par_iter().map(|(batch, entries)| self.merge_batch(shard, &batch, entries)).collect();
        for r in results {
            total.merge(r?);
        }
        Ok(total)
    }

    /// A shard's part taken as it is when its hour holds nothing else here (the common case:
    /// the tasks ingested disjoint hours), since de-duplicating against nothing would rewrite
    /// the same rows: hard-linked (same file system: no bytes move), else copied, under a temp
    /// name and renamed. Its row count, or None when the hour holds other parts (then the rows
    /// go through [`Store::write_part`]).
    fn adopt_part(&self, rel: &str, file_name: &str, src: &Path) -> Result<Option<u64>> {
        let dir = self.root.join(rel);
        let lock = self.partition_lock(&dir);
        let _guard = lock.lock().unwrap_or_else(|e| e.into_inner());
        fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        if part_files(&dir)?.iter().any(|f| f.file_name().is_none_or(|n| n != file_name)) {
            return Ok(None);
        }
        let rows = ParquetRecordBatchReaderBuilder::try_new(File::open(src).with_context(|| format!("opening {}", src.display()))?)
            .with_context(|| format!("reading {}", src.display()))?
            .metadata()
            .file_metadata()
            .num_rows() as u64;
        let dest = dir.join(file_name);
        let tmp = util::temp_path_for(&dest);
        let _ = fs::remove_file(&tmp);
        if fs::hard_link(src, &tmp).is_ok() {
            util::commit_temp(&tmp, &dest)?;
        } else {
            util::copy_atomic(src, &dest)?;
        }
        Ok(Some(rows))
    }

    /// One batch of a shard (its parts are shared by its sources): parts, rejects, manifest.
    fn merge_batch(&self, shard: &Store, batch: &str, entries: Vec<ManifestEntry>) -> Result<IngestSummary> {
        let mut s = IngestSummary::default();
        let file_name = format!("part-{batch}.parquet");
        let hours: std::collections::BTreeSet<&String> = entries.iter().flat_map(|e| &e.partitions).collect();
        let (mut stored, mut dups) = (0u64, 0u64);
        for rel in hours {
            let src = shard.root.join(rel).join(&file_name);
            // No part: every row of that hour was already in the shard's other parts.
            if !src.is_file() {
                continue;
            }
            if let Some(n) = self.adopt_part(rel, &file_name, &src)? {
                stored += n;
                continue;
            }
            let mut rows = Vec::new();
            read_parquet_rows(&src, &mut rows)?;
            let Some(first) = rows.first() else { continue };
            let (kept, d) = self.write_part(first.time.div_euclid(3600), batch, &rows)?;
            stored += kept;
            dups += d;
        }
        let rejects = shard.root.join("_rejects").join(format!("{batch}.csv"));
        if rejects.is_file() {
            util::copy_atomic(&rejects, &self.root.join("_rejects").join(format!("{batch}.csv")))?;
        }
        let single = entries.len() == 1;
        for e in entries {
            s.files_ingested += 1;
            s.rows_read += e.rows_read;
            s.rejects += e.rejects;
            let entry = ManifestEntry {
                rows_stored: if single { stored } else { e.rows_stored },
                duplicates: if single { e.duplicates + dups } else { e.duplicates },
                ..e
            };
            util::write_json_atomic(&self.manifest_path(&entry.sha256), &entry)?;
        }
        s.rows_stored = stored;
        s.duplicates = dups;
        Ok(s)
    }

    fn partition_lock(&self, dir: &Path) -> Arc<Mutex<()>> {
        let mut map = self.partition_locks.lock().unwrap_or_else(|e| e.into_inner());
        map.entry(dir.to_path_buf()).or_default().clone()
    }

    /// Writes one hour's rows of a batch, leaving out keys already stored by other parts.
    fn write_part(&self, hour: i64, batch: &str, rows: &[StateRow]) -> Result<(u64, u64)> {
        let dir = self.root.join(partition_rel(hour));
        let lock = self.partition_lock(&dir);
        let _guard = lock.lock().unwrap_or_else(|e| e.into_inner());
        fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let file_name = format!("part-{batch}.parquet");
        let existing = existing_keys(&dir, &file_name)?;
        let kept: std::borrow::Cow<[StateRow]> = if existing.is_empty() {
            rows.into()
        } else {
            rows.iter().filter(|r| !existing.contains(&(r.icao24, r.time))).cloned().collect::<Vec<_>>().into()
        };
        let dups = (rows.len() - kept.len()) as u64;
        let dest = dir.join(&file_name);
        if kept.is_empty() {
            let _ = fs::remove_file(&dest);
            return Ok((0, dups));
        }
        let batch_rb = rows_to_batch(&kept);
        write_parquet_batches_atomic(&dest, batch_rb.schema(), std::slice::from_ref(&batch_rb), Codec::Archive)?;
        Ok((kept.len() as u64, dups))
    }

    /// Hour partitions in time order (those of the layout before `states/` too).
    pub fn partitions(&self) -> Result<Vec<Partition>> {
        let mut out = Vec::new();
        for y in sorted_dirs(&self.root.join(STATES), "year=")? {
            for m in sorted_dirs(&y, "month=")? {
                for d in sorted_dirs(&m, "day=")? {
                    for h in sorted_dirs(&d, "hour=")? {
                        let (year, month, day, hour) =
                            (key_value(&y, "year")?, key_value(&m, "month")?, key_value(&d, "day")?, key_value(&h, "hour")?);
                        let t = epoch_hour(year, month, day, hour)
                            .ok_or_else(|| anyhow!("bad partition folder {}: no such UTC hour", h.display()))?;
                        out.push(Partition { hour: t, dir: h });
                    }
                }
            }
        }
        out.extend(self.legacy_partitions()?);
        out.sort();
        Ok(out)
    }

    /// Hour partitions of the layout before `states/`: `<store>/date=YYYY-MM-DD/hour=HH/`.
    fn legacy_partitions(&self) -> Result<Vec<Partition>> {
        let mut out = Vec::new();
        for d in sorted_dirs(&self.root, "date=")? {
            for h in sorted_dirs(&d, "hour=")? {
                let date = d.file_name().unwrap_or_default().to_string_lossy()[5..].to_string();
                let day = chrono::NaiveDate::parse_from_str(&date, "%Y-%m-%d")
                    .with_context(|| format!("bad partition folder {}", d.display()))?;
                let hour = key_value(&h, "hour")?;
                let t = day.and_hms_opt(0, 0, 0).unwrap_or_default().and_utc().timestamp();
                out.push(Partition { hour: t / 3600 + hour, dir: h });
            }
        }
        Ok(out)
    }

    /// Moves the hours of the layout before `states/` into it (renames on one file system, so
    /// nothing is copied or lost; a part already there is kept). Only the writer holding the
    /// store's lock does this. Returns the hours moved.
    pub fn migrate_legacy(&self, _lock: &StoreLock) -> Result<usize> {
        let legacy = self.legacy_partitions()?;
        for p in &legacy {
            let dest = self.root.join(partition_rel(p.hour));
            fs::create_dir_all(&dest).with_context(|| format!("creating {}", dest.display()))?;
            for f in fs::read_dir(&p.dir).with_context(|| format!("listing {}", p.dir.display()))? {
                let f = f?.path();
                let to = dest.join(f.file_name().unwrap_or_default());
                if to.exists() {
                    fs::remove_file(&f)?;
                } else {
                    fs::rename(&f, &to).with_context(|| format!("moving {} to {}", f.display(), to.display()))?;
                }
            }
            fs::remove_dir(&p.dir).with_context(|| format!("removing {}", p.dir.display()))?;
        }
        for d in sorted_dirs(&self.root, "date=")? {
            let _ = fs::remove_dir(&d);
        }
        if !legacy.is_empty() {
            println!(
                "store: moved {} hour partitions into {}/year=…/month=…/day=…/hour=… (integer keys every reader types alike)",
                legacy.len(),
                STATES
            );
        }
        Ok(legacy.len())
    }

    /// All rows of one hour, sorted by (icao24, time).
    pub fn read_partition(&self, p: &Partition) -> Result<Vec<StateRow>> {
        let mut rows = Vec::new();
        for f in part_files(&p.dir)? {
            read_parquet_rows(&f, &mut rows)?;
        }
        // Each part is written sorted; only several parts in one hour need a merge.
        if !rows.is_sorted_by_key(|r| (r.icao24, r.time)) {
            rows.sort_unstable_by_key(|r| (r.icao24, r.time));
        }
        rows.dedup_by_key(|r| (r.icao24, r.time));
        Ok(rows)
    }

    /// What one hour holds, for a partition-wise stage's ledger: its part files' names and
    /// sizes (a part's name derives from its batch's content hash, and parts are only ever
    /// added or rewritten whole, so a changed hour changes this).
    pub fn hour_identity(&self, p: &Partition) -> Result<String> {
        let mut parts = Vec::new();
        for f in part_files(&p.dir)? {
            let len = fs::metadata(&f).with_context(|| format!("reading {}", f.display()))?.len();
            parts.push(format!("{}:{len}", f.file_name().unwrap_or_default().to_string_lossy()));
        }
        Ok(parts.join(","))
    }

    pub fn row_count(&self) -> Result<u64> {
        let mut n = 0;
        for p in self.partitions()? {
            for f in part_files(&p.dir)? {
                let file = File::open(&f)?;
                let meta = ParquetRecordBatchReaderBuilder::try_new(file)?;
                n += meta.metadata().file_metadata().num_rows() as u64;
            }
        }
        Ok(n)
    }
}

fn sorted_dirs(dir: &Path, prefix: &str) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = match fs::read_dir(dir) {
        Ok(rd) => rd
            .filter_map(|e| e.ok())
            .filter(|e| e.file_type().map(|t| t.is_dir()).unwrap_or(false))
            .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
            .map(|e| e.path())
            .collect(),
        Err(_) => Vec::new(),
    };
    out.sort();
    Ok(out)
}

pub fn part_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = fs::read_dir(dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().unwrap_or_default().to_string_lossy();
            n.starts_with("part-") && n.ends_with(".parquet")
        })
        .collect();
    out.sort();
    Ok(out)
}

fn existing_keys(dir: &Path, except: &str) -> Result<HashSet<(u32, i64)>> {
    let mut keys = HashSet::new();
    for f in part_files(dir)? {
        if f.file_name().is_some_and(|n| n == except) {
            continue;
        }
        let file = File::open(&f)?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).with_context(|| format!("reading {}", f.display()))?;
        let mask = ProjectionMask::columns(builder.parquet_schema(), ["time", "icao24"]);
        for batch in builder.with_projection(mask).build()? {
            let batch = batch?;
            let time = batch.column_by_name("time").and_then(|c| c.as_any().downcast_ref::<Int64Array>().cloned());
            let icao = batch.column_by_name("icao24").and_then(|c| c.as_any().downcast_ref::<StringArray>().cloned());
            let (Some(time), Some(icao)) = (time, icao) else {
                return Err(anyhow!("{}: not a store part (no time/icao24)", f.display()));
            };
            for i in 0..batch.num_rows() {
                if let Some(a) = parse_icao(icao.value(i)) {
                    keys.insert((a, time.value(i)));
                }
            }
        }
    }
    Ok(keys)
}

pub fn read_parquet_rows(path: &Path, out: &mut Vec<StateRow>) -> Result<()> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("reading {}", path.display()))?
        .with_batch_size(65_536)
        .build()?;
    for batch in reader {
        let batch = batch.with_context(|| format!("reading {}", path.display()))?;
        batch_to_rows(&batch, out).with_context(|| format!("reading {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(time: i64, icao24: u32, lat: f64) -> StateRow {
        StateRow { lat, ..StateRow::new(time, icao24) }
    }

    /// Snapshots of a live poll can arrive out of time order and overlap: the store must hold
    /// each hour sorted by (icao24, time), each key once, and keep the row that came first.
    #[test]
    fn a_batch_is_stored_sorted_by_aircraft_and_time_with_each_key_once_the_first_kept() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let h = 1_633_608_000; // 2021-10-07 12:00 UTC
        let rows = vec![
            row(h + 20, 2, 1.0),
            row(h + 10, 2, 2.0),
            row(h + 3605, 1, 3.0),
            row(h + 10, 1, 4.0),
            row(h + 10, 2, 5.0),
            row(h + 5, 1, 6.0),
        ];
        let src =
            ParsedSource { sha256: "ab".repeat(32), source: "t.json".into(), kind: SourceKind::ApiJson, bytes: 0, rows, rejects: vec![] };
        let s = store.commit_batch("test", vec![src]).unwrap();
        assert_eq!((s.rows_stored, s.duplicates), (5, 1));
        let parts = store.partitions().unwrap();
        assert_eq!(parts.iter().map(|p| p.hour).collect::<Vec<_>>(), vec![h / 3600, h / 3600 + 1]);
        let first = store.read_partition(&parts[0]).unwrap();
        let got: Vec<(u32, i64, f64)> = first.iter().map(|r| (r.icao24, r.time, r.lat)).collect();
        assert_eq!(got, vec![(1, h + 5, 6.0), (1, h + 10, 4.0), (2, h + 10, 2.0), (2, h + 20, 1.0)]);
        assert_eq!(store.read_partition(&parts[1]).unwrap().len(), 1);
    }

    /// Shards ingested apart (as a cluster's tasks do) merge into the store one ingest of all
    /// their sources would have written: the same rows per hour, each key once, every source in
    /// the manifest; merging again adds nothing.
    #[test]
    fn shards_merge_into_the_store_one_ingest_would_write_and_a_second_merge_adds_nothing() {
        let h = 1_633_608_000;
        let src = |tag: &str, rows: Vec<StateRow>| ParsedSource {
            sha256: tag.repeat(32),
            source: format!("{tag}.json"),
            kind: SourceKind::ApiJson,
            bytes: 0,
            rows,
            rejects: vec![],
        };
        let a = || src("aa", vec![row(h + 5, 1, 1.0), row(h + 3605, 2, 2.0)]);
        // Overlaps a's first hour, with one key a already holds.
        let b = || src("bb", vec![row(h + 5, 1, 9.0), row(h + 15, 1, 3.0), row(h + 7205, 3, 4.0)]);
        let dirs: Vec<tempfile::TempDir> = (0..4).map(|_| tempfile::tempdir().unwrap()).collect();
        let [one, sa, sb, merged] = [0, 1, 2, 3].map(|i| Store::open(dirs[i].path()).unwrap());
        one.commit_batch("aa", vec![a()]).unwrap();
        one.commit_batch("bb", vec![b()]).unwrap();
        sa.commit_batch("aa", vec![a()]).unwrap();
        sb.commit_batch("bb", vec![b()]).unwrap();
        let lock = merged.lock().unwrap();
        let s = merged.merge_from(&sa, &lock).unwrap();
        assert_eq!((s.files_ingested, s.rows_stored), (1, 2));
        let s = merged.merge_from(&sb, &lock).unwrap();
        assert_eq!((s.files_ingested, s.rows_stored, s.duplicates), (1, 2, 1));
        let read = |store: &Store| -> Vec<(i64, Vec<(u32, i64, f64)>)> {
            let parts = store.partitions().unwrap();
            parts.iter().map(|p| (p.hour, store.read_partition(p).unwrap().iter().map(|r| (r.icao24, r.time, r.lat)).collect())).collect()
        };
        assert_eq!(read(&merged), read(&one));
        assert_eq!(read(&merged)[0].1[0], (1, h + 5, 1.0), "the first shard's row of a shared key is kept");
        assert_eq!(merged.fingerprint().unwrap(), one.fingerprint().unwrap());
        let again = merged.merge_from(&sb, &lock).unwrap();
        assert_eq!((again.files_ingested, again.files_already_stored, again.rows_stored), (0, 1, 0));
        assert_eq!(read(&merged), read(&one));
        assert!(merged.merge_from(&merged, &lock).is_err(), "a store merged into itself is refused");
    }

    /// Hours are folders of unpadded integer keys under `states/`; a store of the older layout
    /// (`date=YYYY-MM-DD/hour=HH/`) reads the same, and the first writer moves its hours over
    /// without losing or doubling a row.
    #[test]
    fn an_hour_lives_under_states_by_integer_keys_and_older_stores_move_there_whole() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let h = 1_633_575_600; // 2021-10-07 03:00 UTC
        assert_eq!(partition_rel(h / 3600), "states/year=2021/month=10/day=7/hour=3");
        let rows = vec![row(h + 5, 1, 1.0), row(h + 3600, 2, 2.0), row(h + 7200 + 9, 1, 3.0)];
        let src =
            ParsedSource { sha256: "cd".repeat(32), source: "t.json".into(), kind: SourceKind::ApiJson, bytes: 0, rows, rejects: vec![] };
        store.commit_batch("test", vec![src]).unwrap();
        let read = |store: &Store| -> Vec<(i64, Vec<(u32, i64, f64)>)> {
            let parts = store.partitions().unwrap();
            parts.iter().map(|p| (p.hour, store.read_partition(p).unwrap().iter().map(|r| (r.icao24, r.time, r.lat)).collect())).collect()
        };
        let before = read(&store);
        assert_eq!(before.len(), 3);
        // The same hours as the older layout wrote them.
        for p in store.partitions().unwrap() {
            let dt = chrono::DateTime::from_timestamp(p.hour * 3600, 0).unwrap();
            let legacy = dir.path().join(format!("date={}/hour={}", dt.format("%Y-%m-%d"), dt.format("%H")));
            fs::create_dir_all(legacy.parent().unwrap()).unwrap();
            fs::rename(&p.dir, &legacy).unwrap();
        }
        fs::remove_dir_all(dir.path().join(STATES)).unwrap();
        assert_eq!(read(&store), before);
        let _lock = store.lock().unwrap();
        let after = store.partitions().unwrap();
        assert!(after.iter().all(|p| p.dir.starts_with(dir.path().join(STATES))), "{after:?}");
        assert!(!fs::read_dir(dir.path()).unwrap().flatten().any(|e| e.file_name().to_string_lossy().starts_with("date=")));
        assert_eq!(read(&store), before);
    }
}
