//! The HTTP side of `pipeline serve` (axum on a tokio runtime of its own thread): the map page,
//! the latest cycle as GeoJSON (long-polled by the page), health and Prometheus metrics.
//!
//! The forecast loop publishes each cycle's GeoJSON already serialised, so a request costs a
//! copy, never a serialisation under the lock.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use axum::extract::{Query, State};
use axum::http::{header, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::Router;

/// What the forecast loop reports and the handlers read.
#[derive(Debug, Default, Clone)]
pub struct Counters {
    pub cycles: u64,
    pub cycle_seconds_sum: f64,
    pub last_cycle_seconds: f64,
    pub aircraft_tracked: usize,
    pub aircraft_forecast: usize,
    pub track_points: usize,
    pub forecasts_total: u64,
    pub conflicts: usize,
    pub snapshots_total: u64,
    pub bad_snapshots_total: u64,
    pub bad_rows_total: u64,
    pub source_errors_total: u64,
    pub store_errors_total: u64,
    pub credits_left: Option<i64>,
    pub credits_spent: u64,
    /// Data time of the last snapshot and of the last cycle.
    pub last_snapshot_time: Option<i64>,
    pub last_cycle_time: Option<i64>,
    /// Wall time the last snapshot arrived.
    pub last_snapshot_at: Option<Instant>,
    /// The last source failure, cleared by the next snapshot.
    pub last_error: Option<String>,
    /// A replay that has no more snapshots.
    pub source_done: bool,
}

pub struct Shared {
    /// The latest cycle's GeoJSON without its opening brace (the handler prefixes the live
    /// `stale` member), with and without the sample fans.
    full: RwLock<Arc<Vec<u8>>>,
    light: RwLock<Arc<Vec<u8>>>,
    pub counters: Mutex<Counters>,
    /// The number of cycles published (long polls wait for it to pass theirs).
    published: tokio::sync::watch::Sender<u64>,
    /// A snapshot older than this (wall seconds) makes the service degraded and its forecasts stale.
    pub stale_after: Duration,
    pub page: String,
}

impl Shared {
    pub fn new(stale_after: Duration, page: String) -> Arc<Self> {
        let empty = Arc::new(br#""type":"FeatureCollection","cycle":null,"features":[]}"#.to_vec());
        Arc::new(Self {
            full: RwLock::new(empty.clone()),
            light: RwLock::new(empty),
            counters: Mutex::new(Counters::default()),
            published: tokio::sync::watch::channel(0).0,
            stale_after,
            page,
        })
    }

    /// Publishes a cycle's GeoJSON (each a JSON object's text).
    pub fn publish(&self, full: Vec<u8>, light: Vec<u8>) {
        let strip = |mut v: Vec<u8>| {
            debug_assert_eq!(v.first(), Some(&b'{'));
            v.remove(0);
            Arc::new(v)
        };
        *self.full.write().unwrap() = strip(full);
        *self.light.write().unwrap() = strip(light);
        self.published.send_modify(|n| *n += 1);
    }

    /// Why the service is degraded, if it is: a failing source, or no snapshot for too long.
    pub fn degraded(&self) -> Option<String> {
        let c = self.counters.lock().unwrap();
        if let Some(e) = &c.last_error {
            return Some(format!("source failing: {e}"));
        }
        if c.source_done {
            return None;
        }
        match c.last_snapshot_at {
            None => Some("no snapshot yet".into()),
            Some(t) if t.elapsed() > self.stale_after => Some(format!("no snapshot for {:.0} s", t.elapsed().as_secs_f64())),
            _ => None,
        }
    }
}

#[derive(serde::Deserialize)]
struct ForecastQuery {
    /// Leave out the sample fans (positions, means and bands only).
    fans: Option<bool>,
    /// Long poll: answer once a cycle newer than this one is published (or after `wait_s`).
    after: Option<u64>,
    wait_s: Option<f64>,
}

async fn forecasts(State(s): State<Arc<Shared>>, Query(q): Query<ForecastQuery>) -> Response {
    if let Some(after) = q.after {
        let mut rx = s.published.subscribe();
        let wait = Duration::from_secs_f64(q.wait_s.unwrap_or(20.0).clamp(0.0, 60.0));
        let _ = tokio::time::timeout(wait, rx.wait_for(|n| *n > after)).await;
    }
    let n = *s.published.borrow();
    let body = if q.fans == Some(false) { s.light.read().unwrap().clone() } else { s.full.read().unwrap().clone() };
    let stale = s.degraded().is_some();
    let mut out = Vec::with_capacity(body.len() + 48);
    out.extend_from_slice(format!("{{\"published\":{n},\"stale\":{stale},").as_bytes());
    out.extend_from_slice(&body);
    ([(header::CONTENT_TYPE, "application/geo+json"), (header::CACHE_CONTROL, "no-store")], out).into_response()
}

async fn healthz(State(s): State<Arc<Shared>>) -> Response {
    let c = s.counters.lock().unwrap().clone();
    let age = c.last_snapshot_at.map(|t| t.elapsed().as_secs_f64());
    let (code, status, reason) = match s.degraded() {
        None => (StatusCode::OK, "ok", None),
        Some(r) => (StatusCode::SERVICE_UNAVAILABLE, "degraded", Some(r)),
    };
    let body = serde_json::json!({
        "status": status,
        "reason": reason,
        "last_snapshot_time": c.last_snapshot_time,
        "last_snapshot_age_s": age,
        "last_cycle_time": c.last_cycle_time,
        "aircraft_tracked": c.aircraft_tracked,
        "replay_done": c.source_done,
    });
    (code, [(header::CONTENT_TYPE, "application/json")], body.to_string()).into_response()
}

/// Prometheus text exposition (version 0.0.4).
pub fn metrics_text(c: &Counters, degraded: bool) -> String {
    let mut o = String::new();
    let mut m = |name: &str, kind: &str, help: &str, v: f64| {
        o.push_str(&format!("# HELP tcfm_serve_{name} {help}\n# TYPE tcfm_serve_{name} {kind}\ntcfm_serve_{name} {v}\n"));
    };
    m("cycle_seconds_last", "gauge", "Wall seconds of the last forecast cycle.", c.last_cycle_seconds);
    m("cycle_seconds_sum", "counter", "Wall seconds of all forecast cycles.", c.cycle_seconds_sum);
    m("cycles_total", "counter", "Forecast cycles run.", c.cycles as f64);
    m("aircraft_tracked", "gauge", "Aircraft with state (heard within segment.max_gap_s).", c.aircraft_tracked as f64);
    m("aircraft_forecast", "gauge", "Aircraft forecast in the last cycle.", c.aircraft_forecast as f64);
    m("track_points", "gauge", "Cleaned points held in the aircraft's open runs.", c.track_points as f64);
    m("forecasts_total", "counter", "Aircraft forecasts made.", c.forecasts_total as f64);
    m("conflicts", "gauge", "Aircraft pairs with a chance of losing separation in the last cycle.", c.conflicts as f64);
    m("snapshots_total", "counter", "State-vector snapshots taken in.", c.snapshots_total as f64);
    m("bad_snapshots_total", "counter", "Snapshots skipped as unreadable.", c.bad_snapshots_total as f64);
    m("bad_rows_total", "counter", "State vectors skipped as malformed.", c.bad_rows_total as f64);
    m("source_errors_total", "counter", "Failed polls of the source (after the poller's retries).", c.source_errors_total as f64);
    m("store_errors_total", "counter", "Forecast-store writes that failed.", c.store_errors_total as f64);
    m("api_credits_spent", "counter", "OpenSky API credits spent.", c.credits_spent as f64);
    if let Some(left) = c.credits_left {
        m("api_credits_left", "gauge", "OpenSky API credits left (X-Rate-Limit-Remaining).", left as f64);
    }
    m("degraded", "gauge", "1 while the source fails or is silent.", degraded as u8 as f64);
    o
}

async fn metrics(State(s): State<Arc<Shared>>) -> Response {
    let degraded = s.degraded().is_some();
    let c = s.counters.lock().unwrap().clone();
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], metrics_text(&c, degraded)).into_response()
}

async fn page(State(s): State<Arc<Shared>>) -> Html<String> {
    Html(s.page.clone())
}

/// Binds `listen` (an error here names the address) and serves on a thread of its own.
pub fn start(listen: SocketAddr, shared: Arc<Shared>) -> Result<SocketAddr> {
    let std_listener = std::net::TcpListener::bind(listen).with_context(|| format!("listening on {listen}"))?;
    std_listener.set_nonblocking(true)?;
    let addr = std_listener.local_addr()?;
    let app = Router::new()
        .route("/", get(page))
        .route("/api/forecasts", get(forecasts))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .with_state(shared);
    std::thread::Builder::new().name("http".into()).spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("a tokio runtime");
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(std_listener).expect("a bound listener");
            if let Err(e) = axum::serve(listener, app).await {
                tracing::error!("HTTP server stopped: {e}");
            }
        });
    })?;
    Ok(addr)
}
