//! The Prisoner Escape world (reference Part B1): a 2428 × 2428 grid of 21-m cells, the forest
//! density from the authors' terrain picture, the plus-shaped mountain, the fixed hideout and
//! camera lists.

use std::path::Path;

use anyhow::{ensure, Context, Result};

pub const SIZE: i32 = 2428;
pub const MAX_STEPS: usize = 4320;
pub const HIDEOUT_RADIUS: f64 = 50.0;
pub const MOUNTAIN: (i32, i32) = (1600, 1800);
/// Arms ±97 cells long, ±48 wide (two rectangles 194 × 97 and 97 × 194 centred on the mountain).
pub const MOUNTAIN_ARM: i32 = 97;
pub const MOUNTAIN_HALF_WIDTH: i32 = 48;

pub const KNOWN_HIDEOUTS: [(i32, i32); 10] =
    [(323, 1623), (1804, 737), (317, 2028), (819, 1615), (1145, 182), (1304, 624), (234, 171), (2398, 434), (633, 2136), (1590, 2)];
pub const UNKNOWN_HIDEOUTS: [(i32, i32); 10] =
    [(376, 1190), (909, 510), (397, 798), (2059, 541), (2011, 103), (901, 883), (1077, 1445), (602, 372), (80, 2274), (279, 477)];

const KNOWN_CAMERAS: [(i32, i32); 16] = [
    (1000, 800),
    (1400, 400),
    (1750, 1800),
    (1580, 1200),
    (2200, 2200),
    (1900, 1632),
    (1800, 1525),
    (1700, 1300),
    (1600, 1415),
    (1500, 1202),
    (1432, 200),
    (1535, 900),
    (1742, 851),
    (1805, 765),
    (1922, 696),
    (2200, 2200),
];
const UNKNOWN_CAMERAS: [(i32, i32); 33] = [
    (2000, 2400),
    (1800, 200),
    (1000, 1600),
    (110, 1200),
    (1400, 2000),
    (1876, 1903),
    (207, 949),
    (667, 2380),
    (311, 768),
    (323, 1334),
    (77, 1440),
    (1718, 892),
    (1596, 628),
    (659, 1805),
    (1228, 101),
    (1111, 1319),
    (1894, 926),
    (1778, 2118),
    (790, 802),
    (1261, 598),
    (2183, 2324),
    (750, 149),
    (588, 663),
    (1601, 55),
    (1499, 1722),
    (1491, 2294),
    (39, 804),
    (2400, 1000),
    (2300, 1250),
    (2366, 2148),
    (2125, 1330),
    (1028, 2063),
    (2340, 300),
];

/// The 43 listed known cameras: 16 single ones and the L-shaped fence around the spawn corner
/// ((2028, y) for y = 2398, 2368, …, 2038, (2028, 2028), and (x, 2028) for x = 2398, …, 2038).
pub fn listed_known_cameras() -> Vec<(i32, i32)> {
    let mut v = KNOWN_CAMERAS.to_vec();
    v.extend((0..13).map(|i| (2028, 2398 - 30 * i)));
    v.push((2028, 2028));
    v.extend((0..13).map(|i| (2398 - 30 * i, 2028)));
    v
}

pub fn unknown_cameras() -> Vec<(i32, i32)> {
    UNKNOWN_CAMERAS.to_vec()
}

/// Inside the plus-shaped mountain (impassable).
pub fn in_mountain(x: i32, y: i32) -> bool {
    let (dx, dy) = ((x - MOUNTAIN.0).abs(), (y - MOUNTAIN.1).abs());
    (dx <= MOUNTAIN_ARM && dy <= MOUNTAIN_HALF_WIDTH) || (dx <= MOUNTAIN_HALF_WIDTH && dy <= MOUNTAIN_ARM)
}

/// Forest density ρ ∈ (0, 1] per cell: low = dense forest = poor visibility.
pub struct Terrain {
    /// G channel of the terrain picture, row y, column x.
    green: Vec<u8>,
}

impl Terrain {
    /// Decodes `forest.png` (2428 × 2428 RGB; ρ = G/255, row = y, column = x; see its README).
    pub fn load(path: &Path) -> Result<Self> {
        let file = std::fs::File::open(path).with_context(|| format!("opening the terrain picture {}", path.display()))?;
        let decoder = png::Decoder::new(std::io::BufReader::new(file));
        let mut reader = decoder.read_info().with_context(|| format!("{}: not a PNG picture", path.display()))?;
        let size = reader.output_buffer_size().with_context(|| format!("{}: picture too large", path.display()))?;
        let mut buf = vec![0u8; size];
        let info = reader.next_frame(&mut buf).with_context(|| format!("{}: decoding the PNG", path.display()))?;
        ensure!(
            info.width == SIZE as u32 && info.height == SIZE as u32,
            "{}: the terrain must be {SIZE} × {SIZE}, it is {} × {}",
            path.display(),
            info.width,
            info.height
        );
        let channels = match info.color_type {
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            other => anyhow::bail!("{}: the terrain must be RGB, it is {other:?}", path.display()),
        };
        ensure!(info.bit_depth == png::BitDepth::Eight, "{}: the terrain must have 8-bit channels", path.display());
        let green = buf[..info.buffer_size()].chunks_exact(channels).map(|px| px[1]).collect();
        Ok(Self { green })
    }

    /// A uniform terrain (tests).
    pub fn uniform(density: f64) -> Self {
        Self { green: vec![(density * 255.0).round().clamp(1.0, 255.0) as u8; (SIZE * SIZE) as usize] }
    }

    /// ρ at a cell (clipped to the map).
    pub fn density(&self, x: i32, y: i32) -> f64 {
        let (x, y) = (x.clamp(0, SIZE - 1), y.clamp(0, SIZE - 1));
        self.green[(y * SIZE + x) as usize] as f64 / 255.0
    }

    /// Sets a square of cells (tests).
    pub fn paint(&mut self, x0: i32, y0: i32, half: i32, density: f64) {
        let g = (density * 255.0).round().clamp(1.0, 255.0) as u8;
        for y in (y0 - half).max(0)..=(y0 + half).min(SIZE - 1) {
            for x in (x0 - half).max(0)..=(x0 + half).min(SIZE - 1) {
                self.green[(y * SIZE + x) as usize] = g;
            }
        }
    }

    /// Share of the map with ρ < 0.4 (dense forest).
    pub fn dense_share(&self) -> f64 {
        self.green.iter().filter(|&&g| (g as f64) / 255.0 < 0.4).count() as f64 / self.green.len() as f64
    }

    pub fn is_dense(&self, x: i32, y: i32) -> bool {
        self.density(x, y) < 0.4
    }
}

pub fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mountain_is_a_plus_of_the_documented_size() {
        assert!(in_mountain(1600, 1800) && in_mountain(1600 + 97, 1800) && in_mountain(1600, 1800 - 97));
        assert!(!in_mountain(1600 + 98, 1800) && !in_mountain(1600 + 60, 1800 + 60), "the corners between the arms are free");
        let cells = (1400..1800).flat_map(|x| (1600..2000).map(move |y| (x, y))).filter(|&(x, y)| in_mountain(x, y)).count();
        // Two 195 × 97 rectangles minus their 97 × 97 overlap (inclusive bounds).
        assert_eq!(cells, 2 * 195 * 97 - 97 * 97);
    }

    #[test]
    fn the_terrain_picture_decodes_to_the_documented_densities() {
        let t = Terrain::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("data/prisoner/forest.png")).unwrap();
        let dense = t.dense_share();
        assert!(
            (0.17..0.19).contains(&dense),
            "dense forest (ρ < 0.4) on {:.1} % of the map, the picture's README says 17.8 %",
            dense * 100.0
        );
        let mean = t.green.iter().map(|&g| g as f64 / 255.0).sum::<f64>() / t.green.len() as f64;
        assert!((0.6..0.66).contains(&mean), "mean density {mean:.3}, documented ≈ 0.63");
        let e = Terrain::load(Path::new("Cargo.toml")).err().expect("Cargo.toml is no picture");
        assert!(e.to_string().contains("not a PNG"), "{e}");
    }

    #[test]
    fn camera_lists_have_the_documented_counts() {
        assert_eq!(listed_known_cameras().len(), 43);
        assert_eq!(unknown_cameras().len(), 33);
    }
}
