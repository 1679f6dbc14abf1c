//! `pipeline bench etl`: the whole ETL (ingest → window) in a child process, timed, with the
//! child's peak RSS, optionally on the input replicated N times to see how memory scales.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use flate2::write::GzEncoder;

use crate::opensky::record::{icao_hex, StateRow};
use crate::opensky::source::{collect_sources, for_each_csv, read_source, SourceKind};

const HEADER: &str =
    "time,icao24,lat,lon,velocity,heading,vertrate,callsign,onground,alert,spi,squawk,baroaltitude,geoaltitude,lastposupdate,lastcontact";

fn fmt_f(v: f64) -> String {
    if v.is_nan() {
        String::new()
    } else {
        format!("{v}")
    }
}

fn fmt_b(v: Option<bool>) -> &'static str {
    match v {
        Some(true) => "True",
        Some(false) => "False",
        None => "",
    }
}

/// Writes rows as an OpenSky-style CSV line (the dump's header order).
pub fn write_csv_row(w: &mut impl Write, r: &StateRow) -> std::io::Result<()> {
    writeln!(
        w,
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        r.time,
        icao_hex(r.icao24),
        fmt_f(r.lat),
        fmt_f(r.lon),
        fmt_f(r.velocity),
        fmt_f(r.heading),
        fmt_f(r.vertrate),
        r.callsign.map(|c| format!("{:<8}", c.as_str())).unwrap_or_default(),
        fmt_b(r.onground),
        fmt_b(r.alert),
        fmt_b(r.spi),
        r.squawk.map(|c| c.as_str().to_string()).unwrap_or_default(),
        fmt_f(r.baroaltitude),
        fmt_f(r.geoaltitude),
        fmt_f(r.lastposupdate),
        fmt_f(r.lastcontact),
    )
}

/// Copies of every input file, copy k shifted by k weeks, as `.csv.gz` in `dir`.
fn replicate(files: &[PathBuf], scale: usize, dir: &Path) -> Result<u64> {
    std::fs::create_dir_all(dir)?;
    let mut n = 0u64;
    for (i, f) in files.iter().enumerate() {
        let mut rows = Vec::new();
        read_source(f, &mut |r| rows.push(r)).with_context(|| format!("reading {}", f.display()))?;
        for k in 0..scale {
            let shift = (k as i64) * 7 * 86_400;
            let out = std::fs::File::create(dir.join(format!("copy{k:03}_{i:05}.csv.gz")))?;
            let mut gz = std::io::BufWriter::new(GzEncoder::new(out, flate2::Compression::fast()));
            writeln!(gz, "{HEADER}")?;
            for r in &rows {
                let mut r = r.clone();
                r.time += shift;
                r.lastposupdate += shift as f64;
                r.lastcontact += shift as f64;
                write_csv_row(&mut gz, &r)?;
                n += 1;
            }
            gz.into_inner().map_err(|e| e.into_error())?.finish()?;
        }
    }
    Ok(n)
}

pub fn etl(input: &[PathBuf], scale: usize, repeat: usize) -> Result<()> {
    let files = collect_sources(input)?.files;
    if files.is_empty() {
        bail!("no input files under {input:?}");
    }
    let tmp = std::env::temp_dir().join(format!("tcfm-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    let (inputs, rows) = if scale > 1 {
        let dir = tmp.join("input");
        let n = replicate(&files, scale, &dir)?;
        (vec![dir], n)
    } else {
        let mut n = 0u64;
        for f in &files {
            read_source(f, &mut |_| n += 1)?;
        }
        (input.to_vec(), n)
    };
    let exe = std::env::current_exe()?;
    let mut walls = Vec::new();
    let mut peaks = Vec::new();
    let mut last_out = String::new();
    for i in 0..repeat.max(1) {
        let work = tmp.join(format!("work{i}"));
        let peak = tmp.join(format!("peak{i}"));
        let t0 = Instant::now();
        let out = Command::new(&exe)
            .arg("--no-progress")
            .arg("--peak-mem-file")
            .arg(&peak)
            .args(["run", "forecast", "--until", "window", "--workdir"])
            .arg(&work)
            .arg("--input")
            .args(&inputs)
            .output()?;
        let wall = t0.elapsed().as_secs_f64();
        if !out.status.success() {
            bail!("ETL run failed: {}", String::from_utf8_lossy(&out.stderr));
        }
        last_out = String::from_utf8_lossy(&out.stdout).into_owned();
        walls.push(wall);
        peaks.push(std::fs::read_to_string(&peak).ok().and_then(|s| s.trim().parse::<u64>().ok()).unwrap_or(0));
        let _ = std::fs::remove_dir_all(&work);
    }
    let run_files = collect_sources(&inputs)?.files;
    let mut floors = Vec::new();
    for _ in 0..repeat.max(1) {
        floors.push(floor(&run_files)?);
    }
    let traffic = if scale == 1 { traffic_etl(input) } else { None };
    let _ = std::fs::remove_dir_all(&tmp);
    walls.sort_by(f64::total_cmp);
    floors.sort_by(f64::total_cmp);
    let median = walls[walls.len() / 2];
    let floor_median = floors[floors.len() / 2];
    let peak = peaks.iter().copied().max().unwrap_or(0);
    print!("{last_out}");
    println!(
        "bench etl: {} files ×{scale}, {rows} rows: wall {median:.3} s median of {} (min {:.3} s), {:.0} rows/s, peak RSS {:.1} MiB",
        files.len(),
        walls.len(),
        walls[0],
        rows as f64 / median,
        peak as f64 / (1024.0 * 1024.0)
    );
    println!("bench etl: floor (the same files decompressed and split into CSV records, nothing else, one core) {floor_median:.3} s median: ours is {:.2}× the floor", median / floor_median);
    match traffic {
        Some(Ok((secs, line))) => println!("bench etl: {line}\nbench etl: traffic {secs:.3} s: ours is {:.1}× faster", secs / median),
        Some(Err(why)) => println!("bench etl: traffic's run failed: {why}"),
        None if scale == 1 => println!("bench etl: {} cannot import the traffic library (not installed, or traffic 2.13 beside pandas 3; set TCFM_TRAFFIC_PYTHON): no comparison", traffic_python()),
        None => println!("bench etl: traffic is compared at --scale 1 only"),
    }
    Ok(())
}

/// Decompression and CSV record splitting alone, over the files the run reads: what no ETL of
/// these files can beat on one core.
fn floor(files: &[PathBuf]) -> Result<f64> {
    let t0 = Instant::now();
    let mut records = 0u64;
    for f in files {
        if SourceKind::of(f) == Some(SourceKind::ApiJson) {
            let v: serde_json::Value = serde_json::from_slice(&std::fs::read(f)?)?;
            records += v["states"].as_array().map_or(0, |a| a.len() as u64);
            continue;
        }
        for_each_csv(f, &mut |_, r| {
            let mut rd = csv::ReaderBuilder::new().flexible(true).buffer_capacity(1 << 16).from_reader(r);
            let mut rec = csv::ByteRecord::new();
            while rd.read_byte_record(&mut rec)? {
                records += 1;
            }
            Ok(())
        })
        .with_context(|| format!("floor: reading {}", f.display()))?;
    }
    std::hint::black_box(records);
    Ok(t0.elapsed().as_secs_f64())
}

fn traffic_python() -> String {
    std::env::var("TCFM_TRAFFIC_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// The same ETL done with the traffic library (`benches/traffic_etl.py`, embedded), when a
/// python that imports traffic is found: its wall time and its own summary line.
fn traffic_etl(input: &[PathBuf]) -> Option<Result<(f64, String)>> {
    let py = traffic_python();
    // The import the script makes: traffic 2.13 installs beside pandas 3 but cannot import with it.
    let ok = Command::new(&py).args(["-c", "from traffic.core import Traffic"]).output().is_ok_and(|o| o.status.success());
    if !ok {
        return None;
    }
    Some((|| {
        let [dir] = input else { bail!("the traffic script reads one folder of hourly dumps, not {} inputs", input.len()) };
        let script = std::env::temp_dir().join(format!("tcfm-traffic-etl-{}.py", std::process::id()));
        std::fs::write(&script, include_str!("../benches/traffic_etl.py"))?;
        let t0 = Instant::now();
        let out = Command::new(&py).arg(&script).arg(dir).output();
        let secs = t0.elapsed().as_secs_f64();
        let _ = std::fs::remove_file(&script);
        let out = out?;
        if !out.status.success() {
            bail!("{}", crate::engine::util::excerpt(&String::from_utf8_lossy(&out.stderr), 400));
        }
        let line = String::from_utf8_lossy(&out.stdout).lines().last().unwrap_or_default().to_string();
        // Its own total leaves out python's start and traffic's import (seconds of their own).
        let total = line.rsplit("total ").next().and_then(|t| t.trim_end_matches(" s").trim().parse::<f64>().ok());
        Ok((total.unwrap_or(secs), line))
    })())
}

/// The median of timed runs after dropping the first (warm-up).
fn median_after_warmup(mut t: Vec<f64>) -> f64 {
    t.remove(0);
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// `pipeline bench models`: one training step (2 × 32 windows, Adam) and sampling at the
/// paper's size on the given device, on random windows (speed does not depend on values).
pub fn models(device_name: &str, repeat: usize, dim: usize, fused_training_only: bool) -> Result<Vec<(&'static str, f64)>> {
    use crate::engine::models::unet::UnetConfig;
    let mut ours = Vec::new();
    let kind = crate::engine::util::parse_serde_name::<crate::engine::models::DeviceKind>("device", device_name)?;
    let device = kind.device()?;
    let cfg = UnetConfig { dim, ..UnetConfig::default() };
    // The fused CPU training path (what `pipeline run` trains with on flex).
    if kind.fused() {
        ours.push(("train_step_2x32", fused_training(&cfg, &device, device_name, repeat)));
    }
    if fused_training_only {
        return Ok(ours);
    }
    let (net, ms) = burn_training(&cfg, &device, device_name, repeat);
    if !kind.fused() {
        ours.push(("train_step_2x32", ms));
    }
    ours.extend(sampling(&net, kind.fused(), &device, device_name, repeat));
    Ok(ours)
}

/// The fused training step's median (ms), and two models trained one after the other against
/// side by side in one shared pool (what `models::train::train_models` does).
fn fused_training(cfg: &crate::engine::models::unet::UnetConfig, device: &burn::prelude::Device, device_name: &str, repeat: usize) -> f64 {
    use crate::engine::models::cfm::Cfm;
    use crate::engine::models::objective::{masked_mse_host, Objective};
    use crate::engine::models::unet::{Adam, Batch, ConditionalUnet1d, FlatParams, FusedUnet};
    use rand::SeedableRng;
    let obj = Cfm::default();
    // `steps` fused training steps of one model from `seed`, each step's wall time.
    let run = |steps: usize, seed: u64| -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let template = ConditionalUnet1d::new_seeded(cfg, device, seed);
        let flat = FlatParams::of(&template);
        let mut fused = FusedUnet::new(&template, &flat);
        let mut params = flat.values;
        let mut adam = Adam::new(params.len(), 1e-8);
        let mut times = Vec::new();
        for _ in 0..steps {
            let t0 = Instant::now();
            fused.load(&params);
            let mut grads = vec![0f32; params.len()];
            for _ in 0..2 {
                let hist = crate::engine::models::noise::randn(&mut rng, 32 * 10 * 3);
                let x1 = crate::engine::models::noise::randn(&mut rng, 32 * 60 * 3);
                let d = obj.draw(&x1, [32, 60, 3], None, &mut rng);
                let batch = Batch { t: &d.t, x: &d.xt, h: 60, tokens: &hist, n_tokens: 10, lengths: None, global: &[] };
                let (_, g) = fused.forward_backward(&batch, |out| masked_mse_host(out, &d.target, None, 0.5).1);
                grads.iter_mut().zip(&g).for_each(|(a, v)| *a += v);
            }
            adam.update(&mut params, &grads, 2e-4);
            times.push(t0.elapsed().as_secs_f64());
        }
        times
    };
    let dim = cfg.dim;
    let n = repeat.max(1) + 1;
    let ms = median_after_warmup(run(n, 0)) * 1e3;
    println!(
        "bench models [{device_name}, dim {dim}, fused training]: training step (2 × 32 windows, Adam): {ms:.1} ms (median of {})",
        repeat.max(1)
    );
    let t0 = Instant::now();
    run(n, 1);
    run(n, 2);
    let one_by_one = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    {
        use rayon::prelude::*;
        [1u64, 2].par_iter().with_max_len(1).for_each(|&seed| drop(run(n, seed)));
    }
    let side = t1.elapsed().as_secs_f64();
    println!("bench models [{device_name}, dim {dim}, fused training]: two models × {n} steps: one after the other {one_by_one:.2} s, side by side {side:.2} s ({:.2}× faster)", one_by_one / side);
    ms
}

/// burn's autodiff training step: the trained network (for the sampling timings) and the
/// step's median in ms.
fn burn_training(
    cfg: &crate::engine::models::unet::UnetConfig,
    device: &burn::prelude::Device,
    device_name: &str,
    repeat: usize,
) -> (crate::engine::models::unet::ConditionalUnet1d, f64) {
    use crate::engine::models::cfm::Cfm;
    use crate::engine::models::objective::Objective;
    use crate::engine::models::unet::ConditionalUnet1d;
    use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams};
    use burn::prelude::*;
    use rand::SeedableRng;
    let ad = device.clone().autodiff();
    let mut net = ConditionalUnet1d::new_seeded(cfg, &ad, 0);
    let mut optim = AdamConfig::new().init();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let obj = Cfm::default();
    let mut times = Vec::new();
    for _ in 0..repeat.max(1) + 1 {
        let t0 = Instant::now();
        let mut acc = GradientsAccumulator::new();
        for _ in 0..2 {
            let (h, f) = (rand3(&mut rng, [32, 10, 3], &ad), rand3(&mut rng, [32, 60, 3], &ad));
            let loss = obj.loss(&net, f, &crate::engine::models::unet::Cond::tokens(h), None, &mut rng) / 2.0;
            let g = GradientsParams::from_grads(loss.backward(), &net);
            acc.accumulate(&net, g);
        }
        net = optim.step(2e-4, net, acc.grads());
        times.push(t0.elapsed().as_secs_f64());
    }
    let ms = median_after_warmup(times) * 1e3;
    println!(
        "bench models [{device_name}, dim {}, burn training]: training step (2 × 32 windows, Adam): {ms:.1} ms (median of {})",
        cfg.dim,
        repeat.max(1)
    );
    (net.valid(), ms)
}

/// A random (a × b × c) tensor.
fn rand3(rng: &mut rand_chacha::ChaCha8Rng, s: [usize; 3], d: &burn::prelude::Device) -> burn::prelude::Tensor<3> {
    crate::engine::models::noise::tensor3(crate::engine::models::noise::randn(rng, s[0] * s[1] * s[2]), s, d)
}

/// 1- and 100-step sampling of one window on the fused path (on the CPU) and burn's; the first
/// path's timings are this build's figures.
fn sampling(
    inf: &crate::engine::models::unet::ConditionalUnet1d,
    fused: bool,
    device: &burn::prelude::Device,
    device_name: &str,
    repeat: usize,
) -> Vec<(&'static str, f64)> {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut ours = Vec::new();
    let fast = crate::engine::models::unet::FastUnet::new(inf);
    let paths: Vec<(&str, &dyn crate::engine::models::unet::Denoiser)> =
        if fused { vec![("fused", &fast), ("burn", inf)] } else { vec![("burn", inf)] };
    let paths_first = paths[0].0;
    for (path, denoiser) in paths {
        for (k, steps) in [(10usize, 1usize), (1, 1), (10, 100)] {
            let mut t = Vec::new();
            for _ in 0..(if steps > 1 { 2 } else { 5 * repeat.max(1) + 1 }) {
                let h = rand3(&mut rng, [1, 10, 3], device);
                let t0 = Instant::now();
                let x = crate::engine::models::cfm::cfm_sample(
                    denoiser,
                    Default::default(),
                    denoiser.encode(&crate::engine::models::unet::Cond::tokens(h).repeat_each(k)),
                    1,
                    60,
                    k,
                    steps,
                    &mut rng,
                    None,
                    device,
                );
                let _ = x.into_data();
                t.push(t0.elapsed().as_secs_f64());
            }
            if t.len() > 1 {
                t.remove(0);
            }
            t.sort_by(f64::total_cmp);
            println!(
                "bench models [{device_name}, {path} sampling]: {k} samples, {steps} Euler steps, one window: {:.1} ms (median of {})",
                t[t.len() / 2] * 1e3,
                t.len()
            );
            if path == paths_first {
                ours.push((
                    match (k, steps) {
                        (10, 1) => "forecast_euler1_10samples",
                        (1, 1) => "forecast_euler1_1sample",
                        _ => "forecast_euler100_10samples",
                    },
                    t[t.len() / 2] * 1e3,
                ));
            }
        }
    }
    ours
}

/// A python that imports torch: $TCFM_TORCH_PYTHON, the tools README's venv, or python3.
fn torch_python() -> Option<PathBuf> {
    let home = std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/torchenv/bin/python"));
    std::env::var_os("TCFM_TORCH_PYTHON").map(PathBuf::from).into_iter().chain(home).chain([PathBuf::from("python3")]).find(|p| {
        Command::new(p)
            .args(["-c", "import torch"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    })
}

/// Runs the PyTorch reference with 1 and 2 threads right after our figures and prints each
/// figure beside PyTorch's best, with the ratio (> 1: ours is faster).
pub fn beside_torch(ours: &[(&'static str, f64)], script: &Path, dim: usize, repeat: usize) {
    let Some(python) = (script.exists()).then(torch_python).flatten() else {
        println!("bench models: no PyTorch reference (needs {} and a python with torch; see its header)", script.display());
        return;
    };
    let mut best: std::collections::HashMap<String, f64> = std::collections::HashMap::new();
    for threads in [1, 2] {
        let out = Command::new(&python)
            .arg(script)
            .args([
                "--threads",
                &threads.to_string(),
                "--dim",
                &dim.to_string(),
                "--reps",
                &(2 * repeat.max(1)).to_string(),
                "--reps100",
                "2",
            ])
            .output();
        let Ok(out) = out.map(|o| String::from_utf8_lossy(&o.stdout).into_owned()) else { continue };
        for line in out.lines() {
            let f: Vec<&str> = line.split_whitespace().collect();
            // "<name> <median> <min> <max>" in ms.
            if let (Some(name), Some(Ok(ms))) = (f.first(), f.get(1).map(|v| v.parse::<f64>())) {
                let e = best.entry(name.to_string()).or_insert(f64::INFINITY);
                *e = e.min(ms);
            }
        }
    }
    println!("\n| dim {dim} | ours (ms) | PyTorch, best of 1 and 2 threads (ms) | ratio (PyTorch / ours) |\n|---|---|---|---|");
    for (name, ms) in ours {
        if let Some(t) = best.get(*name) {
            println!("| {name} | {ms:.1} | {t:.1} | {:.2}× |", t / ms);
        }
    }
}
