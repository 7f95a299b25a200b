//! Random synthetic fields: a plausible [`Domain`] drawn from documented ranges of every domain
//! parameter (`adacrop synth --domain random --seed N`), deterministic for a seed.
//!
//! A draw first picks a few latent variables — crop kind (row crop or orchard), growth stage,
//! senescence, row spacing, soil lightness, clutter, overcast, sun height and warmth, humidity —
//! and derives every field of the domain from them, so a field is coherent: tall plants come with
//! long leaves, a closing canopy, dim light and short haze; senesced plants with tan/brown leaves,
//! dead leaves and fallen leaves on the ground. The ranges live in [`RANDOM_RANGES`]
//! (listed in `docs/synth.md`, "Random fields"); they cover and go beyond the four shipped
//! domains.
//!
//! Every drawn number is rounded (3 decimals, colours to whole levels), so the domain JSON
//! written by [`Domain::to_json_pretty`] reads back to an equal domain and re-renders the same
//! images.

use adacrop_geometry::Rig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::domain::{
    Canopy, Clutter, CornPlant, Domain, Ground, Layout, Light, Plant, Range, Rgb, Sensor, TreePlant,
};
use crate::error::SynthError;

/// The orchard rig as shipped in `configs/rigs/orchard.json` (camera 1 m up, tilted 15 degrees
/// down, 1.2 m wide robot), compiled in so that it does not depend on the working directory.
pub const ORCHARD_RIG_JSON: &str = include_str!("../../../configs/rigs/orchard.json");

/// The orchard rig ([`ORCHARD_RIG_JSON`]) parsed and validated.
pub fn orchard_rig() -> Result<Rig, SynthError> {
    Ok(Rig::from_json_str(
        ORCHARD_RIG_JSON,
        "built-in orchard rig (configs/rigs/orchard.json)",
    )?)
}

/// Whether a domain needs the higher camera of the orchard rig ([`orchard_rig`]) rather than the
/// default rig: true for tree plants (whose canopies start about where the default rig's camera
/// sits and whose rows are metres apart).
pub fn needs_orchard_rig(domain: &Domain) -> bool {
    matches!(domain.plant, Plant::Tree(_))
}

/// The ranges random fields are drawn from. Where a value depends on a latent variable (growth
/// `g`, senescence `s`, canopy closure `c`, overcast `o`, all in 0..1) the range is that of the
/// value as the latent goes from 0 to 1; see `docs/synth.md` for each dependence.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomRanges {
    /// Probability that a field is an orchard (else a row crop, corn).
    pub orchard_probability: f64,
    /// Row spacing of row crops, metres (uniform).
    pub row_spacing_m: Range,
    /// Row spacing of orchards, metres (uniform).
    pub orchard_row_spacing_m: Range,
    /// Mean in-row plant spacing of row crops, metres (uniform).
    pub plant_spacing_m: Range,
    /// Mean in-row tree spacing of orchards, metres (uniform).
    pub tree_spacing_m: Range,
    /// Spacing jitter, fraction of the spacing (uniform).
    pub spacing_jitter: Range,
    /// Chance that a gap starts at a plant (uniform).
    pub gap_probability: Range,
    /// Longest gap in plants (uniform integer; orchards at most 2).
    pub gap_max_plants: [u32; 2],
    /// Centre of the plant height range, metres, from seedlings (`g = 0`) to mature (`g = 1`).
    pub plant_height_m: Range,
    /// Half-width of a plant height range, fraction of its centre.
    pub plant_height_spread: f64,
    /// Fewest leaves per plant, from `g = 0` to `g = 1` (the most is 3-4 more).
    pub leaves_min: [u32; 2],
    /// Centre of the leaf length range, metres, from `g = 0` to `g = 1` (half-width 20 %).
    pub leaf_length_m: Range,
    /// Centre of the leaf width range, metres, from `g = 0` to `g = 1` (half-width 18 %).
    pub leaf_width_m: Range,
    /// Lowest leaf rise, degrees: young steep leaves (`g = 0`) to mature (`g = 1`), 15 degrees
    /// lower again when senesced; the range is 35-40 degrees wide.
    pub leaf_rise_min_deg: Range,
    /// Lowest leaf droop, degrees, from `g = 0` to `g = 1`, plus 45 when senesced; the range is
    /// 60-90 degrees wide.
    pub leaf_droop_min_deg: Range,
    /// Dead-leaf fraction: `0.02 + 0.04 g + 0.54 s`.
    pub dead_leaf_fraction: Range,
    /// Canopy leaves per metre of row (`11 c`; closure `c` grows from `g = 0.55`).
    pub canopy_leaves_per_m: Range,
    /// Fallen leaves per square metre: `(1.5 (g - 0.5)/0.5 + 10 s)` times 0.6-1.4.
    pub fallen_leaves_per_m2: Range,
    /// Weeds per square metre: `0.2 + 4.8 k^2` (clutter `k`).
    pub weeds_per_m2: Range,
    /// Lower end of the trunk height (canopy base) range, metres; the range is 0.3-0.6 m wide.
    pub trunk_height_min_m: Range,
    /// Centre of the trunk diameter range, metres, from young (`g = 0`) to old trees (half-width 35 %).
    pub trunk_diameter_m: Range,
    /// Centre of the canopy radius range, metres, from `g = 0` to `g = 1` (half-width 25 %; the
    /// top at most 0.42 of the row spacing).
    pub canopy_radius_m: Range,
    /// Centre of the canopy height range, metres, from `g = 0` to `g = 1` (half-width 25 %).
    pub canopy_height_m: Range,
    /// Residue cover of row crops: `0.55 u^1.5 + 0.1 s`, at most 0.6.
    pub residue_cover: Range,
    /// Grass cover of row crops (weedy fields only).
    pub grass_cover: Range,
    /// Grass cover of orchards (uniform).
    pub orchard_grass_cover: Range,
    /// Lower end of the per-frame sun elevation range, degrees; the range is 10-25 degrees wide,
    /// at most 85.
    pub sun_elevation_min_deg: Range,
    /// Cloud cover: from `0.8 o` to `0.8 o + 0.3`.
    pub cloud_cover: Range,
    /// Centre of the sun intensity range, from overcast (`o = 1`) to clear (`o = 0`), times
    /// 0.75-1 by sun height (half-width 0.12).
    pub sun_intensity: Range,
    /// Centre of the ambient range, from clear to overcast, times `1 - 0.65 c` (half-width 0.05).
    pub ambient: Range,
    /// Haze distance, metres: `150 (1 - 0.7 humidity) (1 - 0.6 c)` (the lower end a floor).
    pub haze_distance_m: Range,
    /// Lower end of the per-frame exposure range, stops (uniform).
    pub exposure_min_ev: Range,
    /// Upper end of the per-frame exposure range, stops (uniform).
    pub exposure_max_ev: Range,
    /// White balance jitter (uniform).
    pub white_balance_jitter: Range,
    /// Vignetting: `0.1 + 0.1 u + 0.15 c`.
    pub vignetting: Range,
    /// Noise sigma, 8-bit levels: `1.5 + 3.5 dimness + u`, dimness from the light level.
    pub noise_sigma: Range,
    /// Young (`g = 0`) leaf green.
    pub young_leaf_color: Rgb,
    /// Mature (`g = 1`) leaf green.
    pub mature_leaf_color: Rgb,
    /// Senesced tan (`s = 1`, one end).
    pub tan_color: Rgb,
    /// Senesced brown (`s = 1`, the other end).
    pub brown_color: Rgb,
    /// Light (dry) soil.
    pub light_soil_color: Rgb,
    /// Dark (moist) soil.
    pub dark_soil_color: Rgb,
    /// Neutral sun.
    pub neutral_sun_color: Rgb,
    /// Warm (low, evening) sun.
    pub warm_sun_color: Rgb,
    /// Autumn orchard canopy (`s = 1`).
    pub autumn_canopy_color: Rgb,
}

/// The ranges of random fields (see [`RandomRanges`] and `docs/synth.md`).
pub const RANDOM_RANGES: RandomRanges = RandomRanges {
    orchard_probability: 0.2,
    row_spacing_m: [0.5, 1.0],
    orchard_row_spacing_m: [3.0, 6.0],
    plant_spacing_m: [0.12, 0.25],
    tree_spacing_m: [1.2, 3.5],
    spacing_jitter: [0.15, 0.4],
    gap_probability: [0.0, 0.08],
    gap_max_plants: [1, 5],
    plant_height_m: [0.2, 2.8],
    plant_height_spread: 0.15,
    leaves_min: [4, 10],
    leaf_length_m: [0.22, 0.85],
    leaf_width_m: [0.045, 0.085],
    leaf_rise_min_deg: [35.0, 15.0],
    leaf_droop_min_deg: [40.0, 60.0],
    dead_leaf_fraction: [0.02, 0.6],
    canopy_leaves_per_m: [0.0, 11.0],
    fallen_leaves_per_m2: [0.0, 16.1],
    weeds_per_m2: [0.2, 5.0],
    trunk_height_min_m: [0.5, 1.2],
    trunk_diameter_m: [0.07, 0.25],
    canopy_radius_m: [0.6, 2.0],
    canopy_height_m: [0.9, 3.0],
    residue_cover: [0.0, 0.6],
    grass_cover: [0.0, 0.25],
    orchard_grass_cover: [0.4, 0.95],
    sun_elevation_min_deg: [8.0, 60.0],
    cloud_cover: [0.0, 1.0],
    sun_intensity: [0.3, 1.05],
    ambient: [0.3, 0.45],
    haze_distance_m: [15.0, 150.0],
    exposure_min_ev: [-0.6, -0.2],
    exposure_max_ev: [0.2, 0.5],
    white_balance_jitter: [0.02, 0.08],
    vignetting: [0.1, 0.35],
    noise_sigma: [1.0, 6.0],
    young_leaf_color: [95.0, 155.0, 55.0],
    mature_leaf_color: [45.0, 95.0, 30.0],
    tan_color: [175.0, 150.0, 105.0],
    brown_color: [125.0, 98.0, 68.0],
    light_soil_color: [185.0, 155.0, 120.0],
    dark_soil_color: [95.0, 75.0, 55.0],
    neutral_sun_color: [255.0, 250.0, 240.0],
    warm_sun_color: [255.0, 212.0, 160.0],
    autumn_canopy_color: [165.0, 130.0, 60.0],
};

/// The latent variables of a draw; every domain field derives from them.
#[derive(Debug, Clone, Copy)]
struct Latents {
    orchard: bool,
    /// 0 = seedlings / young trees, 1 = mature / old trees.
    growth: f64,
    /// 0 = green, 1 = fully senesced (or autumn for orchards).
    senescence: f64,
    row_spacing: f64,
    /// 0 = dark soil, 1 = light soil.
    soil: f64,
    /// 0 = clean, 1 = weedy.
    clutter: f64,
    /// 0 = clear, 1 = overcast.
    overcast: f64,
    /// Lower end of the sun elevation range, degrees.
    sun_min_deg: f64,
    /// Width of the sun elevation range, degrees.
    sun_width_deg: f64,
    /// 0 = neutral, 1 = warm sun.
    warmth: f64,
    /// 0 = dry clear air, 1 = humid.
    humidity: f64,
    /// Canopy closure overhead (derived from growth and spacing).
    closure: f64,
}

/// Uniform in `[r[0], r[1]]` (either order).
fn uniform(rng: &mut ChaCha8Rng, r: Range) -> f64 {
    let (lo, hi) = if r[0] <= r[1] {
        (r[0], r[1])
    } else {
        (r[1], r[0])
    };
    if hi > lo {
        rng.random_range(lo..=hi)
    } else {
        lo
    }
}

/// Linear interpolation from `r[0]` (t = 0) to `r[1]` (t = 1).
fn lerp(r: Range, t: f64) -> f64 {
    r[0] + (r[1] - r[0]) * t
}

/// Rounded to 3 decimals (exact in JSON: the shortest decimal reads back to the same f64).
fn r3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// A positive `[lo, hi]` range, rounded, `lo >= 0.001` and `lo <= hi`.
fn pos_range(lo: f64, hi: f64) -> Range {
    let lo = r3(lo).max(0.001);
    [lo, r3(hi).max(lo)]
}

/// A range around `centre` with half-width `spread` (fraction of the centre).
fn around(centre: f64, spread: f64) -> Range {
    pos_range(centre * (1.0 - spread), centre * (1.0 + spread))
}

/// A `[0, 1]` fraction, rounded.
fn frac(x: f64) -> f64 {
    r3(x.clamp(0.0, 1.0))
}

/// `a` to `b` by `t`, per channel, rounded to whole levels in 0..=255.
fn mix(a: Rgb, b: Rgb, t: f64) -> Rgb {
    let t = t.clamp(0.0, 1.0);
    let mut out = [0.0; 3];
    for k in 0..3 {
        out[k] = (a[k] + (b[k] - a[k]) * t).round().clamp(0.0, 255.0);
    }
    out
}

/// `c` scaled by `f` and shifted by `add`, per channel, rounded to whole levels in 0..=255.
fn tint(c: Rgb, f: f64, add: [f64; 3]) -> Rgb {
    let mut out = [0.0; 3];
    for k in 0..3 {
        out[k] = (c[k] * f + add[k]).round().clamp(0.0, 255.0);
    }
    out
}

/// A colour jittered by up to `amount` levels per channel.
fn jitter(rng: &mut ChaCha8Rng, c: Rgb, amount: f64) -> Rgb {
    let add = [
        rng.random_range(-amount..=amount),
        rng.random_range(-amount..=amount),
        rng.random_range(-amount..=amount),
    ];
    tint(c, 1.0, add)
}

fn draw_latents(rng: &mut ChaCha8Rng) -> Latents {
    let r = &RANDOM_RANGES;
    let orchard = rng.random_bool(r.orchard_probability);
    let growth: f64 = rng.random();
    let senescence = if orchard {
        // Mostly green trees; some autumn colour.
        0.8 * rng.random::<f64>().powi(2)
    } else {
        // Seedlings are green; senescence opens up from mid season on.
        let ceiling = ((growth - 0.3) / 0.5).clamp(0.0, 1.0);
        ceiling * rng.random::<f64>().powf(0.7)
    };
    let row_spacing = if orchard {
        (uniform(rng, r.orchard_row_spacing_m) * 100.0).round() / 100.0
    } else {
        (uniform(rng, r.row_spacing_m) * 100.0).round() / 100.0
    };
    let soil: f64 = rng.random();
    let clutter: f64 = rng.random();
    let overcast = rng.random::<f64>().powf(1.3);
    let sun_min_deg = uniform(rng, r.sun_elevation_min_deg);
    let sun_width_deg = rng.random_range(10.0..=25.0);
    let low_sun = (1.0 - (sun_min_deg - 8.0) / 40.0).clamp(0.0, 1.0);
    let warmth = (0.6 * rng.random::<f64>() + 0.5 * low_sun).clamp(0.0, 1.0);
    let humidity: f64 = rng.random();
    let closure = if orchard {
        0.0
    } else {
        let by_growth = ((growth - 0.55) / 0.35).clamp(0.0, 1.0) * rng.random_range(0.6..=1.3);
        let by_spacing = (0.76 / row_spacing).clamp(0.75, 1.25);
        (by_growth * by_spacing).clamp(0.0, 1.0)
    };
    Latents {
        orchard,
        growth,
        senescence,
        row_spacing,
        soil,
        clutter,
        overcast,
        sun_min_deg,
        sun_width_deg,
        warmth,
        humidity,
        closure,
    }
}

fn draw_layout(rng: &mut ChaCha8Rng, z: &Latents) -> Layout {
    let r = &RANDOM_RANGES;
    if z.orchard {
        Layout {
            row_spacing_m: Some(z.row_spacing),
            rows_per_side: rng.random_range(2..=3),
            view_distance_m: r3(rng.random_range(50.0..=70.0)),
            far_rows: true,
            plant_spacing_m: r3(uniform(rng, r.tree_spacing_m)),
            spacing_jitter: r3(rng.random_range(0.08..=0.25)),
            gap_probability: r3(uniform(rng, r.gap_probability)),
            gap_max_plants: rng.random_range(1..=2),
            row_jitter_m: r3(rng.random_range(0.03..=0.1)),
        }
    } else {
        // Short crops show far rows; tall ones hide them (and cost time to model).
        let rows_per_side = if z.growth < 0.35 {
            rng.random_range(4..=5)
        } else {
            3
        };
        Layout {
            row_spacing_m: Some(z.row_spacing),
            rows_per_side,
            view_distance_m: r3(lerp([45.0, 35.0], z.growth) + rng.random_range(-3.0..=3.0)),
            far_rows: true,
            plant_spacing_m: r3(uniform(rng, r.plant_spacing_m)),
            spacing_jitter: r3(uniform(rng, r.spacing_jitter)),
            gap_probability: r3(uniform(rng, r.gap_probability)),
            gap_max_plants: rng.random_range(r.gap_max_plants[0]..=r.gap_max_plants[1]),
            row_jitter_m: r3(rng.random_range(0.01..=0.03)),
        }
    }
}

/// The green of a leaf (young to mature) and its senesced tan/brown, mixed by senescence.
struct LeafColours {
    leaf: Rgb,
    tip: Rgb,
    stalk: Rgb,
    dead: Rgb,
    senesced: Rgb,
}

fn draw_leaf_colours(rng: &mut ChaCha8Rng, z: &Latents) -> LeafColours {
    let r = &RANDOM_RANGES;
    let s = z.senescence;
    let green_t = (0.8 * z.growth + 0.2 * rng.random::<f64>()).clamp(0.0, 1.0);
    let green = jitter(
        rng,
        mix(r.young_leaf_color, r.mature_leaf_color, green_t),
        6.0,
    );
    let senesced = mix(r.tan_color, r.brown_color, rng.random());
    let green_tip = tint(green, 1.05, [20.0, 18.0, 10.0]);
    let senesced_tip = tint(senesced, 0.88, [0.0; 3]);
    let green_stalk = mix([120.0, 150.0, 70.0], [95.0, 125.0, 55.0], z.growth);
    let dead = mix(
        [170.0, 150.0, 95.0],
        [128.0, 100.0, 70.0],
        0.7 * s + 0.3 * rng.random::<f64>(),
    );
    LeafColours {
        leaf: mix(green, senesced, s),
        tip: mix(green_tip, senesced_tip, 1.3 * s),
        stalk: mix(green_stalk, [170.0, 150.0, 105.0], s),
        dead,
        senesced,
    }
}

fn draw_corn(rng: &mut ChaCha8Rng, z: &Latents, col: &LeafColours) -> CornPlant {
    let r = &RANDOM_RANGES;
    let (g, s) = (z.growth, z.senescence);
    let height = around(lerp(r.plant_height_m, g), r.plant_height_spread);
    let leaves_lo = (lerp([f64::from(r.leaves_min[0]), f64::from(r.leaves_min[1])], g)
        + rng.random_range(-1.0..=1.0))
    .round()
    .clamp(3.0, 12.0) as u32;
    let leaves_hi = leaves_lo + rng.random_range(3..=4);
    let rise_lo = (lerp(r.leaf_rise_min_deg, g) - 15.0 * s + rng.random_range(0.0..=5.0)).max(0.0);
    let rise_hi = rise_lo + rng.random_range(35.0..=40.0);
    let droop_lo = lerp(r.leaf_droop_min_deg, g) + 45.0 * s;
    let droop_hi = droop_lo + rng.random_range(60.0..=90.0);
    CornPlant {
        height_m: height,
        lean_deg: r3(5.0 + rng.random_range(0.0..=4.0) + 5.0 * s),
        stalk_diameter_m: r3(lerp([0.015, 0.028], g) * rng.random_range(0.9..=1.1)),
        stalk_color: col.stalk,
        leaves: [leaves_lo, leaves_hi],
        leaf_length_m: around(lerp(r.leaf_length_m, g), 0.2),
        leaf_width_m: around(lerp(r.leaf_width_m, g), 0.18),
        leaf_rise_deg: [r3(rise_lo), r3(rise_hi)],
        leaf_droop_deg: [r3(droop_lo), r3(droop_hi)],
        lowest_leaf: r3(rng.random_range(0.08..=0.14)),
        leaf_color: col.leaf,
        leaf_tip_color: col.tip,
        dead_leaf_fraction: frac(0.02 + 0.04 * g + 0.54 * s),
        dead_leaf_color: col.dead,
        color_jitter: frac(rng.random_range(0.12..=0.17) + 0.06 * s),
    }
}

fn draw_tree(rng: &mut ChaCha8Rng, z: &Latents) -> TreePlant {
    let r = &RANDOM_RANGES;
    let g = z.growth;
    let trunk_lo = lerp([r.trunk_height_min_m[0], 1.0], g)
        + rng.random_range(0.0..=(r.trunk_height_min_m[1] - 1.0));
    let trunk_hi = trunk_lo + rng.random_range(0.3..=0.6);
    let mut radius = around(lerp(r.canopy_radius_m, g), 0.25);
    // Keep the corridor open: the widest canopy reaches at most 0.42 of the row spacing.
    let cap = (0.42 * z.row_spacing * 1000.0).floor() / 1000.0;
    if radius[1] > cap {
        radius = pos_range(radius[0].min(0.7 * cap), cap);
    }
    let greens = mix([40.0, 85.0, 30.0], [85.0, 130.0, 50.0], rng.random());
    let canopy_color = mix(
        jitter(rng, greens, 6.0),
        r.autumn_canopy_color,
        z.senescence,
    );
    let bark = mix([80.0, 68.0, 55.0], [130.0, 118.0, 100.0], rng.random());
    let trunk_color = jitter(rng, bark, 5.0);
    TreePlant {
        trunk_height_m: pos_range(trunk_lo, trunk_hi),
        trunk_diameter_m: around(lerp(r.trunk_diameter_m, g), 0.35),
        lean_deg: r3(rng.random_range(3.0..=8.0)),
        trunk_color,
        canopy_radius_m: radius,
        canopy_height_m: around(lerp(r.canopy_height_m, g), 0.25),
        canopy_color,
        color_jitter: frac(rng.random_range(0.15..=0.25)),
        canopy_roughness: frac(rng.random_range(0.1..=0.3)),
    }
}

fn draw_clutter(rng: &mut ChaCha8Rng, z: &Latents, col: &LeafColours) -> Clutter {
    let (g, s, k) = (z.growth, z.senescence, z.clutter);
    let weed_green = jitter(rng, [85.0, 130.0, 48.0], 10.0);
    let fallen = if z.orchard {
        rng.random_range(0.0..=0.6) + 4.0 * s
    } else {
        (1.5 * ((g - 0.5) / 0.5).max(0.0) + 10.0 * s) * rng.random_range(0.6..=1.4)
    };
    let fallen_len = if z.orchard {
        pos_range(0.05, rng.random_range(0.08..=0.12))
    } else {
        pos_range(0.1 + 0.1 * g, 0.2 + 0.4 * g)
    };
    let fallen_color = if z.orchard {
        mix([140.0, 120.0, 70.0], [120.0, 95.0, 60.0], s)
    } else {
        tint(mix(col.dead, col.senesced, 0.5), 0.95, [0.0; 3])
    };
    Clutter {
        weeds_per_m2: r3(0.2 + 4.8 * k * k),
        weed_height_m: pos_range(0.03 + 0.03 * g, 0.08 + 0.1 * g),
        weed_color: mix(weed_green, [120.0, 110.0, 70.0], 0.6 * s),
        fallen_leaves_per_m2: r3(fallen),
        fallen_leaf_length_m: fallen_len,
        fallen_leaf_color: fallen_color,
    }
}

fn draw_canopy(rng: &mut ChaCha8Rng, z: &Latents, plant: &Plant, col: &LeafColours) -> Canopy {
    let h = match plant {
        Plant::Corn(c) => 0.5 * (c.height_m[0] + c.height_m[1]),
        Plant::Tree(_) | Plant::Marker(_) => 2.0,
    };
    let g = z.growth;
    Canopy {
        leaves_per_m: r3(11.0 * z.closure),
        height_m: pos_range(0.35 * h, 0.85 * h),
        leaf_length_m: pos_range(0.45 + 0.1 * g, 0.8 + 0.1 * g + rng.random_range(0.0..=0.05)),
        leaf_width_m: pos_range(0.05 + 0.01 * g, 0.08 + 0.01 * g),
        color: tint(col.leaf, 0.88, [0.0; 3]),
    }
}

fn draw_ground(rng: &mut ChaCha8Rng, z: &Latents) -> Ground {
    let r = &RANDOM_RANGES;
    let redness = rng.random_range(-1.0..=1.0);
    let soil = tint(
        mix(r.dark_soil_color, r.light_soil_color, z.soil),
        1.0,
        [8.0 * redness, 0.0, -6.0 * redness],
    );
    let soil_dark = tint(soil, rng.random_range(0.62..=0.75), [0.0; 3]);
    let residue_color = mix([195.0, 175.0, 130.0], [130.0, 115.0, 80.0], rng.random());
    let dryness = if z.orchard {
        0.5 * z.senescence + 0.4 * rng.random::<f64>()
    } else {
        z.senescence
    };
    let grass_color = mix(
        jitter(rng, [90.0, 135.0, 55.0], 8.0),
        [150.0, 135.0, 80.0],
        dryness,
    );
    let (residue, grass, occlusion) = if z.orchard {
        (
            rng.random_range(0.0..=0.1),
            uniform(rng, r.orchard_grass_cover),
            rng.random_range(0.15..=0.3),
        )
    } else {
        let residue = 0.55 * rng.random::<f64>().powf(1.5) + 0.1 * z.senescence;
        let grass = r.grass_cover[1] * ((z.clutter - 0.4) / 0.6).max(0.0);
        (
            residue.min(r.residue_cover[1]),
            grass,
            0.1 + 0.35 * z.growth,
        )
    };
    Ground {
        soil_color: soil,
        soil_dark_color: soil_dark,
        clod_size_m: r3(rng.random_range(0.03..=0.07)),
        contrast: frac(rng.random_range(0.35..=0.6)),
        residue_cover: frac(residue),
        residue_color,
        grass_cover: frac(grass),
        grass_color,
        patchiness: frac(rng.random_range(0.2..=0.5)),
        row_occlusion: frac(occlusion),
    }
}

fn draw_light(rng: &mut ChaCha8Rng, z: &Latents) -> Light {
    let r = &RANDOM_RANGES;
    let o = z.overcast;
    let el_lo = z.sun_min_deg;
    let el_hi = (el_lo + z.sun_width_deg).min(85.0);
    let azimuth = if rng.random_bool(0.7) {
        [-180.0, 180.0]
    } else {
        let a: f64 = rng.random_range(-180.0..=180.0);
        [r3(a - 40.0), r3(a + 40.0)]
    };
    // A low sun is dimmer; clouds dim it further and raise the share of sky light.
    let height_factor = 0.75 + 0.25 * ((0.5 * (el_lo + el_hi) - 8.0) / 40.0).clamp(0.0, 1.0);
    let sun = lerp([r.sun_intensity[1], r.sun_intensity[0]], o) * height_factor;
    let ambient = lerp(r.ambient, o) * (1.0 - 0.65 * z.closure);
    let clear_h = [200.0, 215.0, 230.0];
    let clear_z = [105.0, 145.0, 210.0];
    let grey_h = [205.0, 205.0, 205.0];
    let grey_z = [165.0, 170.0, 180.0];
    let horizon = mix(
        mix(clear_h, grey_h, o),
        [235.0, 205.0, 175.0],
        0.35 * z.warmth * (1.0 - o),
    );
    let cloud_lo = 0.8 * o;
    let self_shadow = if z.orchard {
        rng.random_range(0.2..=0.4)
    } else {
        0.1 + 0.6 * z.growth + rng.random_range(0.0..=0.1)
    };
    Light {
        sun_elevation_deg: [r3(el_lo), r3(el_hi)],
        sun_azimuth_deg: azimuth,
        sun_intensity: pos_range(sun - 0.12, sun + 0.12),
        sun_color: mix(r.neutral_sun_color, r.warm_sun_color, z.warmth),
        ambient: pos_range(ambient - 0.05, ambient + 0.05),
        sky_horizon_color: horizon,
        sky_zenith_color: mix(clear_z, grey_z, o),
        cloud_cover: [frac(cloud_lo), frac(cloud_lo + 0.3)],
        plant_self_shadow: frac(self_shadow),
    }
}

fn draw_sensor(rng: &mut ChaCha8Rng, z: &Latents, light: &Light, canopy: &Canopy) -> Sensor {
    let r = &RANDOM_RANGES;
    let haze = (r.haze_distance_m[1] * (1.0 - 0.7 * z.humidity) * (1.0 - 0.6 * z.closure))
        .max(r.haze_distance_m[0]);
    let haze_color = mix(
        light.sky_horizon_color,
        tint(canopy.color, 1.3, [0.0; 3]),
        z.closure,
    );
    let level = 0.5 * (light.sun_intensity[0] + light.sun_intensity[1])
        + 0.5 * (light.ambient[0] + light.ambient[1]);
    let dimness = (1.0 - level / 1.4).clamp(0.0, 1.0);
    let noise = (1.5 + 3.5 * dimness + rng.random_range(0.0..=1.0))
        .clamp(r.noise_sigma[0], r.noise_sigma[1]);
    Sensor {
        haze_distance_m: r3(haze),
        haze_color,
        exposure_ev: [
            r3(uniform(rng, r.exposure_min_ev)),
            r3(uniform(rng, r.exposure_max_ev)),
        ],
        white_balance_jitter: frac(uniform(rng, r.white_balance_jitter)),
        vignetting: frac(0.1 + 0.1 * rng.random::<f64>() + 0.15 * z.closure),
        noise_sigma: r3(noise),
    }
}

/// Words for the description: soil, clutter and light.
fn describe(seed: u64, z: &Latents, light: &Light) -> String {
    let kind = if z.orchard { "orchard" } else { "corn" };
    let soil = if z.soil < 0.33 {
        "dark soil"
    } else if z.soil > 0.67 {
        "light soil"
    } else {
        "mid soil"
    };
    let weeds = if z.clutter > 0.7 { ", weedy" } else { "" };
    let sky = if z.overcast > 0.65 {
        "overcast"
    } else if light.sun_elevation_deg[1] < 30.0 {
        "low sun"
    } else if light.sun_elevation_deg[0] > 45.0 {
        "high sun"
    } else if z.overcast > 0.35 {
        "partly cloudy"
    } else {
        "sunny"
    };
    format!(
        "random field {seed}: {kind}, growth {:.2}, senescence {:.2}, row spacing {:.2} m, \
         {soil}{weeds}, {sky}",
        z.growth, z.senescence, z.row_spacing
    )
}

/// Draw a plausible random field for `seed` (the same seed gives the same domain): name
/// `random-<seed>`, a description of what was drawn, row spacing set explicitly
/// (`layout.row_spacing_m`), corn (about 80 %) or orchard trees. Orchards want the orchard rig
/// ([`needs_orchard_rig`], [`orchard_rig`]). Every draw passes [`Domain::validate`].
pub fn random_domain(seed: u64) -> Domain {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let z = draw_latents(&mut rng);
    let col = draw_leaf_colours(&mut rng, &z);
    let layout = draw_layout(&mut rng, &z);
    let plant = if z.orchard {
        Plant::Tree(draw_tree(&mut rng, &z))
    } else {
        Plant::Corn(draw_corn(&mut rng, &z, &col))
    };
    let clutter = draw_clutter(&mut rng, &z, &col);
    let canopy = draw_canopy(&mut rng, &z, &plant, &col);
    let ground = draw_ground(&mut rng, &z);
    let light = draw_light(&mut rng, &z);
    let sensor = draw_sensor(&mut rng, &z, &light, &canopy);
    Domain {
        name: format!("random-{seed}"),
        description: describe(seed, &z, &light),
        layout,
        plant,
        clutter,
        canopy,
        ground,
        light,
        sensor,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generate::{PoseRanges, RenderOptions, Synthesizer};

    const SEEDS: u64 = 300;

    fn shipped(name: &str) -> Domain {
        Domain::resolve(name).unwrap_or_else(|e| panic!("{e}"))
    }

    fn corn(d: &Domain) -> Option<&CornPlant> {
        match &d.plant {
            Plant::Corn(c) => Some(c),
            _ => None,
        }
    }

    fn is_green(c: Rgb) -> bool {
        c[1] > c[0] + 25.0 && c[1] > c[2] + 25.0
    }

    fn is_brown(c: Rgb) -> bool {
        c[0] > c[1] && c[1] > c[2] && c[0] > c[2] + 30.0
    }

    #[test]
    fn every_draw_validates() {
        for seed in 0..SEEDS {
            let d = random_domain(seed);
            if let Err(e) = d.validate(&d.name) {
                panic!("seed {seed}: {e}");
            }
            assert_eq!(d.name, format!("random-{seed}"));
            assert!(d.description.starts_with(&format!("random field {seed}: ")));
            assert!(d.layout.row_spacing_m.is_some());
        }
        // Far seeds too.
        for seed in [u64::MAX, u64::MAX / 3, 1 << 40] {
            let d = random_domain(seed);
            assert!(d.validate(&d.name).is_ok(), "seed {seed}");
        }
    }

    #[test]
    fn same_seed_same_domain_and_different_seeds_differ() {
        assert_eq!(random_domain(17), random_domain(17));
        for seed in 0..50 {
            assert_ne!(random_domain(seed), random_domain(seed + 1), "seed {seed}");
        }
    }

    #[test]
    fn json_round_trips() {
        for seed in 0..SEEDS {
            let d = random_domain(seed);
            let back = Domain::from_json_str(&d.to_json_pretty(), "round trip")
                .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            assert_eq!(back, d, "seed {seed}");
        }
    }

    #[test]
    fn draws_cover_the_shipped_domains() {
        let early = shipped("early-corn");
        let late_green = shipped("late-green-corn");
        let early_h = corn(&early).map_or(f64::NAN, |c| c.height_m[0]);
        let late_h = corn(&late_green).map_or(f64::NAN, |c| c.height_m[1]);
        let draws: Vec<Domain> = (0..SEEDS).map(random_domain).collect();
        let corns: Vec<&CornPlant> = draws.iter().filter_map(corn).collect();
        let trees = draws.iter().filter(|d| needs_orchard_rig(d)).count();
        assert!(
            (30..=100).contains(&trees),
            "{trees} orchards in {SEEDS} draws"
        );
        assert_eq!(corns.len() + trees, draws.len());
        let min_h = corns.iter().map(|c| c.height_m[0]).fold(f64::MAX, f64::min);
        let max_h = corns.iter().map(|c| c.height_m[1]).fold(0.0, f64::max);
        assert!(min_h < early_h, "lowest plants {min_h} m vs {early_h} m");
        assert!(max_h > late_h, "tallest plants {max_h} m vs {late_h} m");
        let green = corns.iter().filter(|c| is_green(c.leaf_color)).count();
        let brown = corns.iter().filter(|c| is_brown(c.leaf_color)).count();
        assert!(green > 50 && brown > 5, "green {green}, brown {brown}");
        // The shipped late-brown leaf colour is within reach.
        let lb = corn(&shipped("late-brown-corn")).map_or([0.0; 3], |c| c.leaf_color);
        assert!(is_brown(lb));
        let spacing = |orchard: bool| -> (f64, f64) {
            draws
                .iter()
                .filter(|d| needs_orchard_rig(d) == orchard)
                .filter_map(|d| d.layout.row_spacing_m)
                .fold((f64::MAX, 0.0), |(lo, hi), s| (lo.min(s), hi.max(s)))
        };
        let (lo, hi) = spacing(false);
        assert!(
            (0.5..0.55).contains(&lo) && hi > 0.95 && hi <= 1.0,
            "{lo}..{hi}"
        );
        let (lo, hi) = spacing(true);
        assert!(
            (3.0..3.3).contains(&lo) && hi > 5.7 && hi <= 6.0,
            "{lo}..{hi}"
        );
        // Some closed canopies, some open skies; low and high suns; overcast and clear.
        assert!(draws.iter().any(|d| d.canopy.leaves_per_m > 8.0));
        assert!(draws.iter().any(|d| d.canopy.leaves_per_m == 0.0));
        assert!(draws.iter().any(|d| d.light.sun_elevation_deg[0] < 10.0));
        assert!(draws.iter().any(|d| d.light.sun_elevation_deg[1] > 70.0));
        assert!(draws.iter().any(|d| d.light.cloud_cover[0] > 0.7));
        assert!(draws.iter().any(|d| d.light.cloud_cover[1] < 0.35));
        // Light and dark soils beyond the shipped ones.
        let luma = |c: Rgb| (c[0] + c[1] + c[2]) / 3.0;
        let soils: Vec<f64> = draws.iter().map(|d| luma(d.ground.soil_color)).collect();
        let lightest = soils.iter().copied().fold(0.0, f64::max);
        let darkest = soils.iter().copied().fold(f64::MAX, f64::min);
        assert!(lightest > luma(early.ground.soil_color), "{lightest}");
        assert!(darkest < luma(late_green.ground.soil_color), "{darkest}");
    }

    #[test]
    fn draws_are_coherent() {
        for seed in 0..SEEDS {
            let d = random_domain(seed);
            if let Some(c) = corn(&d) {
                // Seedlings have no canopy overhead and few dead leaves.
                if c.height_m[1] < 0.8 {
                    assert_eq!(d.canopy.leaves_per_m, 0.0, "seed {seed}");
                    assert!(c.dead_leaf_fraction < 0.2, "seed {seed}");
                }
                if c.dead_leaf_fraction > 0.45 {
                    assert!(!is_green(c.leaf_color), "seed {seed}: {:?}", c.leaf_color);
                }
            }
            if let Plant::Tree(t) = &d.plant {
                let s = d.layout.row_spacing_m.unwrap_or(0.0);
                assert!(t.canopy_radius_m[1] <= 0.42 * s + 1e-9, "seed {seed}");
                assert_eq!(d.canopy.leaves_per_m, 0.0);
            }
        }
    }

    #[test]
    fn orchard_rig_is_the_shipped_file() {
        let rig = orchard_rig().unwrap_or_else(|e| panic!("{e}"));
        assert!(rig.mount.height_m > Rig::default_rig().mount.height_m);
        assert!(rig.field.row_spacing_m > 1.0);
    }

    /// Default poses see the rows of every draw on the rig it asks for.
    #[test]
    fn poses_see_the_rows_on_the_rig_each_draw_needs() {
        use adacrop_geometry::{Pose, projection::stereo_keypoints};
        let orchard = orchard_rig().unwrap_or_else(|e| panic!("{e}"));
        let p = PoseRanges::default();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for seed in 0..SEEDS {
            let d = random_domain(seed);
            let mut rig = if needs_orchard_rig(&d) {
                orchard
            } else {
                Rig::default_rig()
            };
            rig.field.row_spacing_m = d.layout.row_spacing_m.unwrap_or(rig.field.row_spacing_m);
            let o = rig.field.max_lateral_offset_m();
            assert!(o > 0.0, "seed {seed}");
            let mut ok = 0;
            for _ in 0..50 {
                let pose = Pose::from_degrees(
                    rng.random_range(-o..=o),
                    rng.random_range(-p.heading_deg..=p.heading_deg),
                    rng.random_range(-p.pitch_deg..=p.pitch_deg),
                    rng.random_range(-p.roll_deg..=p.roll_deg),
                );
                ok += usize::from(stereo_keypoints(&rig, &pose).is_ok());
            }
            assert!(ok >= 40, "seed {seed}: {ok} of 50 poses see the rows");
        }
    }

    /// Small renders of some draws are neither blank nor saturated.
    #[test]
    fn renders_are_neither_blank_nor_saturated() {
        let orchard = orchard_rig().unwrap_or_else(|e| panic!("{e}"));
        for seed in 0..16 {
            let d = random_domain(seed);
            let mut rig = if needs_orchard_rig(&d) {
                orchard
            } else {
                Rig::default_rig()
            };
            rig.camera.width = 80;
            rig.camera.height = 56;
            rig.camera.fx /= 4.0;
            rig.camera.fy /= 4.0;
            rig.camera.cx = 39.5;
            rig.camera.cy = 27.5;
            let s = Synthesizer::new(d, &rig, RenderOptions { supersample: 1 })
                .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            let f = s
                .render_frame(3, 0, &PoseRanges::default())
                .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            let img = &f.images.left;
            let n = f64::from(img.width() * img.height());
            let lum: Vec<f64> = img
                .pixels()
                .map(|p| {
                    0.299 * f64::from(p.0[0])
                        + 0.587 * f64::from(p.0[1])
                        + 0.114 * f64::from(p.0[2])
                })
                .collect();
            let mean = lum.iter().sum::<f64>() / n;
            let sd = (lum.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / n).sqrt();
            let clipped = img.pixels().filter(|p| p.0.contains(&255)).count() as f64 / n;
            let desc = &s.domain().description;
            assert!((15.0..=240.0).contains(&mean), "{desc}: mean {mean:.1}");
            assert!(sd > 5.0, "{desc}: luminance sd {sd:.1}");
            assert!(clipped < 0.05, "{desc}: {:.1} % clipped", 100.0 * clipped);
        }
    }
}
