//! Counter-based randomness for the generator: every random value is a hash of *where* it is
//! used (seed, subject, camera, pixel, lattice cell, …), never the next draw of a shared stream,
//! so output cannot depend on how rayon splits the work.

use crate::rng::SplitMix64;

/// The SplitMix64 finaliser: a bijective 64-bit mixer with full avalanche.
#[inline]
pub(crate) fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of a sequence of words (order-sensitive; each word is mixed before it is absorbed so
/// that `(a, b)` and `(b, a)` or `(a + 1, b - 1)` do not collide systematically).
#[inline]
pub(crate) fn hash(words: &[u64]) -> u64 {
    let mut h = 0x243F_6A88_85A3_08D3u64;
    for &w in words {
        h = mix(h ^ mix(w.wrapping_add(0x9E37_79B9_7F4A_7C15)));
    }
    h
}

/// Lattice hash for noise: three signed cell coordinates under a seed.
#[inline]
fn hash3(seed: u64, x: i64, y: i64, z: i64) -> u64 {
    // One mixing round is plenty for lattice values and keeps noise cheap (it dominates the
    // cost of baking the skin).
    let k = (x as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7)
        ^ (y as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
        ^ (z as u64).wrapping_mul(0xA076_1D64_78BD_642F);
    mix(seed ^ k)
}

/// A uniform value in `[0, 1)` from 53 bits of `h`.
#[inline]
pub(crate) fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A gaussian-ish value of zero mean and unit variance from one hash: the Irwin–Hall sum of
/// four 16-bit uniforms (bounded at ±3.46σ, which is what sensor noise wants anyway, and far
/// cheaper than Box–Muller for millions of pixels).
#[inline]
pub(crate) fn normal(h: u64) -> f64 {
    let s = (h & 0xFFFF) + ((h >> 16) & 0xFFFF) + ((h >> 32) & 0xFFFF) + (h >> 48);
    (s as f64 / 65535.0 - 2.0) * 3.0f64.sqrt()
}

/// A uniform value in `[lo, hi)` from a sequential generator (per-subject parameters only,
/// drawn in a fixed order on one thread).
#[inline]
pub(crate) fn uniform(rng: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * unit(rng.next_u64())
}

#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// `⌊v⌋` as an integer without a libm call (baseline x86-64 has no rounding instruction, and
/// noise evaluation floors three times per call). Saturates for huge or NaN inputs.
#[inline]
pub(crate) fn floor_i(v: f64) -> i64 {
    let t = v as i64;
    if (t as f64) > v {
        t - 1
    } else {
        t
    }
}

/// Value noise in `[-1, 1]` on the unit lattice with quintic interpolation (C2, so the ridged
/// lines drawn from its zero set have no kinks at cell borders).
pub(crate) fn value3(seed: u64, p: [f64; 3]) -> f64 {
    let i = [floor_i(p[0]), floor_i(p[1]), floor_i(p[2])];
    let t = [
        fade(p[0] - i[0] as f64),
        fade(p[1] - i[1] as f64),
        fade(p[2] - i[2] as f64),
    ];
    let c = |dx: i64, dy: i64, dz: i64| {
        unit(hash3(
            seed,
            i[0].wrapping_add(dx),
            i[1].wrapping_add(dy),
            i[2].wrapping_add(dz),
        )) * 2.0
            - 1.0
    };
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x00 = lerp(c(0, 0, 0), c(1, 0, 0), t[0]);
    let x10 = lerp(c(0, 1, 0), c(1, 1, 0), t[0]);
    let x01 = lerp(c(0, 0, 1), c(1, 0, 1), t[0]);
    let x11 = lerp(c(0, 1, 1), c(1, 1, 1), t[0]);
    lerp(lerp(x00, x10, t[1]), lerp(x01, x11, t[1]), t[2])
}

/// Fractal sum of `octaves` value-noise octaves (lacunarity 2, gain 1/2), normalised to about
/// `[-1, 1]`.
pub(crate) fn fbm3(seed: u64, p: [f64; 3], octaves: u32) -> f64 {
    let (mut sum, mut norm, mut amp, mut freq) = (0.0, 0.0, 1.0, 1.0);
    for o in 0..octaves {
        let q = [p[0] * freq, p[1] * freq, p[2] * freq];
        sum += amp * value3(mix(seed ^ u64::from(o)), q);
        norm += amp;
        amp *= 0.5;
        freq *= 2.0;
    }
    sum / norm
}

/// A thin line along the zero set of a noise value: 1 on the zero set, falling to 0 where
/// `|n| >= width`.
#[inline]
pub(crate) fn ridge(n: f64, width: f64) -> f64 {
    let t = (1.0 - n.abs() / width).max(0.0);
    t * t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_continuous() {
        let mut prev = value3(7, [0.0, 0.3, 0.1]);
        for i in 1..2000 {
            let x = i as f64 * 0.001;
            let v = value3(7, [x, 0.3, 0.1]);
            assert!((-1.0..=1.0).contains(&v));
            assert!((v - prev).abs() < 0.01, "jump at {x}");
            prev = v;
        }
    }

    #[test]
    fn normal_has_unit_variance() {
        let n = 20000;
        let (mut s, mut s2) = (0.0, 0.0);
        for i in 0..n {
            let v = normal(hash(&[3, i]));
            s += v;
            s2 += v * v;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }
}
