//! The convolutions, one sample at a time: im2col of one sample's C × H × W input into a
//! patch × positions matrix that stays in cache (150 × 484 floats, 290 KiB, for the first layer
//! of a 48 × 48 × 6 input), one matrix product with the filters, and bias and ReLU fused into
//! the pass over the product while it is still in cache. Nothing the size of a whole
//! minibatch's im2col is ever built: the backward pass builds each sample's patches again.
//!
//! A minibatch is cut into tiles of [`TILE`] samples; the threads of a fit take tiles, and the
//! gradients of the filters are summed per tile and then over the tiles in tile order, so a
//! fit gives the same bits on 1 thread as on 8.

use nalgebra::{DMatrixView, DMatrixViewMut};

use super::config::ConvGeometry;
use crate::learn::mlp::Dense;

/// Samples per tile: the unit of work of a thread and of the filters' gradient sums.
pub(super) const TILE: usize = 8;

/// At or below this size in any dimension nalgebra's `gemm` does not call sgemm.
const SMALL: usize = 5;

/// C = α·A·B + β·C for row and column strides given in elements: `a` is m × k, `b` k × n, `c`
/// m × n. nalgebra's strided views hand the strides to matrixmultiply's sgemm as they are, so
/// neither operand is copied into a matrix first.
pub(super) fn sgemm(
    (m, k, n): (usize, usize, usize),
    alpha: f32,
    (a, rsa, csa): (&[f32], usize, usize),
    (b, rsb, csb): (&[f32], usize, usize),
    beta: f32,
    (c, rsc, csc): (&mut [f32], usize, usize),
) {
    if m == 0 || n == 0 || k == 0 {
        if beta == 0.0 {
            c.fill(0.0);
        }
        return;
    }
    if m <= SMALL || k <= SMALL || n <= SMALL {
        // nalgebra loops over columns below its sgemm threshold, with indexing that assumes
        // contiguous views; these products are small, so plain loops serve.
        for i in 0..m {
            for j in 0..n {
                let dot: f32 = (0..k)
                    .map(|l| a[i * rsa + l * csa] * b[l * rsb + j * csb])
                    .sum();
                let y = &mut c[i * rsc + j * csc];
                *y = alpha * dot + if beta == 0.0 { 0.0 } else { beta * *y };
            }
        }
        return;
    }
    let a = DMatrixView::from_slice_with_strides(a, m, k, rsa, csa);
    let b = DMatrixView::from_slice_with_strides(b, k, n, rsb, csb);
    let mut c = DMatrixViewMut::from_slice_with_strides_mut(c, m, n, rsc, csc);
    c.gemm(alpha, &a, &b, beta);
}

/// im2col of one sample: `input` is C × H × W, `cols` becomes patch × positions, row
/// (c·k + ky)·k + kx, column oy·W_out + ox holding input (c, oy·s + ky, ox·s + kx).
pub(super) fn im2col(input: &[f32], g: &ConvGeometry, cols: &mut [f32]) {
    let (k, s, p) = (g.kernel, g.stride, g.positions());
    let plane = g.in_height * g.in_width;
    for c in 0..g.in_channels {
        let channel = &input[c * plane..(c + 1) * plane];
        for ky in 0..k {
            for kx in 0..k {
                let row = (c * k + ky) * k + kx;
                let dst = &mut cols[row * p..(row + 1) * p];
                for oy in 0..g.out_height {
                    let src = &channel[(oy * s + ky) * g.in_width + kx..];
                    let out = &mut dst[oy * g.out_width..(oy + 1) * g.out_width];
                    if s == 1 {
                        out.copy_from_slice(&src[..g.out_width]);
                    } else {
                        for (ox, o) in out.iter_mut().enumerate() {
                            *o = src[ox * s];
                        }
                    }
                }
            }
        }
    }
}

/// col2im, the adjoint of [`im2col`]: adds every entry of `cols` (patch × positions) back
/// onto the input position it was copied from; `input` (C × H × W) is overwritten.
pub(super) fn col2im(cols: &[f32], g: &ConvGeometry, input: &mut [f32]) {
    input.fill(0.0);
    let (k, s, p) = (g.kernel, g.stride, g.positions());
    let plane = g.in_height * g.in_width;
    for c in 0..g.in_channels {
        let channel = &mut input[c * plane..(c + 1) * plane];
        for ky in 0..k {
            for kx in 0..k {
                let row = (c * k + ky) * k + kx;
                let src = &cols[row * p..(row + 1) * p];
                for oy in 0..g.out_height {
                    let dst = &mut channel[(oy * s + ky) * g.in_width + kx..];
                    let values = &src[oy * g.out_width..(oy + 1) * g.out_width];
                    for (ox, v) in values.iter().enumerate() {
                        dst[ox * s] += v;
                    }
                }
            }
        }
    }
}

/// One sample through one convolution: `out` (filters × positions) = ReLU(W·im2col(input) + b).
/// `cols` is scratch of at least patch × positions.
pub(super) fn forward(
    layer: &Dense,
    g: &ConvGeometry,
    input: &[f32],
    cols: &mut [f32],
    out: &mut [f32],
) {
    let (patch, p, f) = (g.patch_len(), g.positions(), g.out_channels);
    let cols = &mut cols[..patch * p];
    im2col(input, g, cols);
    // W is stored column-major, filters × patch: element (f, j) at j·F + f.
    sgemm(
        (f, patch, p),
        1.0,
        (layer.weights().as_slice(), 1, f),
        (cols, p, 1),
        0.0,
        (out, p, 1),
    );
    for (row, &b) in out.chunks_exact_mut(p).zip(layer.bias().iter()) {
        for v in row {
            *v = (*v + b).max(0.0);
        }
    }
}

/// One sample back through one convolution. `d_out` (filters × positions) is ∂L/∂ of the
/// layer's ReLU output, `out` that output; ∂L/∂W (column-major, as [`Dense`] stores W) and
/// ∂L/∂b are added to `dw` and `db`, and, when `d_input` is given, ∂L/∂input (C × H × W)
/// is written there. `cols` and `d_cols` are scratch of at least patch × positions.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward(
    layer: &Dense,
    g: &ConvGeometry,
    input: &[f32],
    out: &[f32],
    d_out: &mut [f32],
    (dw, db): (&mut [f32], &mut [f32]),
    scratch: (&mut [f32], &mut [f32]),
    d_input: Option<&mut [f32]>,
) {
    let (patch, p, f) = (g.patch_len(), g.positions(), g.out_channels);
    for (d, &o) in d_out.iter_mut().zip(out) {
        if o <= 0.0 {
            *d = 0.0;
        }
    }
    for (row, b) in d_out.chunks_exact(p).zip(db.iter_mut()) {
        *b += row.iter().sum::<f32>();
    }
    let (cols, d_cols) = scratch;
    let cols = &mut cols[..patch * p];
    im2col(input, g, cols);
    // dW (f × patch, column-major) += dOut (f × p) · colsᵀ (p × patch).
    sgemm(
        (f, p, patch),
        1.0,
        (d_out, p, 1),
        (cols, 1, p),
        1.0,
        (dw, 1, f),
    );
    if let Some(d_input) = d_input {
        let d_cols = &mut d_cols[..patch * p];
        // dCols (patch × p) = Wᵀ (patch × f) · dOut (f × p).
        sgemm(
            (patch, f, p),
            1.0,
            (layer.weights().as_slice(), f, 1),
            (d_out, p, 1),
            0.0,
            (d_cols, p, 1),
        );
        col2im(d_cols, g, d_input);
    }
}

/// Runs `work` on every item, spread over one scoped thread per scratch in `scratch` (runs of
/// consecutive items each, in order); with one, on this thread.
pub(super) fn for_each<T: Send, S: Send>(
    items: Vec<T>,
    scratch: &mut [S],
    work: impl Fn(&mut S, T) + Sync,
) {
    let threads = scratch.len().clamp(1, items.len().max(1));
    if threads == 1 {
        let s = &mut scratch[0];
        items.into_iter().for_each(|item| work(s, item));
        return;
    }
    let per = items.len().div_ceil(threads);
    let mut items = items.into_iter();
    std::thread::scope(|scope| {
        for s in scratch.iter_mut().take(threads) {
            let chunk: Vec<T> = items.by_ref().take(per).collect();
            let work = &work;
            scope.spawn(move || chunk.into_iter().for_each(|item| work(s, item)));
        }
    });
}
