//! A trained generative U-Net's card (`model.json` beside its weights), and the train stage's
//! work for a domain whose models are the generative families: every family on one window set.

use std::path::Path;

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::cfm::CfmPrediction;
use super::train::{train_models, TrainConfig, TrainJob, WindowSet};
use super::unet::UnetConfig;
use super::{DeviceKind, Generative, TrainedUnet};
use crate::engine::stage::StageSummary;

/// What rebuilds and samples a trained U-Net, and the domain's own part (what it needs to
/// encode its windows and decode the samples), flattened beside it in `model.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelCard<D> {
    pub model: Generative,
    pub unet: UnetConfig,
    pub ddpm_timesteps: usize,
    #[serde(default)]
    pub cfm_prediction: CfmPrediction,
    /// Cards written before this card was shared named it `future`.
    #[serde(alias = "future")]
    pub horizon: usize,
    #[serde(flatten)]
    pub domain: D,
}

/// The trained model of `dir` (its card and weights), ready to sample `batch` windows a call.
pub fn load<D: DeserializeOwned>(dir: &Path, device: DeviceKind, batch: usize) -> Result<(ModelCard<D>, TrainedUnet)> {
    let card: ModelCard<D> = crate::engine::util::read_json(&dir.join("model.json"))?;
    let sampler = card.model.sampler(card.ddpm_timesteps, card.cfm_prediction);
    let unet = TrainedUnet::load(dir, &card.unet, device, sampler, batch)?;
    Ok((card, unet))
}

/// Where replica `r` of a train directory's models lives (a domain's `models.replicas`: the same
/// models trained with seeds `train.seed + r`): replica 0 in the directory itself, so one-replica
/// runs (and forecast's `pipeline serve` / `predict`) see what they always did.
pub fn replica_dir(train_dir: &Path, r: usize) -> std::path::PathBuf {
    if r == 0 {
        train_dir.to_path_buf()
    } else {
        train_dir.join("replicas").join(r.to_string())
    }
}

/// The replica directories a train directory holds: replica 0, then 1, 2, … while they hold
/// trained models (what an evaluation scores, whatever its own config says).
pub fn replica_dirs(train_dir: &Path) -> Vec<std::path::PathBuf> {
    let mut v = vec![train_dir.to_path_buf()];
    loop {
        let d = replica_dir(train_dir, v.len());
        if !d.join(Generative::Tcfm.name()).join("model.json").is_file() {
            return v;
        }
        v.push(d);
    }
}

/// Replicas beyond `n` left by a run with more of them (they would be scored otherwise).
pub fn remove_replicas_from(train_dir: &Path, n: usize) -> Result<()> {
    for r in n.max(1).. {
        let d = replica_dir(train_dir, r);
        if !d.exists() {
            return Ok(());
        }
        std::fs::remove_dir_all(&d).with_context(|| format!("removing {}", d.display()))?;
    }
    Ok(())
}

/// The weights [`train_families`] leaves for each named set under `dir` (the train stage's outputs).
pub fn family_outputs<'a>(dir: &Path, names: impl IntoIterator<Item = &'a str>) -> Vec<std::path::PathBuf> {
    names.into_iter().flat_map(|n| Generative::ALL.map(|m| super::train::model_path(&dir.join(n).join(m.name())))).collect()
}

/// One window set for [`train_families`]: the data, the network and budget, the objectives'
/// settings and the domain's part of the cards.
pub struct Families<'a, D> {
    /// The set's name: its folder under the train stage's, and the label of its summary lines
    /// ("": the models' folders are the stage's own).
    pub name: &'a str,
    pub train_set: &'a WindowSet,
    pub val_set: &'a WindowSet,
    pub unet: &'a UnetConfig,
    pub train: &'a TrainConfig,
    pub sigma: f64,
    pub ddpm_timesteps: usize,
    pub cfm_prediction: CfmPrediction,
    /// The share of training draws at the one-step start (0: the reference's uniform times).
    pub one_step_share: f64,
    pub horizon: usize,
    /// The families trained on it (usually [`Generative::ALL`]).
    pub models: &'a [Generative],
    /// The domain's part of each family's card.
    pub domain: &'a dyn Fn(Generative) -> D,
}

/// Trains each of the set's generative families on it, each into `dir/<name>/<model>` beside its card,
/// and counts their steps in `s` (`<name>_<model>_steps`, `<model>_steps` without a name).
pub fn train_families<D: Serialize>(
    set: &Families<'_, D>,
    dir: &Path,
    device: DeviceKind,
    progress: bool,
    s: &mut StageSummary,
) -> Result<()> {
    let objs: Vec<_> =
        set.models.iter().map(|m| m.objective(set.sigma, set.ddpm_timesteps, set.cfm_prediction, set.one_step_share)).collect();
    let mut jobs = Vec::new();
    for (&m, obj) in set.models.iter().zip(&objs) {
        let mdir = dir.join(set.name).join(m.name());
        std::fs::create_dir_all(&mdir)?;
        let card = ModelCard {
            model: m,
            unet: set.unet.clone(),
            ddpm_timesteps: set.ddpm_timesteps,
            cfm_prediction: set.cfm_prediction,
            horizon: set.horizon,
            domain: (set.domain)(m),
        };
        crate::engine::util::write_json_atomic(&mdir.join("model.json"), &card)?;
        let (train_set, val_set, label) = (set.train_set, set.val_set, set.name.to_string());
        jobs.push(TrainJob { obj: obj.as_ref(), unet: set.unet, cfg: set.train, train_set, val_set, dir: mdir, label });
    }
    s.rows_in += set.train_set.n as u64;
    for (&m, trained) in set.models.iter().zip(train_models(&jobs, device, progress)?) {
        let key = if set.name.is_empty() { m.name().to_string() } else { format!("{}_{}", set.name, m.name()) };
        s.add_trained(&key, &trained);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    struct Part {
        scale: f64,
    }

    #[test]
    fn a_card_keeps_the_domains_part_beside_the_engines_and_reads_older_names() {
        let card = ModelCard {
            model: Generative::Ddpm,
            unet: UnetConfig::default(),
            ddpm_timesteps: 7,
            cfm_prediction: CfmPrediction::default(),
            horizon: 12,
            domain: Part { scale: 2.5 },
        };
        let json = serde_json::to_value(&card).unwrap();
        // Flattened: a reader of model.json finds the domain's fields at the top level.
        assert_eq!(json["scale"], 2.5);
        assert_eq!(json["horizon"], 12);
        let mut old = json.clone();
        let h = old.as_object_mut().unwrap().remove("horizon").unwrap();
        old["future"] = h;
        let back: ModelCard<Part> = serde_json::from_value(old).unwrap();
        assert_eq!((back.horizon, back.ddpm_timesteps, back.domain), (12, 7, Part { scale: 2.5 }));
    }
}
