//! The forecast domain's window types, shared by its stages and models: a window of grid
//! points, the train split's normalisation ranges, and how the train stage widens the windows.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct Range {
    pub min: f64,
    pub max: f64,
}

impl Range {
    /// max − min, or 1 for an empty range (a single value maps to −1 and back).
    fn span(&self) -> f64 {
        if self.max > self.min {
            self.max - self.min
        } else {
            1.0
        }
    }
    pub fn normalise(&self, x: f64) -> f64 {
        2.0 * (x - self.min) / self.span() - 1.0
    }
    pub fn denormalise(&self, x: f64) -> f64 {
        (x + 1.0) / 2.0 * self.span() + self.min
    }
    /// A length (a difference of two values) in normalised units.
    pub fn normalise_length(&self, d: f64) -> f64 {
        2.0 * d / self.span()
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Normalisation {
    pub lon: Range,
    pub lat: Range,
    pub alt_m: Range,
}

impl Normalisation {
    pub fn ranges(&self) -> [Range; 3] {
        [self.lon, self.lat, self.alt_m]
    }
}

/// One window read back: raw positions [lon, lat, alt_m].
#[derive(Debug, Clone)]
pub struct Window {
    pub window_id: i64,
    pub flight_id: String,
    pub start_time: i64,
    pub history: Vec<[f64; 3]>,
    pub future: Vec<[f64; 3]>,
}

/// A longitude (or a difference of two) in [−180, 180], 180 kept where it came from the east.
pub fn wrap_lon(x: f64) -> f64 {
    let w = (x + 180.0).rem_euclid(360.0) - 180.0;
    if w == -180.0 && x > 0.0 {
        180.0
    } else {
        w
    }
}

impl Window {
    /// The time of its last history point, where the forecast is issued (`step_s`: the grid's).
    pub fn forecast_time(&self, step_s: i64) -> i64 {
        self.start_time + (self.history.len() as i64 - 1) * step_s
    }
}

/// How the train stage widens the training windows (`models.augment`); the windows on disk,
/// the validation windows and the envelope are never changed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Augment {
    /// The reference: the windows as cut.
    #[default]
    None,
    /// `models.augment_copies` more of every window, see [`turned_copies`].
    Rotations,
    /// The same copies, each also flown faster or slower: every point's distance from the
    /// pivot times a factor drawn log-uniformly in [1/m, m], m = `models.augment_speed_max`.
    /// Time, turn rates and the altitude stay, so a copy is the same manoeuvre at another
    /// speed (a standard-rate turn's radius grows with the speed): the test flights of other
    /// kinds of flying (n202ga's jets at a median 271 m/s) fly outside the training speeds.
    RotationsAndSpeeds,
}
