//! Live polling of OpenSky's REST `/api/states/all` into the store.
//!
//! Each good response body is first spooled to `<store>/_spool/` (atomic write), then ingested
//! in batches through the same path as dump files, keyed by the body's content hash: a snapshot
//! is stored once even if the job is killed between fetching and ingesting, or the server
//! repeats a snapshot. OAuth2 client credentials come from the environment and are never logged.

use std::fs;
use std::path::PathBuf;
use std::thread::sleep;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use reqwest::blocking::Client;
use reqwest::StatusCode;
use serde::Serialize;

use super::source::{read_api_json, SourceKind};
use crate::engine::util;
use crate::opensky::store::{IngestSummary, ParsedSource, Store};

pub const DEFAULT_API_URL: &str = "https://opensky-network.org/api";
pub const DEFAULT_TOKEN_URL: &str = "https://auth.opensky-network.org/auth/realms/opensky-network/protocol/openid-connect/token";

/// OAuth2 client credentials. `Debug` never shows the secret.
#[derive(Clone)]
pub struct Credentials {
    pub client_id: String,
    pub client_secret: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials").field("client_id", &self.client_id).field("client_secret", &"<redacted>").finish()
    }
}

impl Credentials {
    /// From `OPENSKY_CLIENT_ID` / `OPENSKY_CLIENT_SECRET`; `None` (anonymous) when either is unset.
    pub fn from_env() -> Option<Self> {
        let id = std::env::var("OPENSKY_CLIENT_ID").ok().filter(|s| !s.is_empty())?;
        let secret = std::env::var("OPENSKY_CLIENT_SECRET").ok().filter(|s| !s.is_empty())?;
        Some(Self { client_id: id, client_secret: secret })
    }
}

#[derive(Debug, Clone)]
pub struct ApiOptions {
    pub api_url: String,
    pub token_url: String,
    /// (lamin, lomin, lamax, lomax) in degrees.
    pub bbox: Option<[f64; 4]>,
    pub icao24: Vec<String>,
    pub every: Duration,
    /// Snapshots to fetch; `None` polls until stopped.
    pub count: Option<u64>,
    /// Credits this job may spend at most; `None` is bounded only by the server's own limit.
    pub credits: Option<u64>,
    pub flush_every: usize,
    pub timeout: Duration,
    /// First retry delay; doubles on each failure up to `max_backoff`.
    pub backoff: Duration,
    pub max_backoff: Duration,
    /// Consecutive failures of one snapshot before the job gives up on it.
    pub max_retries: u32,
    pub credentials: Option<Credentials>,
    pub show_progress: bool,
}

impl Default for ApiOptions {
    fn default() -> Self {
        Self {
            api_url: DEFAULT_API_URL.into(),
            token_url: DEFAULT_TOKEN_URL.into(),
            bbox: None,
            icao24: vec![],
            every: Duration::from_secs(10),
            count: Some(1),
            credits: None,
            flush_every: 30,
            timeout: Duration::from_secs(30),
            backoff: Duration::from_secs(1),
            max_backoff: Duration::from_secs(120),
            max_retries: 8,
            credentials: None,
            show_progress: false,
        }
    }
}

/// Credit cost of one `/states/all` call by bounding-box area (OpenSky's published table).
pub fn request_cost(bbox: Option<[f64; 4]>) -> u64 {
    match bbox {
        None => 4,
        Some([lamin, lomin, lamax, lomax]) => {
            let area = (lamax - lamin).abs() * (lomax - lomin).abs();
            if area <= 25.0 {
                1
            } else if area <= 100.0 {
                2
            } else if area <= 400.0 {
                3
            } else {
                4
            }
        }
    }
}

#[derive(Debug, Default, Clone, Serialize)]
pub struct PollSummary {
    pub snapshots_fetched: u64,
    pub snapshots_repeated: u64,
    pub requests: u64,
    pub retries: u64,
    pub rate_limited: u64,
    pub server_errors: u64,
    pub timeouts: u64,
    pub bad_bodies: u64,
    pub token_refreshes: u64,
    pub credits_spent: u64,
    pub last_rate_limit_remaining: Option<i64>,
    pub stopped_early: Option<String>,
    pub ingest: IngestSummary,
}

impl PollSummary {
    pub fn line(&self) -> String {
        let mut s = format!(
            "ingest api: {} snapshots ({} repeats skipped), {} requests, {} retries (429: {}, 5xx: {}, timeouts: {}, bad bodies: {}), {} token refreshes, {} credits spent; {}",
            self.snapshots_fetched,
            self.snapshots_repeated,
            self.requests,
            self.retries,
            self.rate_limited,
            self.server_errors,
            self.timeouts,
            self.bad_bodies,
            self.token_refreshes,
            self.credits_spent,
            self.ingest.line()
        );
        if let Some(r) = &self.stopped_early {
            s.push_str(&format!("; stopped early: {r}"));
        }
        s
    }
}

struct Token {
    access: String,
    expires: Instant,
}

pub struct Poller<'a> {
    store: &'a Store,
    opts: ApiOptions,
    http: Client,
    token: Option<Token>,
    /// Snapshots spooled since the spool was last ingested.
    pending: usize,
    pub summary: PollSummary,
}

/// What one response says to do next (see `Poller::on_response`).
enum Reply {
    Body(Vec<u8>),
    Stop(String),
    Retry(Option<Duration>),
}

enum Fetch {
    Body(Vec<u8>),
    /// Stop polling (budget spent, or the server refuses for good).
    Stop(String),
}

impl<'a> Poller<'a> {
    pub fn new(store: &'a Store, opts: ApiOptions) -> Result<Self> {
        let http = Client::builder()
            .timeout(opts.timeout)
            .user_agent(concat!("tcfm-pipeline/", env!("CARGO_PKG_VERSION")))
            .build()
            .context("building HTTP client")?;
        Ok(Self { store, opts, http, token: None, pending: 0, summary: PollSummary::default() })
    }

    fn spool_dir(&self) -> PathBuf {
        self.store.root.join("_spool")
    }

    /// Polls `count` snapshots (or forever), spooling and ingesting them. The caller holds the store lock.
    pub fn run(&mut self) -> Result<PollSummary> {
        // Snapshots a killed run fetched but never ingested go in first.
        self.ingest_spool()?;
        let start = Instant::now();
        let pb = self.opts.show_progress.then(|| util::progress(self.opts.count.unwrap_or(0), "poll"));
        let mut i: u64 = 0;
        while self.opts.count.is_none_or(|c| i < c) {
            let due = start + self.opts.every * (i as u32);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                sleep(wait);
            }
            let fetched = match self.fetch_snapshot() {
                Ok(f) => f,
                Err(e) => {
                    // Giving up: what was fetched still goes in before the error is reported.
                    if let Err(e2) = self.ingest_spool() {
                        tracing::warn!("storing the spooled snapshots failed too: {e2:#}");
                    }
                    return Err(e);
                }
            };
            match fetched {
                Fetch::Stop(reason) => {
                    tracing::warn!("stopping: {reason}");
                    self.summary.stopped_early = Some(reason);
                    break;
                }
                Fetch::Body(body) => {
                    if self.spool(&body)? {
                        self.spooled()?;
                    }
                }
            }
            i += 1;
            if let Some(pb) = &pb {
                pb.inc(1);
            }
        }
        self.ingest_spool()?;
        if let Some(pb) = pb {
            pb.finish_and_clear();
        }
        Ok(self.summary.clone())
    }

    /// One snapshot for a live consumer (`pipeline serve`): fetched under the same rules as
    /// [`Poller::run`] (credits, 429, retries) and spooled before it is returned, so that a killed
    /// server's snapshots still reach the store. `None`: the server repeated a snapshot.
    pub fn next_snapshot(&mut self) -> Result<Option<Vec<u8>>> {
        match self.fetch_snapshot()? {
            Fetch::Stop(reason) => {
                self.summary.stopped_early = Some(reason.clone());
                bail!("{reason}")
            }
            Fetch::Body(body) => {
                if !self.spool(&body)? {
                    return Ok(None);
                }
                // A store that cannot take the spool now loses nothing: it stays spooled.
                if let Err(e) = self.spooled() {
                    tracing::warn!("storing spooled snapshots: {e:#}");
                }
                Ok(Some(body))
            }
        }
    }

    /// Counts a spooled snapshot; every `flush_every` of them the spool goes into the store.
    fn spooled(&mut self) -> Result<()> {
        self.pending += 1;
        if self.pending >= self.opts.flush_every.max(1) {
            self.pending = 0;
            self.ingest_spool()?;
        }
        Ok(())
    }

    /// Writes a body to the spool; false when the same snapshot is already stored or spooled.
    fn spool(&mut self, body: &[u8]) -> Result<bool> {
        let sha = util::sha256_bytes(body);
        let time = serde_json::from_slice::<serde_json::Value>(body).ok().and_then(|v| v.get("time").and_then(|t| t.as_i64())).unwrap_or(0);
        let path = self.spool_dir().join(format!("states_all_{time}_{}.json", &sha[..16]));
        if self.store.has_source(&sha) || path.exists() {
            self.summary.snapshots_repeated += 1;
            return Ok(false);
        }
        util::write_bytes_atomic(&path, body)?;
        self.summary.snapshots_fetched += 1;
        Ok(true)
    }

    /// Ingests every spooled snapshot as one batch, then empties the spool.
    pub fn ingest_spool(&mut self) -> Result<()> {
        let dir = self.spool_dir();
        if !dir.is_dir() {
            return Ok(());
        }
        let mut files: Vec<PathBuf> = fs::read_dir(&dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "json") && !p.file_name().unwrap_or_default().to_string_lossy().starts_with('.'))
            .collect();
        files.sort();
        let mut sources = Vec::new();
        let mut done = Vec::new();
        for f in &files {
            let bytes = fs::read(f).with_context(|| format!("reading {}", f.display()))?;
            let sha = util::sha256_bytes(&bytes);
            if self.store.has_source(&sha) {
                done.push(f.clone());
                continue;
            }
            let name = f.file_name().unwrap_or_default().to_string_lossy().into_owned();
            let (mut rows, mut rejects) = (Vec::new(), Vec::new());
            if let Err(e) = read_api_json(&bytes, &name, &mut |r| rows.push(r), &mut rejects) {
                // Validated before spooling, so this is disk damage: keep it aside, do not loop on it.
                let bad = dir.join("bad");
                fs::create_dir_all(&bad)?;
                fs::rename(f, bad.join(&name))?;
                tracing::warn!("spooled snapshot {} unreadable, moved to {}: {e:#}", f.display(), bad.display());
                continue;
            }
            sources.push(ParsedSource { sha256: sha, source: name, kind: SourceKind::ApiJson, bytes: bytes.len() as u64, rows, rejects });
            done.push(f.clone());
        }
        if !sources.is_empty() {
            let batch = util::fingerprint(sources.iter().map(|s| s.sha256.as_bytes()));
            let s = self.store.commit_batch(&batch[..16], sources)?;
            self.summary.ingest.files_seen += s.files_ingested;
            self.summary.ingest.merge(s);
        }
        for f in done {
            let _ = fs::remove_file(f);
        }
        Ok(())
    }

    fn ensure_token(&mut self, force: bool) -> Result<Option<String>> {
        let Some(creds) = self.opts.credentials.clone() else { return Ok(None) };
        let fresh = self.token.as_ref().is_some_and(|t| t.expires > Instant::now() + Duration::from_secs(30));
        if !force && fresh {
            return Ok(self.token.as_ref().map(|t| t.access.clone()));
        }
        let mut delay = self.opts.backoff;
        for attempt in 0..=self.opts.max_retries {
            let resp = self
                .http
                .post(&self.opts.token_url)
                .form(&[("grant_type", "client_credentials"), ("client_id", &creds.client_id), ("client_secret", &creds.client_secret)])
                .send();
            match resp {
                Ok(r) if r.status().is_success() => {
                    let body = r.bytes().context("reading token response")?;
                    let v: serde_json::Value = serde_json::from_slice(&body).context("token endpoint returned invalid JSON")?;
                    let access = v
                        .get("access_token")
                        .and_then(|t| t.as_str())
                        .ok_or_else(|| anyhow!("token endpoint response lacks access_token"))?
                        .to_string();
                    let secs = v.get("expires_in").and_then(|t| t.as_u64()).unwrap_or(1800);
                    self.token = Some(Token { access: access.clone(), expires: Instant::now() + Duration::from_secs(secs) });
                    self.summary.token_refreshes += 1;
                    return Ok(Some(access));
                }
                Ok(r) if r.status() == StatusCode::UNAUTHORIZED || r.status() == StatusCode::BAD_REQUEST => {
                    bail!(
                        "token endpoint refused the client credentials (HTTP {}); check OPENSKY_CLIENT_ID / OPENSKY_CLIENT_SECRET",
                        r.status().as_u16()
                    )
                }
                Ok(r) => tracing::warn!("token endpoint answered HTTP {} (attempt {})", r.status().as_u16(), attempt + 1),
                Err(e) => tracing::warn!("token request failed (attempt {}): {}", attempt + 1, e.without_url()),
            }
            sleep(delay);
            delay = (delay * 2).min(self.opts.max_backoff);
        }
        bail!("could not obtain an access token after {} attempts", self.opts.max_retries + 1)
    }

    fn url(&self) -> String {
        let mut q: Vec<String> = Vec::new();
        if let Some([lamin, lomin, lamax, lomax]) = self.opts.bbox {
            q.push(format!("lamin={lamin}&lomin={lomin}&lamax={lamax}&lomax={lomax}"));
        }
        for a in &self.opts.icao24 {
            q.push(format!("icao24={}", a.to_ascii_lowercase()));
        }
        let base = format!("{}/states/all", self.opts.api_url.trim_end_matches('/'));
        if q.is_empty() {
            base
        } else {
            format!("{base}?{}", q.join("&"))
        }
    }

    /// Why no request may be sent now: the job's credit budget, or the server's count, would be
    /// overdrawn by one of `cost`.
    fn out_of_credits(&self, cost: u64) -> Option<String> {
        if let Some(budget) = self.opts.credits {
            if self.summary.credits_spent + cost > budget {
                return Some(format!("credit budget of {budget} reached ({} spent)", self.summary.credits_spent));
            }
        }
        match self.summary.last_rate_limit_remaining {
            Some(rem) if rem < cost as i64 => Some(format!("server reports {rem} credits left, a request costs {cost}")),
            _ => None,
        }
    }

    /// What a response means: its body, a stop, or a retry after a wait (none: back off).
    fn on_response(
        &mut self,
        status: StatusCode,
        headers: &reqwest::header::HeaderMap,
        body: &[u8],
        cost: u64,
        reauth: &mut bool,
    ) -> Result<Reply> {
        let header = |n: &str| headers.get(n).and_then(|v| v.to_str().ok()).and_then(|v| v.trim().parse::<i64>().ok());
        if let Some(rem) = header("X-Rate-Limit-Remaining") {
            self.summary.last_rate_limit_remaining = Some(rem);
        }
        Ok(if status.is_success() {
            self.summary.credits_spent += cost;
            let mut n = 0usize;
            match read_api_json(body, "response", &mut |_| n += 1, &mut Vec::new()) {
                Ok(()) => Reply::Body(body.to_vec()),
                Err(e) => {
                    self.summary.bad_bodies += 1;
                    tracing::warn!("unusable response body ({} bytes): {e:#}", body.len());
                    Reply::Retry(None)
                }
            }
        } else if status == StatusCode::TOO_MANY_REQUESTS {
            self.summary.rate_limited += 1;
            let secs = header("X-Rate-Limit-Retry-After-Seconds").unwrap_or(60).max(0) as u64;
            tracing::warn!("rate limited (429); waiting {secs} s as the server asks");
            if self.opts.count.is_some() && secs > 6 * 3600 {
                return Ok(Reply::Stop(format!("rate limited for {secs} s")));
            }
            Reply::Retry(Some(Duration::from_secs(secs)))
        } else if status == StatusCode::UNAUTHORIZED && self.opts.credentials.is_some() {
            // Token expired early or was revoked: fetch a new one and try again.
            *reauth = true;
            self.token = None;
            Reply::Retry(Some(Duration::ZERO))
        } else if status.is_server_error() {
            self.summary.server_errors += 1;
            tracing::warn!("server error HTTP {}", status.as_u16());
            Reply::Retry(None)
        } else {
            bail!("OpenSky refused the request with HTTP {}: {}", status.as_u16(), String::from_utf8_lossy(&body[..body.len().min(300)]));
        })
    }

    fn fetch_snapshot(&mut self) -> Result<Fetch> {
        let cost = request_cost(self.opts.bbox);
        let mut delay = self.opts.backoff;
        let mut failures = 0u32;
        let mut reauth = false;
        loop {
            if let Some(why) = self.out_of_credits(cost) {
                return Ok(Fetch::Stop(why));
            }
            let token = self.ensure_token(reauth)?;
            reauth = false;
            let mut req = self.http.get(self.url());
            if let Some(t) = &token {
                req = req.bearer_auth(t);
            }
            self.summary.requests += 1;
            let outcome = req.send().and_then(|r| {
                let status = r.status();
                let headers = r.headers().clone();
                r.bytes().map(|b| (status, headers, b))
            });
            let retry_wait = match outcome {
                Ok((status, headers, body)) => match self.on_response(status, &headers, &body, cost, &mut reauth)? {
                    Reply::Body(b) => return Ok(Fetch::Body(b)),
                    Reply::Stop(why) => return Ok(Fetch::Stop(why)),
                    Reply::Retry(wait) => wait,
                },
                Err(e) => {
                    if e.is_timeout() {
                        self.summary.timeouts += 1;
                    }
                    tracing::warn!("request failed: {}", e.without_url());
                    None
                }
            };
            failures += 1;
            if failures > self.opts.max_retries {
                bail!("giving up on a snapshot after {failures} failed attempts ({} retries)", self.opts.max_retries);
            }
            self.summary.retries += 1;
            match retry_wait {
                Some(w) => sleep(w),
                None => {
                    sleep(delay);
                    delay = (delay * 2).min(self.opts.max_backoff);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credit_cost_follows_the_bbox_area() {
        assert_eq!(request_cost(None), 4);
        assert_eq!(request_cost(Some([48.0, 1.5, 49.5, 3.5])), 1);
        assert_eq!(request_cost(Some([40.0, 0.0, 50.0, 10.0])), 2);
        assert_eq!(request_cost(Some([30.0, 0.0, 50.0, 20.0])), 3);
        assert_eq!(request_cost(Some([0.0, 0.0, 50.0, 50.0])), 4);
    }

    #[test]
    fn debug_never_shows_the_secret() {
        let c = Credentials { client_id: "me".into(), client_secret: "hunter2-secret".into() };
        assert!(!format!("{c:?}").contains("hunter2"));
        let o = ApiOptions { credentials: Some(c), ..Default::default() };
        assert!(!format!("{o:?}").contains("hunter2"));
    }
}
