//! Small shared helpers: atomic writes, hashing, progress bars, peak memory.

use std::fs::{self, File};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use sha2::{Digest, Sha256};

/// A temp path beside `dest`, so the final `rename` stays on one file system (atomic).
/// The name does not end in `.parquet`, so Hive/DuckDB globs never pick up a half-written file.
pub fn temp_path_for(dest: &Path) -> PathBuf {
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dest.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Writes `dest` through a temp file and rename: readers see the old file or the new one, never half.
pub fn write_atomic(dest: &Path, write: impl FnOnce(&mut File) -> Result<()>) -> Result<()> {
    if let Some(parent) = dest.parent() {
        fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    let tmp = temp_path_for(dest);
    let result = (|| {
        let mut f = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        write(&mut f)?;
        f.flush()?;
        f.sync_all()?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(e);
    }
    commit_temp(&tmp, dest)
}

/// Renames a finished temp file into place and syncs the directory entry.
pub fn commit_temp(tmp: &Path, dest: &Path) -> Result<()> {
    fs::rename(tmp, dest).with_context(|| format!("renaming {} to {}", tmp.display(), dest.display()))?;
    if let Some(parent) = dest.parent() {
        if let Ok(d) = File::open(parent) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Copies `src` to `dest` through a temp file and rename, as [`write_atomic`].
pub fn copy_atomic(src: &Path, dest: &Path) -> Result<()> {
    write_atomic(dest, |f| {
        std::io::copy(&mut File::open(src).with_context(|| format!("opening {}", src.display()))?, f)?;
        Ok(())
    })
}

pub fn write_bytes_atomic(dest: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(dest, |f| Ok(f.write_all(bytes)?))
}

pub fn write_json_atomic<T: serde::Serialize>(dest: &Path, value: &T) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(value)?;
    write_bytes_atomic(dest, &bytes)
}

/// Removes temp files left by a killed run (names made by [`temp_path_for`]).
pub fn remove_stale_temps(root: &Path) -> io::Result<usize> {
    let mut removed = 0;
    if !root.is_dir() {
        return Ok(0);
    }
    for entry in fs::read_dir(root)? {
        let entry = entry?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if entry.file_type()?.is_dir() {
            removed += remove_stale_temps(&path)?;
        } else if name.starts_with('.') && name.contains(".tmp-") {
            fs::remove_file(&path)?;
            removed += 1;
        }
    }
    Ok(removed)
}

pub fn sha256_file(path: &Path) -> io::Result<String> {
    let mut f = File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

pub fn sha256_bytes(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// The value of an enum whose serde name (as in the config files) is `name`; `None` for an unknown name.
pub fn from_serde_name<T: serde::de::DeserializeOwned>(name: &str) -> Option<T> {
    serde_json::from_value(serde_json::Value::String(name.to_string())).ok()
}

/// [`from_serde_name`] for user input: an unknown name is an error naming `what` and every
/// known name, in serde's own list of the variants (so it never goes stale).
pub fn parse_serde_name<T: serde::de::DeserializeOwned>(what: &str, name: &str) -> anyhow::Result<T> {
    serde_json::from_value(serde_json::Value::String(name.to_string())).map_err(|e| {
        let e = e.to_string();
        let known = e.split_once("expected ").map_or(e.as_str(), |(_, k)| k);
        anyhow::anyhow!("unknown {what} {name:?}: expected {known}")
    })
}

/// An enum's serde name (as in the config files), for reports and messages.
pub fn serde_name<T: serde::Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        _ => String::new(),
    }
}

/// Stable fingerprint of a sequence of strings (order matters).
pub fn fingerprint<I, S>(parts: I) -> String
where
    I: IntoIterator<Item = S>,
    S: AsRef<[u8]>,
{
    let mut h = Sha256::new();
    for p in parts {
        let p = p.as_ref();
        h.update((p.len() as u64).to_le_bytes());
        h.update(p);
    }
    hex::encode(h.finalize())
}

/// Progress bar on stderr; indicatif hides it when stderr is not a terminal (cron, CI). Every
/// bar joins one process-wide `MultiProgress`, so models training side by side draw one line
/// each instead of over each other.
pub fn progress(len: u64, what: &str) -> ProgressBar {
    static BARS: std::sync::OnceLock<indicatif::MultiProgress> = std::sync::OnceLock::new();
    let pb = BARS.get_or_init(indicatif::MultiProgress::new).add(ProgressBar::new(len));
    pb.set_style(
        ProgressStyle::with_template("{spinner} {prefix:>9} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb.enable_steady_tick(Duration::from_millis(200));
    pb
}

/// Peak resident set size of this process in bytes (Linux `VmHWM`), if known.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = fs::read_to_string("/proc/self/status").ok()?;
    status.lines().find_map(|l| {
        let rest = l.strip_prefix("VmHWM:")?;
        let kb: u64 = rest.trim().trim_end_matches("kB").trim().parse().ok()?;
        Some(kb * 1024)
    })
}

/// Seconds since the Unix epoch rendered as an ISO-8601 UTC string.
pub fn iso_utc(t: i64) -> String {
    chrono::DateTime::from_timestamp(t, 0).map(|d| d.format("%Y-%m-%dT%H:%M:%SZ").to_string()).unwrap_or_else(|| t.to_string())
}

pub fn now_iso() -> String {
    chrono::Utc::now().format("%Y-%m-%dT%H:%M:%SZ").to_string()
}

/// A JSON file read back into `T`, with the file named in any error.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// A JSON file read back into `T` when it exists (`None` when it does not); a file that is
/// there but unreadable is an error naming it, never taken for a missing one.
pub fn read_json_if_present<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<Option<T>> {
    if path.exists() {
        read_json(path).map(Some)
    } else {
        Ok(None)
    }
}

/// `str::trim`, without its Unicode tables for the ASCII fields that nearly every input row
/// holds (it showed at 6 % of ingest in a profile); the same result for any string.
pub fn trim(s: &str) -> &str {
    let t = s.trim_ascii();
    match (t.as_bytes().first(), t.as_bytes().last()) {
        // Vertical tab is Unicode whitespace but not ASCII's.
        (Some(&a), Some(&b)) if !a.is_ascii() || !b.is_ascii() || a == 0x0b || b == 0x0b => t.trim(),
        _ => t,
    }
}

/// At most `max` characters of `s`, control characters escaped, "…" when cut: what an error
/// message may quote from input.
pub fn excerpt(s: &str, max: usize) -> String {
    // Bounded after escaping: a control character escaped is several characters long.
    let (mut out, mut n) = (String::new(), 0);
    for c in s.chars() {
        let piece: String = if c.is_control() { c.escape_default().collect() } else { c.to_string() };
        n += piece.chars().count();
        if n > max {
            out.push('…');
            return out;
        }
        out.push_str(&piece);
    }
    out
}

/// For `skip_serializing_if`: a zero option left out keeps files (and fingerprints) written
/// before the option existed unchanged.
pub fn is_zero(v: &usize) -> bool {
    *v == 0
}

/// Every number in a config (as a TOML tree) is finite; the error names the first key that is
/// not (`prefix`: the keys above `v`, "" at the top).
pub fn ensure_finite(v: &toml::Value, prefix: &str) -> anyhow::Result<()> {
    match v {
        toml::Value::Float(f) if !f.is_finite() => anyhow::bail!("{prefix} is {f}: every number in the config must be finite"),
        toml::Value::Table(t) => {
            for (k, x) in t {
                ensure_finite(x, &if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") })?;
            }
            Ok(())
        }
        toml::Value::Array(a) => a.iter().enumerate().try_for_each(|(i, x)| ensure_finite(x, &format!("{prefix}[{i}]"))),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_unknown_enum_name_lists_the_known_ones() {
        let e = super::parse_serde_name::<crate::engine::models::train::LrSchedule>("models.train.lr_schedule", "cosin")
            .unwrap_err()
            .to_string();
        for known in ["`constant`", "`cosine`", "\"cosin\"", "models.train.lr_schedule"] {
            assert!(e.contains(known), "{e}");
        }
        assert_eq!(
            super::parse_serde_name::<crate::engine::models::Profile>("profile", "standard").unwrap(),
            crate::engine::models::Profile::Standard
        );
    }

    #[test]
    fn trim_is_str_trim() {
        for s in ["", " ", " AFR123  ", "\t7700\r", "\u{a0}x\u{3000}", "\x0bx", "x \x0b", " \x0b x", "é", " é ", "x\u{85}", "\u{2028}"] {
            assert_eq!(super::trim(s), s.trim(), "{s:?}");
        }
    }
}
