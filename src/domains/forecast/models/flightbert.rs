//! A FlightBERT-style baseline (after FlightBERT++): binary-encoded inputs, a transformer
//! encoder over the history, and all future steps predicted at once as binary-encoded
//! differences, trained with binary cross-entropy.
//!
//! Encoding per history step (81 bits): lon + 180 and lat + 90 at 0.001° (19 and 18 bits,
//! offset so that negative longitudes and latitudes work, unlike the original), altitude in
//! 10 m units (11 bits, clamped to 0..20,470 m), and the velocities derived from consecutive
//! positions, east/north/up in m/s (sign + 10 bits each). Target per future step (24 bits): the
//! change of the quantised lon, lat (0.001°) and altitude (10 m) since the previous step, sign +
//! 7 bits each; a change that does not fit is coded as 0, as in FlightBERT++. Decoding
//! (`FlightBertDecode`) turns each step's bit probabilities into a change, by FlightBERT++'s
//! thresholds at 0.5 or as the change's expected value, and sums the changes from the last
//! observed position.

use burn::module::Module;
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput};
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::softplus;
use geo::{Bearing, Distance, Geodesic, Point};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Forecaster, Pos};

pub const IN_BITS: usize = 19 + 18 + 11 + 3 * 11;
pub const OUT_BITS: usize = 3 * 8;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FlightBertConfig {
    pub d_model: usize,
    pub n_heads: usize,
    pub n_layers: usize,
    pub d_ff: usize,
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub seed: u64,
    /// Validation ADE (km, on up to 256 validation windows) every this many steps; 0: none,
    /// the last weights are kept. ADE, not the training BCE: a lower BCE on the validation
    /// windows went with a worse ADE on the test flights (savan + ga, 1,000 vs 400 steps).
    pub val_every: usize,
    /// With validation: stop once this many validations in a row have not lowered the best by
    /// 0.1 %, and keep the best validation's weights (0: train every step, still keep the best).
    pub patience: usize,
    /// How the bit probabilities become changes (validation scores the forecasts so decoded).
    pub decode: FlightBertDecode,
}

/// How a step's bit probabilities become a change of longitude, latitude and altitude.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum FlightBertDecode {
    /// Every bit thresholded at 0.5 (FlightBERT++). Where the network is unsure of a bit it
    /// decodes as 0, so a feature whose changes are mostly 0 (the altitude in level flight)
    /// decodes as no change at all.
    #[default]
    Thresholds,
    /// Each change as its expected value under the bits' probabilities, taken as independent:
    /// (1 − 2·p_sign)·Σ p_i·2^i. Smooth where thresholds jump a whole bit; on the altitude the
    /// small probabilities of its high bits add up to a drift over the 60 steps.
    Expected,
    /// Expected values on longitude and latitude, thresholds on the altitude: the decoding
    /// chosen on the savan + ga validation flights (docs/log.md, 2026-12-24).
    ExpectedHorizontal,
}

impl FlightBertDecode {
    fn expected(self, feature: usize) -> bool {
        match self {
            Self::Thresholds => false,
            Self::Expected => true,
            Self::ExpectedHorizontal => feature < 2,
        }
    }
}

impl Default for FlightBertConfig {
    fn default() -> Self {
        Self {
            d_model: 64,
            n_heads: 4,
            n_layers: 2,
            d_ff: 128,
            steps: 400,
            batch_size: 64,
            lr: 1e-3,
            seed: 0,
            val_every: 0,
            patience: 0,
            decode: FlightBertDecode::Thresholds,
        }
    }
}

impl FlightBertConfig {
    /// What the trained weights depend on: every field but `decode`, which chooses the weights
    /// kept only through validation (`val_every > 0`). So without validation a new decoding
    /// retrains nothing, and the fingerprint is the one the config had before `decode` existed.
    pub fn training_part(&self) -> impl Serialize + '_ {
        struct Weights<'a>(&'a FlightBertConfig);
        impl Serialize for Weights<'_> {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                use serde::ser::SerializeStruct;
                let c = self.0;
                let mut st = s.serialize_struct("FlightBertConfig", 10)?;
                st.serialize_field("d_model", &c.d_model)?;
                st.serialize_field("n_heads", &c.n_heads)?;
                st.serialize_field("n_layers", &c.n_layers)?;
                st.serialize_field("d_ff", &c.d_ff)?;
                st.serialize_field("steps", &c.steps)?;
                st.serialize_field("batch_size", &c.batch_size)?;
                st.serialize_field("lr", &c.lr)?;
                st.serialize_field("seed", &c.seed)?;
                st.serialize_field("val_every", &c.val_every)?;
                st.serialize_field("patience", &c.patience)?;
                st.end()
            }
        }
        #[derive(Serialize)]
        #[serde(untagged)]
        enum Part<'a> {
            Weights(Weights<'a>),
            Validated(Weights<'a>, FlightBertDecode),
        }
        // FlightBERT++'s thresholds validated as before the option existed.
        if self.val_every > 0 && self.decode != FlightBertDecode::Thresholds {
            Part::Validated(Weights(self), self.decode)
        } else {
            Part::Weights(Weights(self))
        }
    }
}

fn bits(v: u64, n: usize, out: &mut Vec<f32>) {
    for i in (0..n).rev() {
        out.push(((v >> i) & 1) as f32);
    }
}

fn signed(v: i64, mag_bits: usize, out: &mut Vec<f32>) {
    let max = (1i64 << mag_bits) - 1;
    let (s, m) = if v.abs() > max { (0, 0) } else { ((v < 0) as u64, v.unsigned_abs()) };
    out.push(s as f32);
    bits(m, mag_bits, out);
}

fn decode_signed(b: &[f32]) -> i64 {
    let m = b[1..].iter().fold(0i64, |acc, x| (acc << 1) | (*x > 0.5) as i64);
    if b[0] > 0.5 {
        -m
    } else {
        m
    }
}

/// The change's expected value under independent bit probabilities (sign bit first, then the
/// magnitude's bits from the highest).
fn expected_signed(b: &[f32]) -> f64 {
    let m = b[1..].iter().fold(0.0, |acc, p| 2.0 * acc + *p as f64);
    (1.0 - 2.0 * b[0] as f64) * m
}

/// Quantised (lon, lat, alt) as FlightBERT codes them.
pub fn quantise(p: &Pos) -> [i64; 3] {
    [((p[0] + 180.0) * 1000.0).round() as i64, ((p[1] + 90.0) * 1000.0).round() as i64, (p[2] / 10.0).round().clamp(0.0, 2047.0) as i64]
}

/// The 81-bit code of every history step (velocities from the step before; zero for the first).
pub fn encode_history(h: &[Pos], step_s: f64) -> Vec<f32> {
    let mut out = Vec::with_capacity(h.len() * IN_BITS);
    for (i, p) in h.iter().enumerate() {
        let q = quantise(p);
        bits(q[0].clamp(0, (1 << 19) - 1) as u64, 19, &mut out);
        bits(q[1].clamp(0, (1 << 18) - 1) as u64, 18, &mut out);
        bits(q[2] as u64, 11, &mut out);
        let (vx, vy, vz) = if i == 0 {
            (0.0, 0.0, 0.0)
        } else {
            let (a, b) = (Point::new(h[i - 1][0], h[i - 1][1]), Point::new(p[0], p[1]));
            let d = Geodesic.distance(a, b);
            let az = Geodesic.bearing(a, b).to_radians();
            (d * az.sin() / step_s, d * az.cos() / step_s, (p[2] - h[i - 1][2]) / step_s)
        };
        for v in [vx, vy, vz] {
            signed(v.round() as i64, 10, &mut out);
        }
    }
    out
}

/// The 24-bit differential code of every future step.
pub fn encode_future(last: &Pos, fut: &[Pos]) -> Vec<f32> {
    let mut out = Vec::with_capacity(fut.len() * OUT_BITS);
    let mut prev = quantise(last);
    for p in fut {
        let q = quantise(p);
        for f in 0..3 {
            signed(q[f] - prev[f], 7, &mut out);
        }
        prev = q;
    }
    out
}

/// Decodes per-step bit probabilities back to positions.
pub fn decode_future(last: &Pos, probs: &[f32], steps: usize, decode: FlightBertDecode) -> Vec<Pos> {
    // Start from the exact last position; only the changes are quantised.
    let mut cur = [last[0], last[1], last[2]];
    let mut out = Vec::with_capacity(steps);
    for j in 0..steps {
        let b = &probs[j * OUT_BITS..(j + 1) * OUT_BITS];
        let d: [f64; 3] = std::array::from_fn(|f| {
            let bits = &b[8 * f..8 * (f + 1)];
            if decode.expected(f) {
                expected_signed(bits)
            } else {
                decode_signed(bits) as f64
            }
        });
        cur = [cur[0] + d[0] / 1000.0, cur[1] + d[1] / 1000.0, cur[2] + d[2] * 10.0];
        out.push([(cur[0] + 180.0).rem_euclid(360.0) - 180.0, cur[1], cur[2]]);
    }
    out
}

#[derive(Module, Debug)]
pub struct FlightBert {
    embed: Linear,
    pos: Embedding,
    encoder: TransformerEncoder,
    head: Linear,
    future: usize,
}

impl FlightBert {
    pub fn new(cfg: &FlightBertConfig, history: usize, future: usize, device: &Device) -> Self {
        Self {
            embed: LinearConfig::new(IN_BITS, cfg.d_model).init(device),
            pos: EmbeddingConfig::new(history, cfg.d_model).init(device),
            encoder: TransformerEncoderConfig::new(cfg.d_model, cfg.d_ff, cfg.n_heads, cfg.n_layers).with_dropout(0.0).init(device),
            head: LinearConfig::new(cfg.d_model, future * OUT_BITS).init(device),
            future,
        }
    }

    /// Logits (B, future·24) for histories (B, T, 81).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let [b, t, _] = x.dims();
        let device = x.device();
        let ids = Tensor::<1, Int>::arange(0..t as i64, &device).reshape([1, t]).repeat_dim(0, b);
        let h = self.embed.forward(x) + self.pos.forward(ids);
        let h = self.encoder.forward(TransformerEncoderInput::new(h));
        let pooled: Tensor<2> = h.mean_dim(1).reshape([b, self.pos.weight.dims()[1]]);
        self.head.forward(pooled)
    }
}

/// Binary cross-entropy from logits: mean(softplus(z) − y·z).
pub fn bce_logits(z: Tensor<2>, y: Tensor<2>) -> Tensor<1> {
    (softplus(z.clone(), 1.0) - y * z).mean()
}

pub struct FlightBertForecaster {
    pub net: FlightBert,
    pub device: Device,
    pub decode: FlightBertDecode,
}

/// What a FlightBERT-style training did: the loss per step, the validation losses, and the
/// step whose weights were kept.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct FlightBertFit {
    pub curve: Vec<f64>,
    /// (step, validation ADE in km), when validation ran.
    pub validation: Vec<(usize, f64)>,
    /// Steps trained to the kept weights (the best validation's, or the last).
    pub kept_step: usize,
}

/// Trains on raw windows; with `cfg.val_every > 0` the validation windows choose the weights
/// kept (the best validation loss) and, with `cfg.patience`, when to stop.
pub fn train_flightbert(
    cfg: &FlightBertConfig,
    hist: &[Vec<Pos>],
    fut: &[Vec<Pos>],
    val: (&[Vec<Pos>], &[Vec<Pos>]),
    step_s: f64,
    device: &Device,
) -> anyhow::Result<(FlightBertForecaster, FlightBertFit)> {
    anyhow::ensure!(!hist.is_empty(), "no training windows");
    let ad = device.clone().autodiff();
    let (t, h) = (hist[0].len(), fut[0].len());
    let xs: Vec<Vec<f32>> = hist.iter().map(|x| encode_history(x, step_s)).collect();
    let ys: Vec<Vec<f32>> = hist.iter().zip(fut).map(|(x, f)| encode_future(&x[x.len() - 1], f)).collect();
    // The validation windows, evenly spaced over the split.
    let validate = cfg.val_every > 0 && !val.0.is_empty();
    let n_val = val.0.len().min(256);
    let pick: Vec<usize> = (0..n_val).map(|i| i * val.0.len() / n_val.max(1)).collect();
    let (vh, vf): (Vec<Vec<Pos>>, Vec<Vec<Pos>>) = pick.iter().map(|&i| (val.0[i].clone(), val.1[i].clone())).unzip();
    let mut net = crate::engine::models::seeded_init(&ad, cfg.seed, || FlightBert::new(cfg, t, h, &ad));
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let mut fit = FlightBertFit { curve: Vec::with_capacity(cfg.steps), ..Default::default() };
    let mut best: Option<FlightBert> = None;
    let mut vals = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    for step in 0..cfg.steps {
        let idx: Vec<usize> = (0..cfg.batch_size).map(|_| rng.random_range(0..xs.len())).collect();
        let xb: Vec<f32> = idx.iter().flat_map(|&i| xs[i].iter().copied()).collect();
        let yb: Vec<f32> = idx.iter().flat_map(|&i| ys[i].iter().copied()).collect();
        let x = Tensor::<3>::from_data(TensorData::new(xb, [idx.len(), t, IN_BITS]), &ad);
        let y = Tensor::<2>::from_data(TensorData::new(yb, [idx.len(), h * OUT_BITS]), &ad);
        let loss = bce_logits(net.forward(x), y);
        let v = loss.clone().into_scalar::<f32>() as f64;
        anyhow::ensure!(v.is_finite(), "flightbert training loss became {v} at step {step}");
        fit.curve.push(v);
        let g = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(cfg.lr, net, g);
        let done = step + 1;
        if validate && (done % cfg.val_every == 0 || done == cfg.steps) {
            let fc = FlightBertForecaster { net: net.valid(), device: device.clone(), decode: cfg.decode };
            let vl = validation_ade_km(&fc, &vh, &vf, step_s)?;
            anyhow::ensure!(vl.is_finite(), "flightbert validation ADE became {vl} at step {done}");
            fit.validation.push((done, vl));
            vals.push(vl);
            // The U-Nets' rule (see `TrainConfig::plateaued`): a best must be 0.1 % better.
            let since_best = crate::engine::models::train::since_best_validation(&vals).unwrap_or(0);
            if since_best == 0 {
                best = Some(fc.net);
                fit.kept_step = done;
            }
            if cfg.patience > 0 && since_best >= cfg.patience {
                break;
            }
        }
    }
    let net = match best {
        Some(b) => b,
        None => {
            fit.kept_step = fit.curve.len();
            net.valid()
        }
    };
    Ok((FlightBertForecaster { net, device: device.clone(), decode: cfg.decode }, fit))
}

/// The forecasts' ADE (km) on the given windows, as the evaluation scores it.
pub fn validation_ade_km(fc: &FlightBertForecaster, hist: &[Vec<Pos>], fut: &[Vec<Pos>], step_s: f64) -> anyhow::Result<f64> {
    let h = fut.first().map_or(0, |f| f.len());
    let preds: Vec<Vec<Pos>> = fc.forecast_batch(hist, h, step_s, 1, 0)?.into_iter().map(|mut k| k.swap_remove(0)).collect();
    Ok(crate::domains::forecast::metrics::ade_km(&preds, fut))
}

impl Forecaster for FlightBertForecaster {
    fn name(&self) -> String {
        "flightbert".into()
    }
    fn deterministic(&self) -> bool {
        true
    }
    fn forecast(&self, history: &[Pos], future: usize, step_s: f64, k: usize, seed: u64) -> anyhow::Result<Vec<Vec<Pos>>> {
        Ok(self.forecast_batch(&[history.to_vec()], future, step_s, k, seed)?.swap_remove(0))
    }
    fn forecast_batch(
        &self,
        histories: &[Vec<Pos>],
        future: usize,
        step_s: f64,
        _k: usize,
        _seed: u64,
    ) -> anyhow::Result<Vec<Vec<Vec<Pos>>>> {
        let mut out = Vec::with_capacity(histories.len());
        for chunk in histories.chunks(256) {
            let t = chunk[0].len();
            let x: Vec<f32> = chunk.iter().flat_map(|h| encode_history(h, step_s)).collect();
            let x = Tensor::<3>::from_data(TensorData::new(x, [chunk.len(), t, IN_BITS]), &self.device);
            let p: Vec<f32> = burn::tensor::activation::sigmoid(self.net.forward(x))
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| anyhow::anyhow!("reading FlightBERT-style outputs from the device: {e:?}"))?;
            for (i, h) in chunk.iter().enumerate() {
                let per = future * OUT_BITS;
                out.push(vec![decode_future(&h[t - 1], &p[i * per..(i + 1) * per], future, self.decode)]);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn differential_code_round_trips_on_a_real_track_west_and_south() {
        // Negative longitudes and latitudes (the original encoding could not hold them).
        let last = [-77.0369, -12.0464, 3048.0];
        let fut: Vec<Pos> = (1..=60).map(|j| [-77.0369 + 0.01 * j as f64, -12.0464 - 0.004 * j as f64, 3048.0 + 50.0 * j as f64]).collect();
        let code = encode_future(&last, &fut);
        assert_eq!(code.len(), 60 * OUT_BITS);
        // Certain bits decode alike either way.
        for decode in [FlightBertDecode::Thresholds, FlightBertDecode::Expected, FlightBertDecode::ExpectedHorizontal] {
            let back = decode_future(&last, &code, 60, decode);
            for (a, b) in back.iter().zip(&fut) {
                assert!((a[0] - b[0]).abs() < 2e-3 && (a[1] - b[1]).abs() < 2e-3 && (a[2] - b[2]).abs() < 20.0, "{a:?} vs {b:?}");
            }
        }
        let h: Vec<Pos> = (0..10).map(|i| [-77.0 + 0.01 * i as f64, -12.0, 3000.0]).collect();
        assert_eq!(encode_history(&h, 30.0).len(), 10 * IN_BITS);
    }

    #[test]
    fn an_unsure_bit_moves_the_expected_change_by_its_share_and_thresholds_not_at_all() {
        // One step: longitude +3 (bits 0b11) certain, latitude's lowest two bits at 0.4 (a
        // change of 0 or up to +3), altitude's sign at 0.5 and its lowest bit at 0.9.
        let mut p = vec![0.0f32; OUT_BITS];
        p[6] = 1.0;
        p[7] = 1.0;
        p[8 + 6] = 0.4;
        p[8 + 7] = 0.4;
        p[16] = 0.5;
        p[16 + 7] = 0.9;
        let last = [10.0, 50.0, 1000.0];
        let th = decode_future(&last, &p, 1, FlightBertDecode::Thresholds)[0];
        let ex = decode_future(&last, &p, 1, FlightBertDecode::Expected)[0];
        let hz = decode_future(&last, &p, 1, FlightBertDecode::ExpectedHorizontal)[0];
        assert!((th[0] - 10.003).abs() < 1e-9 && (ex[0] - 10.003).abs() < 1e-9, "a certain change is the same: {th:?} {ex:?}");
        assert!((th[1] - 50.0).abs() < 1e-9, "thresholds read 0.4 as 0: {th:?}");
        assert!((ex[1] - (50.0 + 1.2e-3)).abs() < 1e-9, "expected: 0.4·2 + 0.4·1 = 1.2 thousandths: {ex:?}");
        // A fair sign cancels the magnitude in expectation; thresholds read the bit 0.9 as +1.
        assert!((ex[2] - 1000.0).abs() < 1e-9 && (th[2] - 1010.0).abs() < 1e-9, "{ex:?} {th:?}");
        assert_eq!((hz[0], hz[1], hz[2]), (ex[0], ex[1], th[2]), "expected on lon/lat, thresholds on the altitude");
    }

    #[test]
    fn the_decoding_changes_the_training_fingerprint_only_where_validation_keeps_weights() {
        let text = |c: &FlightBertConfig| serde_json::to_string(&c.training_part()).unwrap();
        let plain = FlightBertConfig::default();
        // Every field but `decode`, in the order the derived form writes them.
        let mut whole = serde_json::to_value(&plain).unwrap();
        whole.as_object_mut().unwrap().remove("decode");
        let part: serde_json::Value = serde_json::from_str(&text(&plain)).unwrap();
        assert_eq!(part, whole, "the training part is the config without its decoding");
        assert!(text(&plain).starts_with(r#"{"d_model":64,"n_heads":4,"#), "{}", text(&plain));
        let expected = FlightBertConfig { decode: FlightBertDecode::ExpectedHorizontal, ..plain.clone() };
        assert_eq!(text(&expected), text(&plain), "without validation the decoding trains nothing");
        let validated = FlightBertConfig { val_every: 100, patience: 5, ..plain.clone() };
        let validated_expected = FlightBertConfig { decode: FlightBertDecode::ExpectedHorizontal, ..validated.clone() };
        assert!(text(&validated_expected) != text(&validated), "with validation it chooses the weights kept");
    }
}
