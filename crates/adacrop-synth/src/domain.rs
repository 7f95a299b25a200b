//! Domain files: every appearance and layout parameter of a synthetic field, with validation
//! that names the offending field, and lookup of shipped domains by name.
//!
//! The schema is documented field by field in `docs/synth.md`. Colours are sRGB `[r, g, b]` in
//! 0..=255 (converted to linear light internally); ranges are `[min, max]` and each plant or
//! frame draws uniformly inside them.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::SynthError;

/// A `[min, max]` interval; values are drawn uniformly inside it.
pub type Range = [f64; 2];

/// An sRGB colour, components in 0..=255.
pub type Rgb = [f64; 3];

/// A synthetic field: layout, plants, clutter, canopy, ground, light and camera effects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Domain {
    /// Short name (e.g. `early-corn`); becomes the dataset name.
    pub name: String,
    /// One line saying what the domain stands for.
    pub description: String,
    /// Where rows and plants are.
    pub layout: Layout,
    /// What a plant looks like.
    pub plant: Plant,
    /// Weeds and fallen leaves in the corridor.
    pub clutter: Clutter,
    /// Extra leaves that span the corridor overhead.
    pub canopy: Canopy,
    /// The ground texture.
    pub ground: Ground,
    /// Sun, sky and ambient light.
    pub light: Light,
    /// Haze, exposure, white balance, vignetting and sensor noise.
    pub sensor: Sensor,
}

/// Rows and plant placement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Layout {
    /// Row spacing in metres replacing the rig's `field.row_spacing_m` (`null` keeps the rig's).
    #[serde(default)]
    pub row_spacing_m: Option<f64>,
    /// Crop rows rendered on each side of the robot (1 = only the two corridor rows).
    pub rows_per_side: u32,
    /// Plants are placed up to this distance ahead (metres); beyond it rows are thin far-field strips.
    pub view_distance_m: f64,
    /// Whether rows continue beyond `view_distance_m` as far-field strips up to the horizon.
    pub far_rows: bool,
    /// Mean distance between neighbouring plants along a row, metres.
    pub plant_spacing_m: f64,
    /// Uniform jitter of each spacing, as a fraction of `plant_spacing_m` (0..1).
    pub spacing_jitter: f64,
    /// Probability that a gap (run of missing plants) starts at a plant (0..1).
    pub gap_probability: f64,
    /// Longest gap, in plants (gaps are 1..=this long).
    pub gap_max_plants: u32,
    /// Standard deviation of a plant's lateral distance from its row line, metres.
    pub row_jitter_m: f64,
}

/// What stands in the rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Plant {
    /// Corn (or another grass crop): a stalk with arching ribbon leaves.
    Corn(CornPlant),
    /// An orchard tree: a trunk with a lumpy canopy.
    Tree(TreePlant),
    /// Debug markers: thin flat dashes lying exactly on the row lines.
    Marker(MarkerPlant),
}

/// Corn plant parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CornPlant {
    /// Stalk height, metres.
    pub height_m: Range,
    /// Largest lean of the stalk from vertical, degrees.
    pub lean_deg: f64,
    /// Stalk diameter at the base, metres.
    pub stalk_diameter_m: f64,
    /// Stalk colour.
    pub stalk_color: Rgb,
    /// Number of leaves per plant.
    pub leaves: [u32; 2],
    /// Leaf length, metres.
    pub leaf_length_m: Range,
    /// Widest leaf width, metres.
    pub leaf_width_m: Range,
    /// Angle of the leaf base above horizontal, degrees.
    pub leaf_rise_deg: Range,
    /// How much the leaf arches down over its length, degrees of turn from base to tip.
    pub leaf_droop_deg: Range,
    /// Lowest leaf attachment as a fraction of the stalk height (0..1).
    pub lowest_leaf: f64,
    /// Leaf colour at the base.
    pub leaf_color: Rgb,
    /// Leaf colour at the tip.
    pub leaf_tip_color: Rgb,
    /// Fraction of leaves that are dead (0..1).
    pub dead_leaf_fraction: f64,
    /// Colour of dead leaves.
    pub dead_leaf_color: Rgb,
    /// Relative per-plant and per-leaf colour jitter (0..1).
    pub color_jitter: f64,
}

/// Orchard tree parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TreePlant {
    /// Height of the canopy base (top of the bare trunk), metres.
    pub trunk_height_m: Range,
    /// Trunk diameter, metres.
    pub trunk_diameter_m: Range,
    /// Largest lean of the trunk from vertical, degrees.
    pub lean_deg: f64,
    /// Trunk colour.
    pub trunk_color: Rgb,
    /// Horizontal canopy radius, metres.
    pub canopy_radius_m: Range,
    /// Vertical canopy extent, metres.
    pub canopy_height_m: Range,
    /// Canopy colour.
    pub canopy_color: Rgb,
    /// Relative per-tree and per-vertex canopy colour jitter (0..1).
    pub color_jitter: f64,
    /// Relative radial bumpiness of the canopy surface (0..1).
    pub canopy_roughness: f64,
}

/// Debug marker parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarkerPlant {
    /// Dash width across the row, metres.
    pub width_m: f64,
    /// Dash length along the row, metres (dashes start every `layout.plant_spacing_m`).
    pub length_m: f64,
    /// Dash colour.
    pub color: Rgb,
}

/// Weeds and fallen leaves on the corridor floor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Clutter {
    /// Weeds per square metre of ground.
    pub weeds_per_m2: f64,
    /// Weed height, metres.
    pub weed_height_m: Range,
    /// Weed colour.
    pub weed_color: Rgb,
    /// Fallen leaves per square metre of ground.
    pub fallen_leaves_per_m2: f64,
    /// Fallen leaf length, metres.
    pub fallen_leaf_length_m: Range,
    /// Fallen leaf colour.
    pub fallen_leaf_color: Rgb,
}

/// Long leaves reaching from the rows across the corridor overhead (closing canopy).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Canopy {
    /// Canopy leaves per metre of row, per row (0 = open sky).
    pub leaves_per_m: f64,
    /// Height where a canopy leaf leaves the row, metres.
    pub height_m: Range,
    /// Canopy leaf length, metres.
    pub leaf_length_m: Range,
    /// Canopy leaf width, metres.
    pub leaf_width_m: Range,
    /// Canopy leaf colour.
    pub color: Rgb,
}

/// Procedural ground texture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ground {
    /// Soil colour (light, dry).
    pub soil_color: Rgb,
    /// Soil colour (dark, moist or in clod shadows).
    pub soil_dark_color: Rgb,
    /// Size of soil clods, metres.
    pub clod_size_m: f64,
    /// Contrast of the clod pattern (0..1).
    pub contrast: f64,
    /// Fraction of ground covered by crop residue (straw) (0..1).
    pub residue_cover: f64,
    /// Residue colour.
    pub residue_color: Rgb,
    /// Fraction of ground covered by grass (0..1).
    pub grass_cover: f64,
    /// Grass colour.
    pub grass_color: Rgb,
    /// Strength of large moist/dry patches (0..1).
    pub patchiness: f64,
    /// Darkening of the ground near the rows from the plants' ambient occlusion (0..1).
    pub row_occlusion: f64,
}

/// Light.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Light {
    /// Sun elevation above the horizon, degrees.
    pub sun_elevation_deg: Range,
    /// Sun azimuth, degrees clockwise from the row direction (+Y).
    pub sun_azimuth_deg: Range,
    /// Direct sun irradiance (relative; ~1 is a clear day).
    pub sun_intensity: Range,
    /// Sun colour.
    pub sun_color: Rgb,
    /// Ambient (sky) light (relative to the sun).
    pub ambient: Range,
    /// Sky colour at the horizon.
    pub sky_horizon_color: Rgb,
    /// Sky colour at the zenith.
    pub sky_zenith_color: Rgb,
    /// Cloud cover of the sky (0..1).
    pub cloud_cover: Range,
    /// How much lower parts of plants are shaded by upper parts (0..1).
    pub plant_self_shadow: f64,
}

/// Camera and atmosphere effects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sensor {
    /// Distance at which haze reaches 63 % (metres); larger = clearer air.
    pub haze_distance_m: f64,
    /// Haze colour.
    pub haze_color: Rgb,
    /// Per-frame exposure change, stops.
    pub exposure_ev: Range,
    /// Per-frame relative white-balance jitter per channel (0..1).
    pub white_balance_jitter: f64,
    /// Darkening at the image corners (0..1).
    pub vignetting: f64,
    /// Standard deviation of additive sensor noise, in 8-bit levels.
    pub noise_sigma: f64,
}

/// Where to look for shipped domains: `./datasets/domains` and the workspace's `datasets/domains`.
pub fn domain_dirs() -> Vec<PathBuf> {
    let mut dirs = vec![PathBuf::from("datasets/domains")];
    let ws = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/domains");
    dirs.push(ws);
    dirs
}

/// Names of the domains found in [`domain_dirs`], sorted.
pub fn available_domains() -> Vec<String> {
    let mut names = Vec::new();
    for dir in domain_dirs() {
        if let Ok(entries) = std::fs::read_dir(&dir) {
            for e in entries.flatten() {
                let p = e.path();
                if p.extension().is_some_and(|x| x == "json")
                    && let Some(stem) = p.file_stem()
                {
                    names.push(stem.to_string_lossy().into_owned());
                }
            }
        }
    }
    names.sort();
    names.dedup();
    names
}

impl Domain {
    /// Load a domain by shipped name (`early-corn`) or by path (`path/to/domain.json`).
    pub fn resolve(name_or_path: &str) -> Result<Self, SynthError> {
        let as_path = Path::new(name_or_path);
        let looks_like_path = name_or_path.contains('/')
            || name_or_path.contains('\\')
            || name_or_path.ends_with(".json");
        if looks_like_path || as_path.is_file() {
            return Self::from_file(as_path);
        }
        for dir in domain_dirs() {
            let p = dir.join(format!("{name_or_path}.json"));
            if p.is_file() {
                return Self::from_file(&p);
            }
        }
        Err(SynthError::UnknownDomain {
            name: name_or_path.to_string(),
            available: available_domains(),
        })
    }

    /// Read, parse and validate a domain file.
    pub fn from_file(path: &Path) -> Result<Self, SynthError> {
        let text = std::fs::read_to_string(path).map_err(|source| SynthError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// Parse and validate a domain from JSON text; `context` names the source in errors.
    pub fn from_json_str(text: &str, context: &str) -> Result<Self, SynthError> {
        let domain: Domain = serde_json::from_str(text).map_err(|e| SynthError::DomainJson {
            context: context.to_string(),
            message: e.to_string(),
        })?;
        domain.validate(context)?;
        Ok(domain)
    }

    /// The domain as pretty JSON.
    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Check every value; the error names the dotted field (e.g. `plant.height_m`).
    pub fn validate(&self, context: &str) -> Result<(), SynthError> {
        let mut v = Validator {
            context,
            error: None,
        };
        let l = &self.layout;
        if let Some(s) = l.row_spacing_m {
            v.positive("layout.row_spacing_m", s);
        }
        v.int_range("layout.rows_per_side", l.rows_per_side, 1, 12);
        v.positive("layout.view_distance_m", l.view_distance_m);
        v.at_most("layout.view_distance_m", l.view_distance_m, 200.0);
        v.positive("layout.plant_spacing_m", l.plant_spacing_m);
        v.fraction("layout.spacing_jitter", l.spacing_jitter);
        v.at_most("layout.spacing_jitter", l.spacing_jitter, 0.9);
        v.fraction("layout.gap_probability", l.gap_probability);
        v.int_range("layout.gap_max_plants", l.gap_max_plants, 1, 1000);
        v.non_negative("layout.row_jitter_m", l.row_jitter_m);
        match &self.plant {
            Plant::Corn(c) => {
                v.range_pos("plant.height_m", c.height_m);
                v.non_negative("plant.lean_deg", c.lean_deg);
                v.at_most("plant.lean_deg", c.lean_deg, 45.0);
                v.positive("plant.stalk_diameter_m", c.stalk_diameter_m);
                v.color("plant.stalk_color", c.stalk_color);
                if c.leaves[0] > c.leaves[1] || c.leaves[1] > 40 {
                    v.fail(
                        "plant.leaves",
                        format!(
                            "must be [min, max] with min <= max <= 40, got {:?}",
                            c.leaves
                        ),
                    );
                }
                v.range_pos("plant.leaf_length_m", c.leaf_length_m);
                v.range_pos("plant.leaf_width_m", c.leaf_width_m);
                v.range("plant.leaf_rise_deg", c.leaf_rise_deg, -90.0, 90.0);
                v.range("plant.leaf_droop_deg", c.leaf_droop_deg, 0.0, 270.0);
                v.fraction("plant.lowest_leaf", c.lowest_leaf);
                v.color("plant.leaf_color", c.leaf_color);
                v.color("plant.leaf_tip_color", c.leaf_tip_color);
                v.fraction("plant.dead_leaf_fraction", c.dead_leaf_fraction);
                v.color("plant.dead_leaf_color", c.dead_leaf_color);
                v.fraction("plant.color_jitter", c.color_jitter);
            }
            Plant::Tree(t) => {
                v.range_pos("plant.trunk_height_m", t.trunk_height_m);
                v.range_pos("plant.trunk_diameter_m", t.trunk_diameter_m);
                v.non_negative("plant.lean_deg", t.lean_deg);
                v.at_most("plant.lean_deg", t.lean_deg, 45.0);
                v.color("plant.trunk_color", t.trunk_color);
                v.range_pos("plant.canopy_radius_m", t.canopy_radius_m);
                v.range_pos("plant.canopy_height_m", t.canopy_height_m);
                v.color("plant.canopy_color", t.canopy_color);
                v.fraction("plant.color_jitter", t.color_jitter);
                v.fraction("plant.canopy_roughness", t.canopy_roughness);
            }
            Plant::Marker(m) => {
                v.positive("plant.width_m", m.width_m);
                v.positive("plant.length_m", m.length_m);
                v.color("plant.color", m.color);
                if m.length_m > l.plant_spacing_m {
                    v.fail(
                        "plant.length_m",
                        format!(
                            "dash length {} m must not exceed layout.plant_spacing_m {} m",
                            m.length_m, l.plant_spacing_m
                        ),
                    );
                }
            }
        }
        let c = &self.clutter;
        v.non_negative("clutter.weeds_per_m2", c.weeds_per_m2);
        v.at_most("clutter.weeds_per_m2", c.weeds_per_m2, 200.0);
        v.range_pos("clutter.weed_height_m", c.weed_height_m);
        v.color("clutter.weed_color", c.weed_color);
        v.non_negative("clutter.fallen_leaves_per_m2", c.fallen_leaves_per_m2);
        v.at_most(
            "clutter.fallen_leaves_per_m2",
            c.fallen_leaves_per_m2,
            200.0,
        );
        v.range_pos("clutter.fallen_leaf_length_m", c.fallen_leaf_length_m);
        v.color("clutter.fallen_leaf_color", c.fallen_leaf_color);
        let k = &self.canopy;
        v.non_negative("canopy.leaves_per_m", k.leaves_per_m);
        v.at_most("canopy.leaves_per_m", k.leaves_per_m, 200.0);
        v.range_pos("canopy.height_m", k.height_m);
        v.range_pos("canopy.leaf_length_m", k.leaf_length_m);
        v.range_pos("canopy.leaf_width_m", k.leaf_width_m);
        v.color("canopy.color", k.color);
        let g = &self.ground;
        v.color("ground.soil_color", g.soil_color);
        v.color("ground.soil_dark_color", g.soil_dark_color);
        v.positive("ground.clod_size_m", g.clod_size_m);
        v.fraction("ground.contrast", g.contrast);
        v.fraction("ground.residue_cover", g.residue_cover);
        v.color("ground.residue_color", g.residue_color);
        v.fraction("ground.grass_cover", g.grass_cover);
        v.color("ground.grass_color", g.grass_color);
        v.fraction("ground.patchiness", g.patchiness);
        v.fraction("ground.row_occlusion", g.row_occlusion);
        let li = &self.light;
        v.range("light.sun_elevation_deg", li.sun_elevation_deg, 1.0, 90.0);
        v.range("light.sun_azimuth_deg", li.sun_azimuth_deg, -360.0, 360.0);
        v.range("light.sun_intensity", li.sun_intensity, 0.0, 100.0);
        v.color("light.sun_color", li.sun_color);
        v.range("light.ambient", li.ambient, 0.0, 100.0);
        v.color("light.sky_horizon_color", li.sky_horizon_color);
        v.color("light.sky_zenith_color", li.sky_zenith_color);
        v.range("light.cloud_cover", li.cloud_cover, 0.0, 1.0);
        v.fraction("light.plant_self_shadow", li.plant_self_shadow);
        if li.sun_intensity[1] + li.ambient[1] <= 0.0 {
            v.fail(
                "light.ambient",
                "sun_intensity and ambient are both zero: the image would be black".into(),
            );
        }
        let s = &self.sensor;
        v.positive("sensor.haze_distance_m", s.haze_distance_m);
        v.color("sensor.haze_color", s.haze_color);
        v.range("sensor.exposure_ev", s.exposure_ev, -4.0, 4.0);
        v.fraction("sensor.white_balance_jitter", s.white_balance_jitter);
        v.fraction("sensor.vignetting", s.vignetting);
        v.non_negative("sensor.noise_sigma", s.noise_sigma);
        v.at_most("sensor.noise_sigma", s.noise_sigma, 64.0);
        match v.error {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

/// Collects the first validation failure.
struct Validator<'a> {
    context: &'a str,
    error: Option<SynthError>,
}

impl Validator<'_> {
    fn fail(&mut self, field: &str, reason: String) {
        if self.error.is_none() {
            self.error = Some(SynthError::DomainInvalid {
                context: self.context.to_string(),
                field: field.to_string(),
                reason,
            });
        }
    }

    fn finite(&mut self, field: &str, x: f64) -> bool {
        if !x.is_finite() {
            self.fail(field, format!("must be finite, got {x}"));
            return false;
        }
        true
    }

    fn positive(&mut self, field: &str, x: f64) {
        if self.finite(field, x) && x <= 0.0 {
            self.fail(field, format!("must be positive, got {x}"));
        }
    }

    fn non_negative(&mut self, field: &str, x: f64) {
        if self.finite(field, x) && x < 0.0 {
            self.fail(field, format!("must not be negative, got {x}"));
        }
    }

    fn at_most(&mut self, field: &str, x: f64, max: f64) {
        if self.finite(field, x) && x > max {
            self.fail(field, format!("must be at most {max}, got {x}"));
        }
    }

    fn fraction(&mut self, field: &str, x: f64) {
        if self.finite(field, x) && !(0.0..=1.0).contains(&x) {
            self.fail(field, format!("must lie in [0, 1], got {x}"));
        }
    }

    fn int_range(&mut self, field: &str, x: u32, min: u32, max: u32) {
        if !(min..=max).contains(&x) {
            self.fail(field, format!("must lie in [{min}, {max}], got {x}"));
        }
    }

    fn range(&mut self, field: &str, r: Range, min: f64, max: f64) {
        if !(self.finite(field, r[0]) && self.finite(field, r[1])) {
            return;
        }
        if r[0] > r[1] {
            self.fail(
                field,
                format!("must be [min, max] with min <= max, got {r:?}"),
            );
        } else if r[0] < min || r[1] > max {
            self.fail(field, format!("must lie within [{min}, {max}], got {r:?}"));
        }
    }

    fn range_pos(&mut self, field: &str, r: Range) {
        self.range(field, r, 0.0, 1000.0);
        if self.error.is_none() && r[0] <= 0.0 {
            self.fail(field, format!("must be positive, got {r:?}"));
        }
    }

    fn color(&mut self, field: &str, c: Rgb) {
        for x in c {
            if !self.finite(field, x) {
                return;
            }
            if !(0.0..=255.0).contains(&x) {
                self.fail(
                    field,
                    format!("colour components must lie in [0, 255], got {c:?}"),
                );
                return;
            }
        }
    }
}
