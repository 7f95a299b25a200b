//! Rendering one camera view of a scene: analytic sky and textured ground per sample, z-buffered
//! rasterisation of the scene's triangles (clipped against the near plane) with supersampling,
//! distance haze, then exposure, white balance, vignetting, tone curve and sensor noise.
//!
//! Pixel convention: pixel centres at integer coordinates; with supersampling factor `k` the
//! sample `(i, j)` sits at image position `((i + 0.5) / k - 0.5, (j + 0.5) / k - 0.5)`, so the
//! `k x k` box average of a pixel's samples is centred on the pixel centre.

use adacrop_geometry::CameraView;
use image::RgbImage;
use rand::RngCore;
use rand_chacha::ChaCha8Rng;

use crate::color::{Lin, SrgbLut, mix3};
use crate::math::{V3, dot, fast_ceil, ifloor};
use crate::scene::{Look, Scene, Tri};
use crate::texture::{GroundTexture, fbm};

/// Near clipping plane, metres in front of the camera.
const NEAR: f32 = 0.03;

/// Relative depth tolerance: a triangle within this fraction of the stored depth still wins
/// (ground decals such as the debug markers and fallen leaves lie on the ground plane).
const DEPTH_EPS: f32 = 1e-3;

struct Target {
    w: usize,
    h: usize,
    color: Vec<Lin>,
    /// Inverse camera depth `1/z` of each sample (0 = sky, at infinity).
    inv_depth: Vec<f32>,
}

/// A camera view prepared for rendering, in f32.
struct ViewF {
    /// camera_from_world rotation, row-major.
    rt: [[f32; 3]; 3],
    centre: V3,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    k: f32,
}

impl ViewF {
    fn new(view: &CameraView, k: usize) -> Self {
        let r = view.world_from_camera;
        let mut rt = [[0.0; 3]; 3];
        for (i, row) in rt.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = r[(j, i)] as f32;
            }
        }
        let c = view.centre_world;
        let i = view.intrinsics;
        Self {
            rt,
            centre: [c.x as f32, c.y as f32, c.z as f32],
            fx: i.fx as f32,
            fy: i.fy as f32,
            cx: i.cx as f32,
            cy: i.cy as f32,
            k: k as f32,
        }
    }

    #[inline]
    fn to_camera(&self, p: V3) -> V3 {
        let d = [
            p[0] - self.centre[0],
            p[1] - self.centre[1],
            p[2] - self.centre[2],
        ];
        [dot(self.rt[0], d), dot(self.rt[1], d), dot(self.rt[2], d)]
    }

    /// World direction of the camera ray `(x, y, 1)`.
    #[inline]
    fn world_dir(&self, x: f32, y: f32) -> V3 {
        // world_from_camera = rt^T.
        [
            self.rt[0][0] * x + self.rt[1][0] * y + self.rt[2][0],
            self.rt[0][1] * x + self.rt[1][1] * y + self.rt[2][1],
            self.rt[0][2] * x + self.rt[1][2] * y + self.rt[2][2],
        ]
    }
}

/// Render the linear radiance of one view at `k x k` supersampling and box-filter it down to
/// the image size. Returns `width * height` linear RGB values (before exposure and noise).
pub(crate) fn render_view(
    scene: &Scene,
    look: &Look,
    tex: &GroundTexture,
    view: &CameraView,
    k: usize,
) -> (usize, usize, Vec<Lin>) {
    let iw = view.intrinsics.width as usize;
    let ih = view.intrinsics.height as usize;
    let (w, h) = (iw * k, ih * k);
    let vf = ViewF::new(view, k);
    let mut t = Target {
        w,
        h,
        color: vec![[0.0; 3]; w * h],
        inv_depth: vec![0.0; w * h],
    };
    background(&mut t, scene, look, tex, &vf);
    triangles(&mut t, scene, &vf);
    // Haze per sample (sky samples keep their colour), then the box filter.
    let inv_haze = 1.0 / look.haze_distance.max(1e-3);
    let ray_len2_x: Vec<f32> = (0..w)
        .map(|i| {
            let xc = ((i as f32 + 0.5) / vf.k - 0.5 - vf.cx) / vf.fx;
            xc * xc
        })
        .collect();
    let mut out = vec![[0.0_f32; 3]; iw * ih];
    let norm = 1.0 / (k * k) as f32;
    let hz = look.haze;
    for y in 0..ih {
        for dy in 0..k {
            let j = y * k + dy;
            let yc = ((j as f32 + 0.5) / vf.k - 0.5 - vf.cy) / vf.fy;
            let base = 1.0 + yc * yc;
            let row = j * w;
            for x in 0..iw {
                let mut s = [0.0; 3];
                for dx in 0..k {
                    let i = x * k + dx;
                    let mut c = t.color[row + i];
                    let iz = t.inv_depth[row + i];
                    if iz > 0.0 {
                        let dist = (base + ray_len2_x[i]).sqrt() / iz;
                        let f = 1.0 - fast_exp_neg(-dist * inv_haze);
                        c = mix3(c, hz, f);
                    }
                    s[0] += c[0];
                    s[1] += c[1];
                    s[2] += c[2];
                }
                let o = &mut out[y * iw + x];
                o[0] += s[0] * norm;
                o[1] += s[1] * norm;
                o[2] += s[2] * norm;
            }
        }
    }
    (iw, ih, out)
}

/// `exp(x)` for `x <= 0`, to ~1e-4 relative (haze and occlusion falloffs only).
#[inline]
fn fast_exp_neg(x: f32) -> f32 {
    if x < -80.0 {
        return 0.0;
    }
    let t = x * std::f32::consts::LOG2_E;
    let i = ifloor(t);
    let f = t - i as f32;
    // 2^f on [0, 1): cubic fit.
    let p = 1.0 + f * (0.695_556_9 + f * (0.226_173_6 + f * 0.078_024_5));
    f32::from_bits(((i + 127).max(0) as u32) << 23) * p
}

/// Sky radiance in (unnormalised) world direction `d`.
fn sky(look: &Look, d: V3) -> Lin {
    let len = dot(d, d).sqrt();
    let dn = [d[0] / len, d[1] / len, d[2] / len];
    let e = dn[2].max(0.0);
    let mut c = mix3(look.sky_horizon, look.sky_zenith, e.sqrt());
    let cover = look.cloud_cover;
    if cover > 0.0 && dn[2] > 0.02 {
        let u = dn[0] / dn[2] * 1.5 + look.cloud_offset[0];
        let w = dn[1] / dn[2] * 1.5 + look.cloud_offset[1];
        let n = fbm(u, w, 3, 0, 77);
        let m = ((n - (1.0 - cover)) / 0.25).clamp(0.0, 1.0);
        let cloud = [
            look.sky_horizon[0] * 1.2,
            look.sky_horizon[1] * 1.2,
            look.sky_horizon[2] * 1.2,
        ];
        c = mix3(c, cloud, m * (1.0 - fast_exp_neg(-dn[2] * 8.0)));
    }
    let cs = dot(dn, look.sun).max(0.0);
    let glow = 0.15 * cs.powi(8) + 3.0 * cs.powi(512);
    for (channel, sun) in c.iter_mut().zip(look.sun_rad) {
        *channel += sun * glow;
    }
    c
}

/// Sky and ground: depth analytically per sample (so ground decals and plant bases meet the
/// ground exactly), shading once per pixel and shared by its ground samples (like MSAA), the
/// smooth sky once per pixel too.
fn background(t: &mut Target, scene: &Scene, look: &Look, tex: &GroundTexture, v: &ViewF) {
    let s = scene.row_spacing;
    let rows_extent = scene.rows_per_side as f32 * s;
    let sun_z = look.sun[2].max(0.0);
    let k = v.k as usize;
    let ao_w = 0.2 * s.min(1.5);
    let iw = t.w / k;
    let ih = t.h / k;
    let max_dist = 10.0 * look.haze_distance;
    let ground_at = |d: V3, len: f32| -> (f32, Lin) {
        let tt = -v.centre[2] / d[2];
        let dist = tt * len;
        if dist > max_dist {
            return (tt, look.haze);
        }
        let px = v.centre[0] + tt * d[0];
        let py = v.centre[1] + tt * d[1];
        let grazing = (-d[2] / len).max(0.02);
        let footprint = dist / v.fx / grazing.sqrt();
        let albedo = tex.sample(
            px + look.tex_offset[0],
            py + look.tex_offset[1],
            footprint,
            0.5,
        );
        let mut ao = 1.0;
        if look.row_occlusion > 0.0 && px.abs() < rows_extent + 0.5 * s {
            let r = px / s - 0.5;
            let dr = (r - r.round()).abs() * s / (2.0 * ao_w);
            if dr < 1.0 {
                let q = 1.0 - dr * dr;
                ao = 1.0 - look.row_occlusion * q * q;
            }
        }
        let lit = 1.0 - scene.shadow.at(px, py);
        let mut c = [0.0; 3];
        for ch in 0..3 {
            c[ch] = albedo[ch] * ao * (look.ambient[ch] + look.sun_rad[ch] * sun_z * lit);
        }
        (tt, c)
    };
    for pj in 0..ih {
        let vc = (pj as f32 - v.cy) / v.fy;
        for pi in 0..iw {
            let uc = (pi as f32 - v.cx) / v.fx;
            let dc = v.world_dir(uc, vc);
            let mut ground: Option<Lin> = None;
            let mut sky_c: Option<Lin> = None;
            for sj in 0..k {
                let j = pj * k + sj;
                let yc = ((j as f32 + 0.5) / v.k - 0.5 - v.cy) / v.fy;
                for si in 0..k {
                    let i = pi * k + si;
                    let xc = ((i as f32 + 0.5) / v.k - 0.5 - v.cx) / v.fx;
                    let d = v.world_dir(xc, yc);
                    let idx = j * t.w + i;
                    if d[2] < -1e-6 {
                        t.inv_depth[idx] = -d[2] / v.centre[2];
                        let c = match ground {
                            Some(c) => c,
                            None => {
                                // Shade at the pixel centre when it sees the ground, else here.
                                let dd = if dc[2] < -1e-6 { dc } else { d };
                                let c = ground_at(dd, dot(dd, dd).sqrt()).1;
                                ground = Some(c);
                                c
                            }
                        };
                        t.color[idx] = c;
                    } else {
                        let c = match sky_c {
                            Some(c) => c,
                            None => {
                                let c = sky(look, if dc[2] >= -1e-6 { dc } else { d });
                                sky_c = Some(c);
                                c
                            }
                        };
                        t.color[idx] = c;
                    }
                }
            }
        }
    }
}

/// Visibility of a bounding sphere (camera coordinates) against the view frustum.
fn sphere_visible(c: V3, r: f32, planes: &[V3; 4]) -> bool {
    if c[2] + r < NEAR {
        return false;
    }
    planes.iter().all(|n| dot(*n, c) >= -r)
}

fn triangles(t: &mut Target, scene: &Scene, v: &ViewF) {
    let iw = t.w as f32 / v.k;
    let ih = t.h as f32 / v.k;
    // Inward plane normals through the optical centre, for the image borders (with a margin).
    let ul = (-1.0 - v.cx) / v.fx;
    let ur = (iw - v.cx) / v.fx;
    let vt = (-1.0 - v.cy) / v.fy;
    let vb = (ih - v.cy) / v.fy;
    let nrm = |a: V3| {
        let l = dot(a, a).sqrt();
        [a[0] / l, a[1] / l, a[2] / l]
    };
    let planes = [
        nrm([1.0, 0.0, -ul]),
        nrm([-1.0, 0.0, ur]),
        nrm([0.0, 1.0, -vt]),
        nrm([0.0, -1.0, vb]),
    ];
    for g in &scene.groups {
        let c = v.to_camera(g.centre);
        if !sphere_visible(c, g.radius, &planes) {
            continue;
        }
        let fully_in_front = c[2] - g.radius > NEAR;
        for tri in &scene.tris[g.start..g.end] {
            draw_tri(t, tri, v, fully_in_front);
        }
    }
}

/// A vertex in camera space with its colour.
#[derive(Clone, Copy)]
struct CVert {
    p: V3,
    c: Lin,
}

fn draw_tri(t: &mut Target, tri: &Tri, v: &ViewF, fully_in_front: bool) {
    let a = CVert {
        p: v.to_camera(tri.p[0]),
        c: tri.c[0],
    };
    let b = CVert {
        p: v.to_camera(tri.p[1]),
        c: tri.c[1],
    };
    let c = CVert {
        p: v.to_camera(tri.p[2]),
        c: tri.c[2],
    };
    if fully_in_front || (a.p[2] >= NEAR && b.p[2] >= NEAR && c.p[2] >= NEAR) {
        raster(t, v, [a, b, c]);
        return;
    }
    // Clip the polygon against z = NEAR (Sutherland-Hodgman, one plane).
    let poly = [a, b, c];
    let mut out: [CVert; 4] = [a; 4];
    let mut n = 0;
    for i in 0..3 {
        let p = poly[i];
        let q = poly[(i + 1) % 3];
        let pin = p.p[2] >= NEAR;
        let qin = q.p[2] >= NEAR;
        if pin {
            out[n] = p;
            n += 1;
        }
        if pin != qin {
            let s = (NEAR - p.p[2]) / (q.p[2] - p.p[2]);
            let lerp = |x: V3, y: V3| {
                [
                    x[0] + (y[0] - x[0]) * s,
                    x[1] + (y[1] - x[1]) * s,
                    x[2] + (y[2] - x[2]) * s,
                ]
            };
            out[n] = CVert {
                p: lerp(p.p, q.p),
                c: lerp(p.c, q.c),
            };
            out[n].p[2] = NEAR;
            n += 1;
        }
    }
    if n >= 3 {
        raster(t, v, [out[0], out[1], out[2]]);
    }
    if n == 4 {
        raster(t, v, [out[0], out[2], out[3]]);
    }
}

/// The sample columns `[lo, hi]` (inclusive, clamped to `0..w`) where the three edge functions
/// `a x + b` (with `b` already including the row term) are all non-negative.
#[inline]
fn span(edges: &[(f32, f32); 3], w: usize) -> Option<(usize, usize)> {
    let mut lo = 0.0_f32;
    let mut hi = w as f32 - 1.0;
    for &(a, b) in edges {
        if a > 0.0 {
            lo = lo.max(-b / a);
        } else if a < 0.0 {
            hi = hi.min(-b / a);
        } else if b < 0.0 {
            return None;
        }
    }
    if lo > hi {
        return None;
    }
    // lo >= 0 and hi >= lo here, so truncation is floor.
    let lo = fast_ceil(lo);
    (lo <= hi).then_some((lo as usize, hi as usize))
}

/// Rasterise a triangle whose vertices are all in front of the near plane: per sample row, the
/// covered span is computed from the edge functions, then 1/z and colour/z are stepped linearly
/// (perspective-correct) and depth-tested against the inverse-depth buffer.
fn raster(t: &mut Target, v: &ViewF, verts: [CVert; 3]) {
    let fxs = v.fx * v.k;
    let fys = v.fy * v.k;
    let cxs = (v.cx + 0.5) * v.k - 0.5;
    let cys = (v.cy + 0.5) * v.k - 0.5;
    let mut sx = [0.0_f32; 3];
    let mut sy = [0.0_f32; 3];
    let mut iz = [0.0_f32; 3];
    for k in 0..3 {
        let p = verts[k].p;
        iz[k] = 1.0 / p[2];
        sx[k] = fxs * p[0] * iz[k] + cxs;
        sy[k] = fys * p[1] * iz[k] + cys;
    }
    let area = (sx[1] - sx[0]) * (sy[2] - sy[0]) - (sx[2] - sx[0]) * (sy[1] - sy[0]);
    if !(area.abs() > 1e-9) {
        return;
    }
    let miny = sy[0].min(sy[1]).min(sy[2]).ceil().max(0.0);
    let maxy = sy[0].max(sy[1]).max(sy[2]).floor().min(t.h as f32 - 1.0);
    let minx = sx[0].min(sx[1]).min(sx[2]).ceil().max(0.0);
    let maxx = sx[0].max(sx[1]).max(sx[2]).floor().min(t.w as f32 - 1.0);
    if miny > maxy || minx > maxx {
        return;
    }
    let inv = 1.0 / area;
    // Barycentric weight of vertex k: e_k(x, y) = A_k x + B_k y + C_k.
    let edge = |i: usize, j: usize| {
        let a = (sy[i] - sy[j]) * inv;
        let b = (sx[j] - sx[i]) * inv;
        let c = (sx[i] * sy[j] - sx[j] * sy[i]) * inv;
        (a, b, c)
    };
    let e = [edge(1, 2), edge(2, 0), edge(0, 1)];
    // Attributes as planes in screen space: q(x, y) = qa x + qb y + qc.
    let plane = |q: [f32; 3]| {
        (
            e[0].0 * q[0] + e[1].0 * q[1] + e[2].0 * q[2],
            e[0].1 * q[0] + e[1].1 * q[1] + e[2].1 * q[2],
            e[0].2 * q[0] + e[1].2 * q[1] + e[2].2 * q[2],
        )
    };
    let pz = plane(iz);
    let pc = [
        plane([
            verts[0].c[0] * iz[0],
            verts[1].c[0] * iz[1],
            verts[2].c[0] * iz[2],
        ]),
        plane([
            verts[0].c[1] * iz[0],
            verts[1].c[1] * iz[1],
            verts[2].c[1] * iz[2],
        ]),
        plane([
            verts[0].c[2] * iz[0],
            verts[1].c[2] * iz[1],
            verts[2].c[2] * iz[2],
        ]),
    ];
    let tol = 1.0 / (1.0 + DEPTH_EPS);
    for y in miny as usize..=maxy as usize {
        let fy = y as f32;
        let edges = [
            (e[0].0, e[0].1 * fy + e[0].2),
            (e[1].0, e[1].1 * fy + e[1].2),
            (e[2].0, e[2].1 * fy + e[2].2),
        ];
        let Some((x0, x1)) = span(&edges, t.w) else {
            continue;
        };
        let (x0, x1) = (x0.max(minx as usize), x1.min(maxx as usize));
        if x0 > x1 {
            continue;
        }
        let row = y * t.w;
        let fx0 = x0 as f32;
        let mut izp = pz.0 * fx0 + pz.1 * fy + pz.2;
        let mut cr = pc[0].0 * fx0 + pc[0].1 * fy + pc[0].2;
        let mut cg = pc[1].0 * fx0 + pc[1].1 * fy + pc[1].2;
        let mut cb = pc[2].0 * fx0 + pc[2].1 * fy + pc[2].2;
        let depth = &mut t.inv_depth[row + x0..=row + x1];
        let color = &mut t.color[row + x0..=row + x1];
        for (d, c) in depth.iter_mut().zip(color.iter_mut()) {
            if izp > *d * tol && izp > 0.0 {
                *d = izp;
                let z = 1.0 / izp;
                *c = [cr * z, cg * z, cb * z];
            }
            izp += pz.0;
            cr += pc[0].0;
            cg += pc[1].0;
            cb += pc[2].0;
        }
    }
}

/// A fast approximately Gaussian number (Irwin-Hall sum of four uniforms), unit variance.
#[inline]
fn gauss(bits: u64) -> f32 {
    let mut s = 0.0;
    for k in 0..4 {
        s += ((bits >> (16 * k)) & 0xffff) as f32 / 65535.0;
    }
    (s - 2.0) * 1.732_050_8
}

/// Exposure, white balance, vignetting, tone curve, sRGB encoding and sensor noise.
pub(crate) fn finish(
    w: usize,
    h: usize,
    radiance: &[Lin],
    look: &Look,
    rng: &mut ChaCha8Rng,
) -> RgbImage {
    static LUT: std::sync::OnceLock<SrgbLut> = std::sync::OnceLock::new();
    let lut = LUT.get_or_init(SrgbLut::new);
    let mut img = RgbImage::new(w as u32, h as u32);
    let cxn = 0.5 * (w as f32 - 1.0);
    let cyn = 0.5 * (h as f32 - 1.0);
    let rmax2 = cxn * cxn + cyn * cyn;
    let sigma = look.noise_sigma;
    let buf: &mut [u8] = &mut img;
    for y in 0..h {
        for x in 0..w {
            let dx = x as f32 - cxn;
            let dy = y as f32 - cyn;
            let vig = 1.0 - look.vignetting * (dx * dx + dy * dy) / rmax2;
            let c = radiance[y * w + x];
            let bits = if sigma > 0.0 { rng.next_u64() } else { 0 };
            let mut enc = [0.0_f32; 3];
            for ch in 0..3 {
                let mut e = c[ch] * look.exposure * look.white_balance[ch] * vig;
                // Soft shoulder instead of hard clipping.
                if e > 0.8 {
                    e = 0.8 + 0.2 * (1.0 - fast_exp_neg(-(e - 0.8) / 0.2));
                }
                enc[ch] = lut.encode(e);
            }
            if sigma > 0.0 {
                // Luma-correlated plus per-channel noise, larger in brighter pixels (shot noise).
                let luma = (0.3 * enc[0] + 0.59 * enc[1] + 0.11 * enc[2]) / 255.0;
                let amp = sigma * (0.6 + 0.8 * luma.max(0.0).sqrt());
                let shared = gauss(bits);
                for e in enc.iter_mut() {
                    let g = gauss(rng.next_u64());
                    *e += amp * (0.75 * g + 0.45 * shared);
                }
            }
            let o = (y * w + x) * 3;
            for ch in 0..3 {
                buf[o + ch] = (enc[ch] + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    }
    img
}
