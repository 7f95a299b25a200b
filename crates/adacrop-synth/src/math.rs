//! The small vector and rounding helpers the scene builder, the rasteriser and the ground
//! texture share: 3D vectors as `[f32; 3]` and fast `floor` / `ceil` for values well inside the
//! i32 range.

/// A 3D vector (f32).
pub(crate) type V3 = [f32; 3];

/// `a + b`.
#[inline]
pub(crate) fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a - b`.
#[inline]
pub(crate) fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `a * s`.
#[inline]
pub(crate) fn mulv(a: V3, s: f32) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// The dot product.
#[inline]
pub(crate) fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The cross product `a x b`.
#[inline]
pub(crate) fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `a` scaled to unit length (`+Z` for the zero vector).
#[inline]
pub(crate) fn normalize(a: V3) -> V3 {
    let n = dot(a, a).sqrt();
    if n > 0.0 {
        mulv(a, 1.0 / n)
    } else {
        [0.0, 0.0, 1.0]
    }
}

/// `ceil` for non-negative values well inside the i32 range.
#[inline]
pub(crate) fn fast_ceil(x: f32) -> f32 {
    let i = x as i32 as f32;
    if i < x { i + 1.0 } else { i }
}

/// `floor` for values well inside the i32 range, without the libm call.
#[inline]
pub(crate) fn ifloor(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x { i - 1 } else { i }
}
