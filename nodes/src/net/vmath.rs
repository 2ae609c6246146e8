//! `exp`, the logistic function and `tanh` for the fused GRU ops, written
//! without branches or library calls so their loops vectorize (libm's
//! scalar `tanhf`/`expf` were 5-6 % of a scene's CPU time), and
//! [`vectorized_fn`], which compiles such a loop for AVX2 as well and
//! calls that build when the CPU has it.
//!
//! The polynomials are Cephes' single-precision ones; against `f32::exp`
//! and `f32::tanh` they are within a few ulp (the tests). Only plain
//! multiplies and adds are used (no fused multiply-add), so both builds
//! of a loop give the same values.

/// 1.5 · 2^23: adding it to |v| < 2^22 rounds v to an integer (the sum's
/// low mantissa bits hold it).
const ROUND: f32 = 12_582_912.0;
const LOG2E: f32 = std::f32::consts::LOG2_E;
/// ln 2 in two parts, the first exact in a few bits (Cody–Waite).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// e^x: x = n·ln 2 + r with |r| ≤ ln 2 / 2, e^r by a degree-6 polynomial,
/// 2^n by the exponent bits. x is clamped to [-87.3, 88.3] (2^n stays a
/// normal number), so the result saturates near 1.2e-38 and 2.2e38
/// instead of reaching 0 and infinity.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.max(-87.3).min(88.3);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let ni = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = (((((1.987_569_1e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 5.000_000_1e-1)
        * (r * r)
        + r
        + 1.0;
    p * f32::from_bits(((ni + 127) as u32) << 23)
}

/// The logistic function 1 / (1 + e^-x).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh: an odd polynomial for |x| < 0.625 (where 1 - 2 / (e^2x + 1)
/// would cancel), that form with the sign restored above.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let z = x * x;
    let small =
        ((((-5.704_988_7e-3 * z + 2.063_908_9e-2) * z - 5.373_971_6e-2) * z + 1.333_144_2e-1) * z
            - 3.333_328_2e-1)
            * z
            * x
            + x;
    let large = (1.0 - 2.0 / (exp(2.0 * a) + 1.0)).copysign(x);
    if a < 0.625 { small } else { large }
}

/// Whether the CPU has AVX2 (checked once).
pub fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *AVX2.get_or_init(|| std::arch::is_x86_feature_detected!("avx2"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// A function whose body (a loop of the functions above over slices) is
/// compiled twice, for AVX2 (8 lanes) and for the baseline (SSE2, 4
/// lanes), the first called when the CPU has AVX2. Both give the same
/// values (the same operations, no fused multiply-add).
macro_rules! vectorized_fn {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) {
                    body($($arg),*)
                }
                if $crate::net::vmath::has_avx2() {
                    // SAFETY: the CPU has AVX2 (checked just now).
                    return unsafe { avx2($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use vectorized_fn;

#[cfg(test)]
mod tests {
    use super::*;

    /// Every 97th f32 bit pattern in [-lo, hi] (a few million values).
    fn sweep(lo: f32, hi: f32) -> impl Iterator<Item = f32> {
        let up = (0..hi.to_bits()).step_by(97).map(f32::from_bits);
        let down = (0..lo.to_bits()).step_by(97).map(|b| -f32::from_bits(b));
        up.chain(down)
    }

    #[test]
    fn exp_is_within_a_few_ulp() {
        let mut worst = 0f64;
        for x in sweep(87.0, 88.0) {
            let (ours, std) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max((ours - std).abs() / std);
        }
        assert!(worst < 3e-7, "worst relative error {worst:e}");
        // Saturates rather than overflowing or flushing to zero.
        assert!(exp(1000.0).is_finite() && exp(-1000.0) > 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn tanh_and_sigmoid_are_within_a_few_ulp() {
        let (mut tanh_worst, mut sigmoid_worst) = (0f64, 0f64);
        for x in sweep(30.0, 30.0) {
            let t = (x as f64).tanh();
            // Relative where the value is small, absolute near ±1.
            let err = (tanh(x) as f64 - t).abs() / t.abs().max(0.5);
            tanh_worst = tanh_worst.max(err);
            let s = 1.0 / (1.0 + (-x as f64).exp());
            sigmoid_worst = sigmoid_worst.max((sigmoid(x) as f64 - s).abs() / s.max(1e-30));
        }
        assert!(tanh_worst < 4e-7, "tanh: worst error {tanh_worst:e}");
        assert!(
            sigmoid_worst < 4e-7,
            "sigmoid: worst error {sigmoid_worst:e}"
        );
        assert_eq!(sigmoid(0.0), 0.5);
        assert_eq!((tanh(20.0), tanh(-20.0)), (1.0, -1.0));
        assert_eq!(tanh(0.0), 0.0);
    }

    vectorized_fn! {
        fn tanh_plus_sigmoid(out: &mut [f32], xs: &[f32]) {
            for (o, &x) in out.iter_mut().zip(xs) {
                *o = tanh(x) + sigmoid(x);
            }
        }
    }

    #[test]
    fn both_builds_give_the_same_values() {
        let xs: Vec<f32> = sweep(20.0, 20.0).step_by(13).collect();
        let mut out = vec![0.0; xs.len()];
        tanh_plus_sigmoid(&mut out, &xs);
        // One value at a time, not vectorized.
        let one = |x: f32| std::hint::black_box(tanh(x)) + std::hint::black_box(sigmoid(x));
        assert!(out.iter().zip(&xs).all(|(&o, &x)| o == one(x)));
    }
}
