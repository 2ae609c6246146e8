//! This machine's fp32 FMA peak, measured rather than assumed: every thread
//! runs a microkernel of independent fused multiply-adds (twelve vector
//! accumulators, more than the FMA latency times the FMA ports, so the
//! ports never wait), on the widest vectors the CPU has (AVX-512, AVX2, or
//! scalar), and the peak is their total FLOP over the slowest thread's
//! time in the fastest of 7 trials. Achieved GFLOP/s of the network and of
//! each convolution are reported as a fraction of it.

use std::time::Instant;

/// Timed trials; the fastest counts.
const TRIALS: usize = 7;

/// FLOP per microkernel iteration per lane: 12 accumulators x 2 (mul + add).
const FLOP_PER_LANE: f64 = 24.0;

/// Iterations of the microkernel, and its vector width in lanes.
fn kernel(iterations: u64) -> (f32, usize) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (checked just above).
            return (unsafe { fma512(iterations) }, 16);
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA (checked just above).
            return (unsafe { fma256(iterations) }, 8);
        }
    }
    (fma_scalar(iterations), 1)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma256(iterations: u64) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm256_set1_ps(0.999_99), _mm256_set1_ps(1e-6));
    let mut acc = [_mm256_set1_ps(1.0); 12];
    for _ in 0..iterations {
        for v in &mut acc {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let mut sum = _mm256_setzero_ps();
    for v in acc {
        sum = _mm256_add_ps(sum, v);
    }
    let mut out = [0f32; 8];
    // SAFETY: `out` holds the 8 floats the store writes.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), sum) };
    out.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma512(iterations: u64) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm512_set1_ps(0.999_99), _mm512_set1_ps(1e-6));
    let mut acc = [_mm512_set1_ps(1.0); 12];
    for _ in 0..iterations {
        for v in &mut acc {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    let mut sum = _mm512_setzero_ps();
    for v in acc {
        sum = _mm512_add_ps(sum, v);
    }
    _mm512_reduce_add_ps(sum)
}

fn fma_scalar(iterations: u64) -> f32 {
    let mut acc = [1.0f32; 12];
    for _ in 0..iterations {
        for v in &mut acc {
            *v = v.mul_add(0.999_99, 1e-6);
        }
    }
    std::hint::black_box(acc).iter().sum()
}

/// The measured peak in GFLOP/s with `threads` threads, and the vector
/// width it ran at (`avx512f`, `avx2+fma`, `scalar`).
pub fn fma_peak_gflops(threads: usize) -> (f64, &'static str) {
    let threads = threads.max(1);
    // Calibrate: iterations for about 0.1 s on one thread.
    let t = Instant::now();
    let (_, lanes) = kernel(std::hint::black_box(1 << 16));
    let per_iteration = t.elapsed().as_secs_f64() / (1 << 16) as f64;
    let iterations = ((0.1 / per_iteration.max(1e-12)) as u64).max(1 << 16);
    // The best of several short trials: on a shared machine (a VM whose
    // cores other tenants use, a clock that steps) one trial can land in a
    // slow spell, and a peak measured low makes every fraction look better
    // than it is.
    let slowest = (0..TRIALS)
        .map(|_| {
            std::thread::scope(|s| {
                let handles: Vec<_> = (0..threads)
                    .map(|_| {
                        s.spawn(move || {
                            let t = Instant::now();
                            std::hint::black_box(kernel(std::hint::black_box(iterations)));
                            t.elapsed().as_secs_f64()
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or(f64::INFINITY))
                    .fold(0.0, f64::max)
            })
        })
        .fold(f64::INFINITY, f64::min);
    let flop = iterations as f64 * FLOP_PER_LANE * lanes as f64 * threads as f64;
    let width = match lanes {
        16 => "avx512f",
        8 => "avx2+fma",
        _ => "scalar",
    };
    (flop / slowest / 1e9, width)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_peak_is_positive_and_the_kernel_computes() {
        let (gflops, width) = super::fma_peak_gflops(1);
        assert!(gflops > 0.1 && gflops.is_finite(), "{gflops} {width}");
        // 1 * 0.99999 + 1e-6, twelve accumulators, summed over the lanes.
        let (v, lanes) = super::kernel(1);
        assert!((v - 12.0 * lanes as f32 * 0.999_991).abs() < 1e-3, "{v}");
    }
}
