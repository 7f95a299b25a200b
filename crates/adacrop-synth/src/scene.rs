//! The 3D scene of one frame: plants, clutter and canopy as shaded triangles in world
//! coordinates (grouped per object for culling), and the sun's ground shadow map.
//!
//! The same scene is rendered from the left and the right camera, so disparity is physical.
//! Rows stand at world `X = (i + 1/2) s`; the corridor's rows are `X = -s/2` and `X = +s/2`.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::color::{Lin, lin, mix3, mul3, scale3};
use crate::domain::{CornPlant, Domain, MarkerPlant, Plant, Range, TreePlant};
use crate::math::{V3, add, cross, dot, fast_ceil, mulv, normalize, sub};

/// A triangle with per-vertex positions (world, metres) and shaded radiance (linear light).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tri {
    pub p: [V3; 3],
    pub c: [Lin; 3],
}

/// A contiguous run of triangles forming one object, with a bounding sphere for culling.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Group {
    pub start: usize,
    pub end: usize,
    pub centre: V3,
    pub radius: f32,
}

/// The lighting and camera look of one frame (drawn from the domain's ranges).
#[derive(Debug, Clone)]
pub(crate) struct Look {
    /// Unit vector from the ground towards the sun.
    pub sun: V3,
    /// Direct sun radiance (colour x intensity).
    pub sun_rad: Lin,
    /// Ambient (sky) light.
    pub ambient: Lin,
    pub sky_horizon: Lin,
    pub sky_zenith: Lin,
    pub cloud_cover: f32,
    pub haze: Lin,
    pub haze_distance: f32,
    pub exposure: f32,
    pub white_balance: Lin,
    pub vignetting: f32,
    pub noise_sigma: f32,
    pub plant_self_shadow: f32,
    /// Ground darkening near the rows (0..1).
    pub row_occlusion: f32,
    /// Top of the vegetation, metres (for self-shadowing).
    pub top_height: f32,
    /// Offset of the ground texture, metres.
    pub tex_offset: [f32; 2],
    pub cloud_offset: [f32; 2],
}

fn draw(rng: &mut ChaCha8Rng, r: Range) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..=r[1])
    } else {
        r[0]
    }
}

fn drawf(rng: &mut ChaCha8Rng, r: Range) -> f32 {
    draw(rng, r) as f32
}

/// Highest point of the domain's vegetation, metres.
pub(crate) fn top_height(domain: &Domain) -> f32 {
    let plant = match &domain.plant {
        Plant::Corn(c) => c.height_m[1] + 0.3 * c.leaf_length_m[1],
        Plant::Tree(t) => t.trunk_height_m[1] + t.canopy_height_m[1],
        Plant::Marker(_) => 0.1,
    };
    let canopy = if domain.canopy.leaves_per_m > 0.0 {
        domain.canopy.height_m[1]
    } else {
        0.0
    };
    plant.max(canopy).max(0.05) as f32
}

impl Look {
    /// Draw a frame's look from the domain.
    pub(crate) fn draw(domain: &Domain, rng: &mut ChaCha8Rng) -> Self {
        let l = &domain.light;
        let elev = draw(rng, l.sun_elevation_deg).to_radians() as f32;
        let az = draw(rng, l.sun_azimuth_deg).to_radians() as f32;
        let sun = [elev.cos() * az.sin(), elev.cos() * az.cos(), elev.sin()];
        let intensity = drawf(rng, l.sun_intensity);
        let ambient = drawf(rng, l.ambient);
        let sky_h = lin(l.sky_horizon_color);
        let sky_z = lin(l.sky_zenith_color);
        let sky_avg = mix3(sky_h, sky_z, 0.5);
        let sky_luma = (sky_avg[0] + sky_avg[1] + sky_avg[2]) / 3.0;
        let ambient_col = scale3(sky_avg, ambient / sky_luma.max(1e-3));
        let sky_level = 0.5 * intensity + ambient;
        let s = &domain.sensor;
        let wbj = s.white_balance_jitter as f32;
        let mut wb = [1.0; 3];
        for w in wb.iter_mut() {
            *w = 1.0 + wbj * rng.random_range(-1.0..=1.0_f32);
        }
        let ev = drawf(rng, s.exposure_ev);
        Self {
            sun,
            sun_rad: scale3(lin(l.sun_color), intensity),
            ambient: ambient_col,
            sky_horizon: scale3(sky_h, sky_level),
            sky_zenith: scale3(sky_z, sky_level),
            cloud_cover: drawf(rng, l.cloud_cover),
            haze: scale3(lin(s.haze_color), sky_level),
            haze_distance: s.haze_distance_m as f32,
            exposure: 2f32.powf(ev),
            white_balance: wb,
            vignetting: s.vignetting as f32,
            noise_sigma: s.noise_sigma as f32,
            plant_self_shadow: l.plant_self_shadow as f32,
            row_occlusion: domain.ground.row_occlusion as f32,
            top_height: top_height(domain),
            tex_offset: [rng.random_range(0.0..64.0), rng.random_range(0.0..64.0)],
            cloud_offset: [rng.random_range(0.0..100.0), rng.random_range(0.0..100.0)],
        }
    }

    /// Radiance of a vegetation vertex with albedo `albedo`, surface normal `n` (double-sided
    /// when `two_sided`), at height `z`.
    pub(crate) fn shade(&self, albedo: Lin, n: V3, z: f32, two_sided: bool) -> Lin {
        let ndl = dot(n, self.sun);
        let lambert = if two_sided {
            0.8 * ndl.abs() + 0.2 * ndl.max(0.0)
        } else {
            ndl.max(0.0)
        };
        let depth = (1.0 - (z / self.top_height).clamp(0.0, 1.0)) * self.plant_self_shadow;
        let sun_vis = (1.0 - depth).max(0.0);
        let amb = 0.55 + 0.45 * n[2].abs().max(0.0) * (1.0 - 0.5 * depth);
        let mut out = [0.0; 3];
        for k in 0..3 {
            out[k] = albedo[k]
                * (self.ambient[k] * amb * (1.0 - 0.6 * depth)
                    + self.sun_rad[k] * lambert * sun_vis);
        }
        out
    }

    /// Radiance of flat ground-level material with albedo `albedo` in full sun.
    pub(crate) fn shade_ground(&self, albedo: Lin, lit: f32) -> Lin {
        let sunz = self.sun[2].max(0.0) * lit;
        [
            albedo[0] * (self.ambient[0] + self.sun_rad[0] * sunz),
            albedo[1] * (self.ambient[1] + self.sun_rad[1] * sunz),
            albedo[2] * (self.ambient[2] + self.sun_rad[2] * sunz),
        ]
    }
}

/// Sun shadows on the ground: coverage of a ground grid by the plants projected along the sun.
#[derive(Debug, Clone)]
pub(crate) struct ShadowMap {
    x0: f32,
    y0: f32,
    cell: f32,
    nx: usize,
    ny: usize,
    data: Vec<f32>,
}

impl ShadowMap {
    fn new(x0: f32, x1: f32, y0: f32, y1: f32, cell: f32) -> Self {
        let nx = ((x1 - x0) / cell).ceil().max(1.0) as usize;
        let ny = ((y1 - y0) / cell).ceil().max(1.0) as usize;
        Self {
            x0,
            y0,
            cell,
            nx,
            ny,
            data: vec![0.0; nx * ny],
        }
    }

    /// Shadow (0 = lit, 1 = fully shadowed) at ground point `(x, y)`, bilinear.
    #[inline]
    pub(crate) fn at(&self, x: f32, y: f32) -> f32 {
        let gx = (x - self.x0) / self.cell - 0.5;
        let gy = (y - self.y0) / self.cell - 0.5;
        if gx < 0.0 || gy < 0.0 {
            return 0.0;
        }
        let ix = gx as usize;
        let iy = gy as usize;
        if ix + 1 >= self.nx || iy + 1 >= self.ny {
            return 0.0;
        }
        let fx = gx - ix as f32;
        let fy = gy - iy as f32;
        let i = iy * self.nx + ix;
        let a = self.data[i];
        let b = self.data[i + 1];
        let c = self.data[i + self.nx];
        let d = self.data[i + self.nx + 1];
        let top = a + (b - a) * fx;
        let bottom = c + (d - c) * fx;
        top + (bottom - top) * fy
    }

    fn splat(&mut self, tri: &Tri, sun: V3) {
        if sun[2] <= 0.05 {
            return;
        }
        let mut q = [[0.0_f32; 2]; 3];
        for (k, p) in tri.p.iter().enumerate() {
            let t = p[2] / sun[2];
            q[k] = [
                (p[0] - t * sun[0] - self.x0) / self.cell,
                (p[1] - t * sun[1] - self.y0) / self.cell,
            ];
        }
        let area =
            (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[2][0] - q[0][0]) * (q[1][1] - q[0][1]);
        if area.abs() < 1e-6 {
            return;
        }
        let inv = 1.0 / area;
        // Edge functions of cell centres (x + 0.5, y + 0.5), as a x + b y + c.
        let edge = |i: usize, j: usize| {
            let a = (q[i][1] - q[j][1]) * inv;
            let b = (q[j][0] - q[i][0]) * inv;
            let c = (q[i][0] * q[j][1] - q[j][0] * q[i][1]) * inv + 0.5 * (a + b);
            (a, b, c)
        };
        let e = [edge(1, 2), edge(2, 0), edge(0, 1)];
        let ymin = q[0][1].min(q[1][1]).min(q[2][1]);
        let ymax = q[0][1].max(q[1][1]).max(q[2][1]);
        if ymax < 0.0 || ymin > self.ny as f32 {
            return;
        }
        let y0 = ymin.max(0.0) as usize;
        let y1 = (ymax.max(0.0) as usize).min(self.ny - 1);
        for y in y0..=y1 {
            let fy = y as f32;
            let mut lo = 0.0_f32;
            let mut hi = self.nx as f32 - 1.0;
            let mut empty = false;
            for &(a, b, c) in &e {
                let r = b * fy + c;
                if a > 0.0 {
                    lo = lo.max(-r / a);
                } else if a < 0.0 {
                    hi = hi.min(-r / a);
                } else if r < 0.0 {
                    empty = true;
                }
            }
            if empty || lo > hi {
                continue;
            }
            let x0 = fast_ceil(lo) as usize;
            let x1 = hi as usize;
            if x0 <= x1 {
                self.data[y * self.nx + x0..=y * self.nx + x1].fill(1.0);
            }
        }
    }

    /// Soften the hard coverage with a 3 x 3 box (penumbra).
    fn blur(&mut self) {
        let (nx, ny) = (self.nx, self.ny);
        let mut tmp = vec![0.0; nx * ny];
        for y in 0..ny {
            for x in 0..nx {
                let l = self.data[y * nx + x.saturating_sub(1)];
                let r = self.data[y * nx + (x + 1).min(nx - 1)];
                tmp[y * nx + x] = (l + self.data[y * nx + x] + r) / 3.0;
            }
        }
        for y in 0..ny {
            for x in 0..nx {
                let u = tmp[y.saturating_sub(1) * nx + x];
                let d = tmp[(y + 1).min(ny - 1) * nx + x];
                self.data[y * nx + x] = (u + tmp[y * nx + x] + d) / 3.0;
            }
        }
    }
}

/// All geometry of one frame.
#[derive(Debug, Clone)]
pub(crate) struct Scene {
    pub tris: Vec<Tri>,
    pub groups: Vec<Group>,
    pub shadow: ShadowMap,
    /// Row spacing, metres.
    pub row_spacing: f32,
    /// Rows per side (ground occlusion is applied only within them).
    pub rows_per_side: u32,
}

/// Collects triangles into groups.
struct Builder<'a> {
    tris: Vec<Tri>,
    groups: Vec<Group>,
    open: usize,
    look: &'a Look,
}

impl Builder<'_> {
    fn begin(&mut self) {
        self.open = self.tris.len();
    }

    fn end(&mut self) {
        let (start, end) = (self.open, self.tris.len());
        if end == start {
            return;
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for t in &self.tris[start..end] {
            for p in &t.p {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
        }
        let centre = mulv(add(lo, hi), 0.5);
        let radius = 0.5 * dot(sub(hi, lo), sub(hi, lo)).sqrt() + 1e-4;
        self.groups.push(Group {
            start,
            end,
            centre,
            radius,
        });
    }

    fn tri(&mut self, p: [V3; 3], c: [Lin; 3]) {
        self.tris.push(Tri { p, c });
    }

    /// The quad `p[0] p[1] p[2] p[3]` (in order around it) with colours `c`, as two triangles.
    fn quad(&mut self, p: [V3; 4], c: [Lin; 4]) {
        self.tri([p[0], p[1], p[2]], [c[0], c[1], c[2]]);
        self.tri([p[0], p[2], p[3]], [c[0], c[2], c[3]]);
    }

    /// A curved ribbon leaf from `base`: azimuth `psi`, base elevation `rise`, total downward turn
    /// `droop` (radians), `length`, widest `width`, colours from base to tip.
    #[allow(clippy::too_many_arguments)]
    fn leaf(
        &mut self,
        base: V3,
        psi: f32,
        rise: f32,
        droop: f32,
        length: f32,
        width: f32,
        c_base: Lin,
        c_tip: Lin,
        segs: usize,
        floor: f32,
    ) {
        let (sp, cp) = psi.sin_cos();
        let side = [-sp, cp, 0.0];
        let step = length / segs as f32;
        let mut prev = base;
        let mut prev_w = 0.35 * width;
        let mut prev_c = c_base;
        let mut prev_dir = [rise.cos() * cp, rise.cos() * sp, rise.sin()];
        for i in 1..=segs {
            let t = i as f32 / segs as f32;
            let th = rise - droop * (t - 0.5 / segs as f32);
            let dir = [th.cos() * cp, th.cos() * sp, th.sin()];
            let mut p = add(prev, mulv(dir, step));
            if p[2] < floor {
                p[2] = floor;
            }
            let w = width * (0.35 + 0.65 * (t / 0.25).min(1.0)) * (1.0 - t).powf(0.7);
            let col = mix3(c_base, c_tip, t);
            let n0 = normalize(cross(side, prev_dir));
            let n1 = normalize(cross(side, dir));
            let hw0 = mulv(side, 0.5 * prev_w);
            let hw1 = mulv(side, 0.5 * w);
            let a = sub(prev, hw0);
            let b = add(prev, hw0);
            let c = add(p, hw1);
            let d = sub(p, hw1);
            let sa = self.look.shade(prev_c, n0, a[2], true);
            let sb = self.look.shade(mulv(prev_c, 0.92), n0, b[2], true);
            let sc = self.look.shade(mulv(col, 0.92), n1, c[2], true);
            let sd = self.look.shade(col, n1, d[2], true);
            self.quad([a, b, c, d], [sa, sb, sc, sd]);
            prev = p;
            prev_w = w;
            prev_c = col;
            prev_dir = dir;
        }
    }

    /// A tapered `sides`-sided prism from `a` (radius `ra`) to `b` (radius `rb`).
    fn prism(&mut self, a: V3, b: V3, ra: f32, rb: f32, sides: usize, albedo: Lin) {
        let axis = normalize(sub(b, a));
        let helper = if axis[2].abs() < 0.9 {
            [0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let e1 = normalize(cross(axis, helper));
        let e2 = cross(axis, e1);
        let ring = |k: usize| {
            let ang = k as f32 / sides as f32 * std::f32::consts::TAU;
            add(mulv(e1, ang.cos()), mulv(e2, ang.sin()))
        };
        for k in 0..sides {
            let d0 = ring(k);
            let d1 = ring(k + 1);
            let p0 = add(a, mulv(d0, ra));
            let p1 = add(a, mulv(d1, ra));
            let p2 = add(b, mulv(d1, rb));
            let p3 = add(b, mulv(d0, rb));
            let c0 = self.look.shade(albedo, d0, p0[2], false);
            let c1 = self.look.shade(albedo, d1, p1[2], false);
            let c2 = self.look.shade(albedo, d1, p2[2], false);
            let c3 = self.look.shade(albedo, d0, p3[2], false);
            self.quad([p0, p1, p2, p3], [c0, c1, c2, c3]);
        }
    }
}

fn jitter_color(c: Lin, rng: &mut ChaCha8Rng, amount: f32) -> Lin {
    if amount <= 0.0 {
        return c;
    }
    let b = 1.0 + amount * rng.random_range(-1.0..=1.0_f32);
    let mut out = scale3(c, b);
    for ch in out.iter_mut() {
        *ch *= 1.0 + 0.4 * amount * rng.random_range(-1.0..=1.0_f32);
    }
    out
}

/// Segments per leaf at a given distance from the camera (level of detail).
fn leaf_segments(distance: f32) -> usize {
    if distance < 4.0 {
        6
    } else if distance < 10.0 {
        3
    } else if distance < 20.0 {
        2
    } else {
        1
    }
}

fn corn(b: &mut Builder, rng: &mut ChaCha8Rng, c: &CornPlant, base: V3, dist: f32) {
    let h = drawf(rng, c.height_m);
    let lean = rng.random_range(0.0..=c.lean_deg.max(0.0)) as f32 * std::f32::consts::PI / 180.0;
    let lean_az = rng.random_range(0.0..std::f32::consts::TAU);
    let axis = [
        lean.sin() * lean_az.cos(),
        lean.sin() * lean_az.sin(),
        lean.cos(),
    ];
    let top = add(base, mulv(axis, h));
    let jit = c.color_jitter as f32;
    let plant_tint = jitter_color([1.0, 1.0, 1.0], rng, jit);
    let r = 0.5 * c.stalk_diameter_m as f32;
    let sides = if dist < 8.0 { 4 } else { 3 };
    b.prism(
        base,
        top,
        r,
        0.45 * r,
        sides,
        mul3(lin(c.stalk_color), plant_tint),
    );
    let n = rng.random_range(c.leaves[0]..=c.leaves[1]) as usize;
    let psi0 = rng.random_range(0.0..std::f32::consts::TAU);
    let segs = leaf_segments(dist);
    let low = c.lowest_leaf as f32;
    // Far plants (a leaf is a pixel or two wide): every other leaf, a little wider.
    let (stride, widen) = if dist > 15.0 { (2, 1.3) } else { (1, 1.0) };
    for j in 0..n {
        let f = (j as f32 + 0.5) / n.max(1) as f32;
        let zf = (low + (1.0 - low) * f + rng.random_range(-0.04..=0.04_f32)).clamp(0.02, 1.0);
        let attach = add(base, mulv(axis, h * zf));
        let psi = psi0 + j as f32 * std::f32::consts::PI + rng.random_range(-0.5..=0.5_f32);
        let dead = rng.random_bool(c.dead_leaf_fraction.clamp(0.0, 1.0));
        let mut droop = drawf(rng, c.leaf_droop_deg).to_radians();
        let mut rise = drawf(rng, c.leaf_rise_deg).to_radians();
        let (cb, ct) = if dead {
            droop *= 1.4;
            rise *= 0.6;
            let d = jitter_color(lin(c.dead_leaf_color), rng, jit);
            (d, scale3(d, 0.85))
        } else {
            (
                mul3(jitter_color(lin(c.leaf_color), rng, 0.5 * jit), plant_tint),
                mul3(
                    jitter_color(lin(c.leaf_tip_color), rng, 0.5 * jit),
                    plant_tint,
                ),
            )
        };
        // Middle leaves are the longest on a corn plant.
        let size = 0.65 + 0.35 * (std::f32::consts::PI * f).sin();
        let length = drawf(rng, c.leaf_length_m) * size;
        let width = drawf(rng, c.leaf_width_m) * widen;
        if j % stride == 0 {
            b.leaf(attach, psi, rise, droop, length, width, cb, ct, segs, 0.004);
        }
    }
}

fn tree(b: &mut Builder, rng: &mut ChaCha8Rng, t: &TreePlant, base: V3, dist: f32) {
    let th = drawf(rng, t.trunk_height_m);
    let diameter = drawf(rng, t.trunk_diameter_m);
    let lean = rng.random_range(0.0..=t.lean_deg.max(0.0)) as f32 * std::f32::consts::PI / 180.0;
    let lean_az = rng.random_range(0.0..std::f32::consts::TAU);
    let axis = [
        lean.sin() * lean_az.cos(),
        lean.sin() * lean_az.sin(),
        lean.cos(),
    ];
    let cr = drawf(rng, t.canopy_radius_m);
    let ch = drawf(rng, t.canopy_height_m);
    let top = add(base, mulv(axis, th + 0.35 * ch));
    let jit = t.color_jitter as f32;
    let trunk_col = jitter_color(lin(t.trunk_color), rng, jit);
    b.prism(
        base,
        top,
        0.5 * diameter,
        0.3 * diameter,
        if dist < 15.0 { 6 } else { 4 },
        trunk_col,
    );
    // A few scaffold branches into the canopy.
    let crown_base = add(base, mulv(axis, th));
    for k in 0..3 {
        let ang = lean_az + k as f32 * 2.1 + rng.random_range(-0.4..=0.4_f32);
        let tip = add(
            crown_base,
            [0.6 * cr * ang.cos(), 0.6 * cr * ang.sin(), 0.45 * ch],
        );
        b.prism(
            crown_base,
            tip,
            0.22 * diameter,
            0.1 * diameter,
            3,
            trunk_col,
        );
    }
    let canopy_col = jitter_color(lin(t.canopy_color), rng, jit);
    let centre = add(crown_base, [0.0, 0.0, 0.5 * ch]);
    let (rings, segs) = if dist < 15.0 { (7, 12) } else { (4, 7) };
    let lumps = 1 + rng.random_range(1..=3);
    for l in 0..lumps {
        let (c, rx, rz) = if l == 0 {
            (centre, cr, 0.5 * ch)
        } else {
            let ang = rng.random_range(0.0..std::f32::consts::TAU);
            let off = [
                0.55 * cr * ang.cos(),
                0.55 * cr * ang.sin(),
                rng.random_range(-0.2..=0.3_f32) * ch,
            ];
            (
                add(centre, off),
                cr * rng.random_range(0.45..=0.7_f32),
                0.5 * ch * rng.random_range(0.5..=0.8_f32),
            )
        };
        blob(
            b,
            rng,
            c,
            rx,
            rz,
            rings,
            segs,
            canopy_col,
            t.canopy_roughness as f32,
            jit,
        );
    }
}

#[allow(clippy::too_many_arguments)]
fn blob(
    b: &mut Builder,
    rng: &mut ChaCha8Rng,
    centre: V3,
    rx: f32,
    rz: f32,
    rings: usize,
    segs: usize,
    albedo: Lin,
    rough: f32,
    jit: f32,
) {
    let mut verts = vec![[0.0_f32; 3]; (rings + 1) * segs];
    let mut normals = vec![[0.0_f32; 3]; (rings + 1) * segs];
    let mut cols = vec![[0.0_f32; 3]; (rings + 1) * segs];
    for i in 0..=rings {
        let phi = i as f32 / rings as f32 * std::f32::consts::PI;
        for j in 0..segs {
            let th = j as f32 / segs as f32 * std::f32::consts::TAU;
            let dir = [phi.sin() * th.cos(), phi.sin() * th.sin(), phi.cos()];
            let bump = if i == 0 || i == rings {
                1.0
            } else {
                1.0 + rough * rng.random_range(-1.0..=1.0_f32)
            };
            let p = add(
                centre,
                [dir[0] * rx * bump, dir[1] * rx * bump, dir[2] * rz * bump],
            );
            let k = i * segs + j;
            verts[k] = [p[0], p[1], p[2].max(0.02)];
            normals[k] = normalize([dir[0] / rx, dir[1] / rx, dir[2] / rz]);
            cols[k] = jitter_color(albedo, rng, 0.6 * jit);
        }
    }
    let shaded: Vec<Lin> = (0..verts.len())
        .map(|k| {
            let n = normals[k];
            // Inner leaves darken the lower half of a canopy.
            let occl = 0.55 + 0.45 * (0.5 + 0.5 * n[2]);
            scale3(b.look.shade(cols[k], n, verts[k][2], false), occl)
        })
        .collect();
    for i in 0..rings {
        for j in 0..segs {
            let a = i * segs + j;
            let bb = i * segs + (j + 1) % segs;
            let c = (i + 1) * segs + (j + 1) % segs;
            let d = (i + 1) * segs + j;
            b.quad(
                [verts[a], verts[bb], verts[c], verts[d]],
                [shaded[a], shaded[bb], shaded[c], shaded[d]],
            );
        }
    }
}

/// A flat dash centred exactly on the row line; it widens with distance (to ~1 mrad) so that far
/// dashes still cover a pixel, staying symmetric about the line.
fn marker(b: &mut Builder, m: &MarkerPlant, x: f32, y: f32) {
    let hw = 0.5 * (m.width_m as f32).max(0.012 * y.abs());
    let len = m.length_m as f32;
    let col = b.look.shade_ground(lin(m.color), 1.0);
    b.quad(
        [
            [x - hw, y, 0.0],
            [x + hw, y, 0.0],
            [x + hw, y + len, 0.0],
            [x - hw, y + len, 0.0],
        ],
        [col; 4],
    );
}

/// Build the scene of one frame. `rng` drives every random choice, so a frame is reproducible.
pub(crate) fn build(domain: &Domain, row_spacing: f64, look: &Look, rng: &mut ChaCha8Rng) -> Scene {
    let s = row_spacing as f32;
    let lay = &domain.layout;
    let rows = lay.rows_per_side as i32;
    let view = lay.view_distance_m as f32;
    let mut b = Builder {
        tris: Vec::with_capacity(1 << 16),
        groups: Vec::new(),
        open: 0,
        look,
    };
    let lateral = Normal::new(0.0, lay.row_jitter_m.max(0.0)).ok();
    let y_start = -1.5_f32;
    let spacing = lay.plant_spacing_m as f32;
    for i in -rows..rows {
        let row_x = (i as f32 + 0.5) * s;
        let mut y = y_start + rng.random_range(0.0..spacing);
        let mut gap_left = 0u32;
        while y < view {
            let dy = spacing * (1.0 + lay.spacing_jitter as f32 * rng.random_range(-1.0..=1.0_f32));
            let here = y;
            y += dy.max(0.01);
            if gap_left > 0 {
                gap_left -= 1;
                continue;
            }
            if rng.random_bool(lay.gap_probability.clamp(0.0, 1.0)) {
                gap_left = rng.random_range(1..=lay.gap_max_plants.max(1)) - 1;
                continue;
            }
            let dx = match (&domain.plant, lateral) {
                (Plant::Marker(_), _) | (_, None) => 0.0,
                (_, Some(n)) => n.sample(rng) as f32,
            };
            let x = row_x + dx;
            // Rows beyond the corridor's neighbours are mostly occluded: coarser detail.
            let outer = if (-2..=1).contains(&i) { 1.0 } else { 2.0 };
            let dist = outer * (here * here + x * x).sqrt();
            b.begin();
            match &domain.plant {
                Plant::Corn(c) => corn(&mut b, rng, c, [x, here, 0.0], dist),
                Plant::Tree(t) => tree(&mut b, rng, t, [x, here, 0.0], dist),
                Plant::Marker(m) => marker(&mut b, m, x, here),
            }
            b.end();
        }
    }
    // Canopy leaves reaching across the corridors.
    let k = &domain.canopy;
    if k.leaves_per_m > 0.0 {
        let kcol = lin(k.color);
        for i in -rows..rows {
            let row_x = (i as f32 + 0.5) * s;
            let count = (k.leaves_per_m * f64::from(view - y_start)) as usize;
            for _ in 0..count {
                let y = rng.random_range(y_start..view);
                let z = drawf(rng, k.height_m);
                let toward = if rng.random_bool(0.5) {
                    0.0
                } else {
                    std::f32::consts::PI
                };
                let psi = toward + rng.random_range(-0.6..=0.6_f32);
                let rise = rng.random_range(0.1..=0.6_f32);
                let droop = rng.random_range(0.9..=2.0_f32);
                let len = drawf(rng, k.leaf_length_m);
                let w = drawf(rng, k.leaf_width_m);
                let cb = jitter_color(kcol, rng, 0.15);
                let dist = (y * y + row_x * row_x).sqrt();
                b.begin();
                b.leaf(
                    [row_x, y, z],
                    psi,
                    rise,
                    droop,
                    len,
                    w,
                    cb,
                    scale3(cb, 0.9),
                    leaf_segments(dist),
                    0.004,
                );
                b.end();
            }
        }
    }
    // Clutter on the corridor floors (near range only: far clutter is sub-pixel).
    let c = &domain.clutter;
    let clutter_far = view.min(25.0);
    let area = 2.0 * rows as f32 * s * (clutter_far - y_start);
    let x_lo = -(rows as f32) * s;
    if c.weeds_per_m2 > 0.0 {
        let n = (c.weeds_per_m2 as f32 * area) as usize;
        let wcol = lin(c.weed_color);
        for _ in 0..n {
            let x = rng.random_range(x_lo..-x_lo);
            let y = rng.random_range(y_start..clutter_far);
            let hgt = drawf(rng, c.weed_height_m);
            let col = jitter_color(wcol, rng, 0.2);
            let leaves = rng.random_range(3..=6);
            let psi0 = rng.random_range(0.0..std::f32::consts::TAU);
            let dist = (x * x + y * y).sqrt();
            b.begin();
            for j in 0..leaves {
                let psi = psi0 + j as f32 * std::f32::consts::TAU / leaves as f32;
                let rise = rng.random_range(0.5..=1.2_f32);
                b.leaf(
                    [x, y, 0.0],
                    psi,
                    rise,
                    rng.random_range(0.8..=1.6_f32),
                    1.6 * hgt,
                    0.35 * hgt,
                    scale3(col, 0.8),
                    col,
                    leaf_segments(dist).min(3),
                    0.003,
                );
            }
            b.end();
        }
    }
    if c.fallen_leaves_per_m2 > 0.0 {
        let n = (c.fallen_leaves_per_m2 as f32 * area) as usize;
        let fcol = lin(c.fallen_leaf_color);
        for _ in 0..n {
            let x = rng.random_range(x_lo..-x_lo);
            let y = rng.random_range(y_start..clutter_far);
            let len = drawf(rng, c.fallen_leaf_length_m);
            let col = jitter_color(fcol, rng, 0.25);
            let dist = (x * x + y * y).sqrt();
            b.begin();
            b.leaf(
                [x, y, 0.006],
                rng.random_range(0.0..std::f32::consts::TAU),
                rng.random_range(0.05..=0.35_f32),
                rng.random_range(0.1..=0.6_f32),
                len,
                0.09 * len.max(0.1),
                col,
                scale3(col, 0.85),
                leaf_segments(dist).min(3),
                0.004,
            );
            b.end();
        }
    }
    // Far-field strips continuing the rows towards the horizon.
    if lay.far_rows {
        let (z_lo, z_hi, col) = match &domain.plant {
            Plant::Corn(cp) => {
                let hm = 0.5 * (cp.height_m[0] + cp.height_m[1]) as f32;
                let lc = mix3(
                    lin(cp.leaf_color),
                    lin(cp.dead_leaf_color),
                    cp.dead_leaf_fraction as f32,
                );
                (0.0, hm * 0.95 + 0.15 * cp.leaf_length_m[1] as f32, lc)
            }
            Plant::Tree(t) => {
                let tb = 0.5 * (t.trunk_height_m[0] + t.trunk_height_m[1]) as f32;
                let chm = 0.5 * (t.canopy_height_m[0] + t.canopy_height_m[1]) as f32;
                (tb * 0.9, tb + chm, lin(t.canopy_color))
            }
            Plant::Marker(m) => (0.0, 0.0, lin(m.color)),
        };
        if z_hi > z_lo {
            let far = (view * 10.0).min(600.0);
            for i in -rows..rows {
                let row_x = (i as f32 + 0.5) * s;
                let mut y = view - 0.5;
                while y < far {
                    let len = (0.08 * y).max(1.0) * rng.random_range(0.8..=1.2_f32);
                    let top = z_lo + (z_hi - z_lo) * rng.random_range(0.8..=1.1_f32);
                    let cl = jitter_color(col, rng, 0.1);
                    let lo_c = look.shade(
                        cl,
                        [-row_x.signum(), 0.0, 0.3],
                        z_lo + 0.2 * (top - z_lo),
                        true,
                    );
                    let hi_c = look.shade(cl, [-row_x.signum(), 0.0, 0.3], top, true);
                    b.begin();
                    b.quad(
                        [
                            [row_x, y, z_lo],
                            [row_x, y + len * 1.05, z_lo],
                            [row_x, y + len * 1.05, top],
                            [row_x, y, top],
                        ],
                        [lo_c, lo_c, hi_c, hi_c],
                    );
                    b.end();
                    y += len;
                }
            }
        }
    }
    // Sun shadows on the ground.
    let cell = (s / 16.0).clamp(0.03, 0.3);
    let shadow_far = view.min(30.0);
    let mut shadow = ShadowMap::new(
        -(rows as f32 + 1.0) * s,
        (rows as f32 + 1.0) * s,
        y_start - 2.0,
        shadow_far,
        cell,
    );
    if !matches!(domain.plant, Plant::Marker(_)) {
        for g in &b.groups {
            if g.centre[1] - g.radius > shadow_far + 5.0 {
                continue;
            }
            for t in &b.tris[g.start..g.end] {
                shadow.splat(t, look.sun);
            }
        }
        shadow.blur();
    }
    if std::env::var_os("SYNTH_DEBUG_COUNTS").is_some() {
        eprintln!(
            "scene: {} triangles in {} groups",
            b.tris.len(),
            b.groups.len()
        );
    }
    Scene {
        tris: b.tris,
        groups: b.groups,
        shadow,
        row_spacing: s,
        rows_per_side: lay.rows_per_side,
    }
}
