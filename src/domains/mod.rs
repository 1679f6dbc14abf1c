//! Domains plug in here: each is a folder with a type implementing [`Domain`] and one line in
//! [`registry`]. `pipeline run <name>` dispatches on the name.

pub mod forecast;
pub mod planning;
pub mod tracking;

use anyhow::Result;

use crate::engine::domain::Domain;

pub fn registry() -> Vec<&'static dyn Domain> {
    vec![&forecast::Forecast, &tracking::Tracking, &planning::Planning]
}

pub fn find(name: &str) -> Result<&'static dyn Domain> {
    let all = registry();
    all.iter().copied().find(|d| d.name() == name).ok_or_else(|| {
        let names: Vec<&str> = all.iter().map(|d| d.name()).collect();
        anyhow::anyhow!("unknown pipeline {name:?}; available: {}", names.join(", "))
    })
}
