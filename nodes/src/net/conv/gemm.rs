//! im2col + GEMM on host NCHW data (the `gemm` crate's microkernels), for
//! the forward where the direct kernel does not run and for the backward.

use rayon::prelude::*;

use super::Geometry;

/// Values of the largest im2col tile (16 MiB of f32).
const TILE_VALUES: usize = 1 << 22;

/// Row blocks `[r0, r1)` of `rows`, about two per thread.
fn row_blocks(rows: usize) -> Vec<(usize, usize)> {
    let threads = rayon::current_num_threads().max(1);
    let step = rows.div_ceil(2 * threads).max(1);
    (0..rows)
        .step_by(step)
        .map(|r| (r, (r + step).min(rows)))
        .collect()
}

/// The gradients of the convolution for output gradient `dy` (NCHW):
/// (dx if asked, dweight, dbias), per image of the batch: dW by the direct
/// kernel where the CPU has it (`direct_dw`; no im2col matrix) or
/// `dWᵀ += cols · dYᵀ` (the reference), and dx by the direct kernel
/// (stride 1) or `dcols = Wᵀ · dY`, `dx = col2im(dcols)`.
pub(super) fn conv2d_grads_host(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    g: &Geometry,
    need_x: bool,
    direct_dw: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let k = g.c_in * g.kh * g.kw;
    let pixels = g.out_h * g.out_w;
    let plane = g.height * g.width;
    let direct_dw = direct_dw
        .then(|| super::direct::weight_gradient(x, dy, g))
        .flatten();
    let gemm_dw = direct_dw.is_none();
    let mut dw = direct_dw.unwrap_or_else(|| vec![0.0f32; g.c_out * k]);
    let mut db = vec![0.0f32; g.c_out];
    // dX of a stride-1 convolution is itself a convolution (of dY with the
    // flipped, transposed weights): the direct kernel, no im2col matrices.
    let direct_dx = need_x
        .then(|| super::direct::input_gradient(w, dy, g))
        .flatten();
    let need_x = need_x && direct_dx.is_none();
    let mut dx = need_x.then(|| vec![0.0f32; g.batch * g.c_in * plane]);
    // Reused between calls: k x pixels is tens of MB for the GRU's convs.
    let mut cols = super::direct::take_buffer(if gemm_dw { k * pixels } else { 0 });
    let mut dcols = if need_x {
        vec![0.0f32; k * pixels]
    } else {
        vec![]
    };
    for b in 0..g.batch {
        let xb = &x[b * g.c_in * plane..][..g.c_in * plane];
        let dyb = &dy[b * g.c_out * pixels..][..g.c_out * pixels];
        for (c, d) in db.iter_mut().enumerate() {
            *d += dyb[c * pixels..][..pixels].iter().sum::<f32>();
        }
        let dw_addr = dw.as_mut_ptr() as usize;
        if gemm_dw {
            im2col_parallel(xb, g, &mut cols);
            // dWᵀ (k x c_out) += cols · dYᵀ, split over rows of cols: each
            // thread packs only its share of the large matrix (split over
            // c_out, every thread would pack all of cols).
            row_blocks(k).into_par_iter().for_each(|(r0, r1)| {
                // SAFETY: rows r0..r1 of dWᵀ are columns r0..r1 of dW (c_out x
                // k, row stride k), disjoint between blocks; cols rows r0..r1
                // (stride pixels) and dY (c_out x pixels) are read only.
                unsafe {
                    gemm::gemm(
                        r1 - r0,
                        g.c_out,
                        pixels,
                        (dw_addr as *mut f32).add(r0),
                        k as isize,
                        1,
                        true,
                        cols.as_ptr().add(r0 * pixels),
                        1,
                        pixels as isize,
                        dyb.as_ptr(),
                        pixels as isize,
                        1,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
            });
        }
        if let Some(dx) = dx.as_mut() {
            let dc_addr = dcols.as_mut_ptr() as usize;
            row_blocks(k).into_par_iter().for_each(|(r0, r1)| {
                // SAFETY: disjoint row blocks of dcols (k x pixels); Wᵀ rows
                // r0..r1 are columns of W (c_out x k, row stride k).
                unsafe {
                    gemm::gemm(
                        r1 - r0,
                        pixels,
                        g.c_out,
                        (dc_addr as *mut f32).add(r0 * pixels),
                        1,
                        pixels as isize,
                        false,
                        w.as_ptr().add(r0),
                        k as isize,
                        1,
                        dyb.as_ptr(),
                        1,
                        pixels as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
            });
            let dxb = &mut dx[b * g.c_in * plane..][..g.c_in * plane];
            let taps = g.kh * g.kw;
            dxb.par_chunks_mut(plane)
                .zip(dcols.par_chunks(taps * pixels))
                .for_each(|(dst, rows)| col2im_channel(rows, g, dst));
        }
    }
    (dx.or(direct_dx), dw, db)
}

/// im2col of a whole image (k x pixels), channels split over threads.
fn im2col_parallel(x: &[f32], g: &Geometry, cols: &mut [f32]) {
    let pixels = g.out_h * g.out_w;
    let plane = g.height * g.width;
    let taps = g.kh * g.kw;
    let one = Geometry { c_in: 1, ..*g };
    cols.par_chunks_mut(taps * pixels)
        .enumerate()
        .for_each(|(c, dst)| im2col(&x[c * plane..][..plane], &one, 0, pixels, dst));
}

/// Add the im2col rows of one input channel (taps x pixels) back into its plane.
fn col2im_channel(rows: &[f32], g: &Geometry, dst: &mut [f32]) {
    let pixels = g.out_h * g.out_w;
    for i in 0..g.kh {
        for j in 0..g.kw {
            let row = &rows[(i * g.kw + j) * pixels..][..pixels];
            let dy = (i * g.dilation[0]) as isize - g.pad[0] as isize;
            let dx = (j * g.dilation[1]) as isize - g.pad[1] as isize;
            for oy in 0..g.out_h {
                let y = (oy * g.stride[0]) as isize + dy;
                if y < 0 || y >= g.height as isize {
                    continue;
                }
                let drow = &mut dst[y as usize * g.width..][..g.width];
                let src = &row[oy * g.out_w..][..g.out_w];
                for (ox, v) in src.iter().enumerate() {
                    let xx = (ox * g.stride[1]) as isize + dx;
                    if xx >= 0 && xx < g.width as isize {
                        drow[xx as usize] += v;
                    }
                }
            }
        }
    }
}

/// The convolution on host NCHW data: column tiles of the output run in
/// parallel, each with its own im2col buffer and a single-threaded GEMM.
pub(super) fn conv2d_host(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    let k = g.c_in * g.kh * g.kw;
    let pixels = g.out_h * g.out_w;
    let mut out = vec![0.0f32; g.batch * g.c_out * pixels];
    if let Some(bias) = bias {
        for (row, o) in out.chunks_mut(pixels.max(1)).enumerate() {
            o.fill(bias[row % g.c_out]);
        }
    }
    let identity = g.kh == 1
        && g.kw == 1
        && g.stride == [1, 1]
        && g.pad == [0, 0]
        && (g.out_h, g.out_w) == (g.height, g.width);
    // At least two tiles per thread, at most TILE_VALUES of im2col each.
    let threads = rayon::current_num_threads().max(1);
    let tile = pixels
        .div_ceil(2 * threads)
        .clamp(1, (TILE_VALUES / k.max(1)).max(16));
    let tiles: Vec<(usize, usize)> = (0..g.batch)
        .flat_map(|b| (0..pixels).step_by(tile).map(move |p0| (b, p0)))
        .collect();
    let dst_addr = out.as_mut_ptr() as usize;
    tiles.par_iter().for_each(|&(b, p0)| {
        with_scratch(if identity { 0 } else { k * tile }, |col| {
            let n = tile.min(pixels - p0);
            let x = &input[b * g.c_in * g.height * g.width..][..g.c_in * g.height * g.width];
            let (rhs, rhs_rs): (&[f32], usize) = if identity {
                (&x[p0..], pixels)
            } else {
                im2col(x, g, p0, n, &mut col[..k * n]);
                (&col[..k * n], n)
            };
            let dst = dst_addr as *mut f32;
            // dst (c_out x n, row stride `pixels`) += W (c_out x k) * rhs (k x n).
            // SAFETY: tiles are disjoint column ranges of disjoint batch
            // planes of `out`, which outlives the parallel loop; every
            // pointer/stride pair addresses inside its slice: dst rows start
            // at p0 and span n <= pixels - p0 columns, W is c_out x k
            // row-major, rhs is k rows of stride rhs_rs >= n.
            unsafe {
                gemm::gemm(
                    g.c_out,
                    n,
                    k,
                    dst.add(b * g.c_out * pixels + p0),
                    1,
                    pixels as isize,
                    bias.is_some(),
                    weight.as_ptr(),
                    1,
                    k as isize,
                    rhs.as_ptr(),
                    1,
                    rhs_rs as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        })
    });
    out
}

thread_local! {
    /// Each worker's im2col buffer, kept between calls (a fresh one per
    /// tile costs page faults on every convolution).
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `f` on `len` values of this thread's scratch buffer (contents
/// unspecified: `f` writes before it reads).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        if s.len() < len {
            s.resize(len, 0.0);
        }
        f(&mut s[..len])
    })
}

/// Output pixels `p0..p0 + n` of one image as a (k x n) matrix, row
/// `(c * kh + i) * kw + j` = input channel c shifted by kernel tap (i, j).
fn im2col(x: &[f32], g: &Geometry, p0: usize, n: usize, col: &mut [f32]) {
    let plane = g.height * g.width;
    col.chunks_mut(n).enumerate().for_each(|(row, dst)| {
        let c = row / (g.kh * g.kw);
        let (i, j) = ((row / g.kw) % g.kh, row % g.kw);
        let src = &x[c * plane..][..plane];
        let dy = (i * g.dilation[0]) as isize - g.pad[0] as isize;
        let dx = (j * g.dilation[1]) as isize - g.pad[1] as isize;
        let mut p = p0;
        let mut o = 0;
        while o < n {
            let (oy, ox) = (p / g.out_w, p % g.out_w);
            // The rest of this output row, at most what is left of the tile.
            let run = (g.out_w - ox).min(n - o);
            let y = (oy * g.stride[0]) as isize + dy;
            let row_dst = &mut dst[o..o + run];
            if y < 0 || y >= g.height as isize {
                row_dst.fill(0.0);
            } else {
                let src_row = &src[y as usize * g.width..][..g.width];
                // Output columns t whose input column (ox + t)·s + dx is
                // inside the row: t in [lo, hi).
                let s = g.stride[1] as isize;
                let first = ox as isize * s + dx;
                let lo = if first >= 0 {
                    0
                } else {
                    ((-first + s - 1) / s) as usize
                };
                let hi = if first >= g.width as isize {
                    0
                } else {
                    (((g.width as isize - 1 - first) / s + 1) as usize).min(run)
                };
                let lo = lo.min(hi);
                row_dst[..lo].fill(0.0);
                row_dst[hi..].fill(0.0);
                let start = (first + lo as isize * s) as usize;
                if s == 1 {
                    row_dst[lo..hi].copy_from_slice(&src_row[start..start + (hi - lo)]);
                } else {
                    for (t, v) in row_dst[lo..hi].iter_mut().enumerate() {
                        *v = src_row[start + t * s as usize];
                    }
                }
            }
            o += run;
            p += run;
        }
    });
}
