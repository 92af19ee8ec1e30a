//! Our own vector loops, compiled at run time for the widest unit the CPU has (pulp's dispatch:
//! AVX2 + FMA or AVX-512 on x86; the build itself targets plain x86-64, whose loops run four
//! floats at a time).
//!
//! - [`wide`]: runs a closure of elementwise loops in that mode.
//! - [`Panels`]: a matrix packed once for many products by a few rows, the LSTM's recurrent step
//!   (each step multiplies one `h` row per window by the same `H × 4H` weights). A general gemm
//!   repacks nothing for so few rows but then streams the weights with a row's stride between
//!   consecutive reads; packed in column panels they stream in order.

use pulp::Simd;

/// Runs `f` compiled for the widest vector unit the CPU has. Only what is inlined into `f` gains,
/// so call it as `wide(#[inline(always)] || body(..))` with `body` `#[inline(always)]`. The
/// loops it is used for are plain IEEE arithmetic (no fused multiply-add), so every path gives
/// the same bits.
#[inline(always)]
pub(crate) fn wide<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

/// Columns per panel.
const PANEL: usize = 16;
/// Rows of the left factor per block: the block's `ROWS × PANEL` sums stay in registers
/// (12 AVX2 registers of 16 at 8 floats a lane).
const ROWS: usize = 6;

/// A `k × n` matrix stored as panels of [`PANEL`] columns, each panel `k` rows of [`PANEL`]
/// values (the columns past `n` in the last panel zero).
pub(crate) struct Panels {
    k: usize,
    n: usize,
    data: Vec<f32>,
}

impl Panels {
    /// Packs the `k × n` matrix whose entry `(r, c)` is `w[r * rs + c * cs]`: `(rs, cs)` is
    /// `(n, 1)` for `w` in row-major order, `(1, k)` for the transpose of a row-major `n × k`
    /// matrix (read a panel at a time, 16 of its rows side by side, so no transposed copy is
    /// needed first).
    pub(crate) fn pack(w: &[f32], k: usize, n: usize, strides: (usize, usize)) -> Panels {
        let mut p = Panels::empty();
        p.repack(w, k, n, strides);
        p
    }

    /// A matrix of nothing, to [`Panels::repack`] into.
    pub(crate) fn empty() -> Panels {
        Panels {
            k: 0,
            n: 0,
            data: Vec::new(),
        }
    }

    /// [`Panels::pack`] into this buffer, which grows only when the matrix does: the attention
    /// core packs several small matrices per head, and an allocation each would add up.
    pub(crate) fn repack(&mut self, w: &[f32], k: usize, n: usize, (rs, cs): (usize, usize)) {
        assert_eq!(
            w.len(),
            k * n,
            "Panels::pack: {} values for {k} x {n}",
            w.len()
        );
        let panels = n.div_ceil(PANEL);
        // Every value below is written, padding included, so old contents need no clearing.
        self.data.resize(panels * k * PANEL, 0.0);
        self.k = k;
        self.n = n;
        for (p, panel) in self.data.chunks_exact_mut(k * PANEL).enumerate() {
            let c0 = p * PANEL;
            let width = PANEL.min(n - c0);
            if rs == 1 && width == PANEL {
                // A transpose: each of the panel's columns is a run of `w`, read side by side.
                let cols: [&[f32]; PANEL] = std::array::from_fn(|c| &w[(c0 + c) * cs..][..k]);
                for (row, dst) in (0..k).zip(panel.chunks_exact_mut(PANEL)) {
                    for (d, col) in dst.iter_mut().zip(&cols) {
                        *d = col[row];
                    }
                }
                continue;
            }
            for (row, dst) in panel.chunks_exact_mut(PANEL).enumerate() {
                let (dst, pad) = dst.split_at_mut(width);
                if cs == 1 {
                    // Row-major: a panel row is a plain copy (of a constant length when the
                    // panel is full, so moves inline rather than a call to memmove).
                    let src = &w[row * rs + c0..];
                    if let Ok(full) = <&mut [f32; PANEL]>::try_from(&mut *dst) {
                        full.copy_from_slice(&src[..PANEL]);
                    } else {
                        dst.copy_from_slice(&src[..width]);
                    }
                } else {
                    for (c, d) in dst.iter_mut().enumerate() {
                        *d = w[row * rs + (c0 + c) * cs];
                    }
                }
                pad.fill(0.0);
            }
        }
    }

    /// `out = x · W` for `rows` rows of `x` (`rows × k`, row-major) into `out` (`rows × n`).
    /// Each sum runs over `k` in order with fused multiply-adds where the CPU has them.
    pub(crate) fn product(&self, x: &[f32], rows: usize, out: &mut [f32]) {
        self.run(x, rows, (out, self.n), false);
    }

    /// [`Panels::product`] into rows `stride` apart (`stride ≥ n`): a block of columns of a
    /// wider matrix (one head's part of the attention's rows).
    pub(crate) fn product_strided(&self, x: &[f32], rows: usize, out: &mut [f32], stride: usize) {
        self.run(x, rows, (out, stride), false);
    }

    /// `out += x · W`, as [`Panels::product`] with each sum starting from `out`'s value (the
    /// LSTM's gates: input projection and bias written first, no second pass to add them).
    pub(crate) fn product_add(&self, x: &[f32], rows: usize, out: &mut [f32]) {
        self.run(x, rows, (out, self.n), true);
    }

    fn run(&self, x: &[f32], rows: usize, (out, stride): (&mut [f32], usize), add: bool) {
        assert!(
            stride >= self.n
                && x.len() >= rows * self.k
                && (rows == 0 || out.len() >= (rows - 1) * stride + self.n),
            "Panels::product: {} inputs, {} outputs (rows {stride} apart) for {rows} rows of \
             {} x {}",
            x.len(),
            out.len(),
            self.k,
            self.n
        );
        pulp::Arch::new().dispatch(Product {
            p: self,
            x,
            rows,
            out,
            stride,
            add,
        });
    }
}

struct Product<'a> {
    p: &'a Panels,
    x: &'a [f32],
    rows: usize,
    out: &'a mut [f32],
    /// Values from one output row to the next.
    stride: usize,
    /// Start each sum from `out` instead of zero.
    add: bool,
}

impl pulp::WithSimd for Product<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        // Vectors per panel row; a lane width that does not divide a panel takes plain loops.
        match S::F32_LANES {
            16 => blocks::<S, 1>(simd, self),
            8 => blocks::<S, 2>(simd, self),
            4 => blocks::<S, 4>(simd, self),
            _ => plain(self),
        }
    }
}

/// The product panel by panel, each panel (`k × 16` values, in L1 for the recurrence's
/// `k = 256`) times every block of rows in turn: the matrix streams through the caches once
/// per product. The rows are cut into as few blocks of at most [`ROWS`] as they need, of
/// near-equal size (21 rows: 6, 5, 5, 5 rather than 6, 6, 6, 3: a block of 3 rows waits on
/// its loads, one of 5 still on its multiply-adds).
#[inline(always)]
fn blocks<S: Simd, const NV: usize>(simd: S, job: Product<'_>) {
    let Product {
        p,
        x,
        rows,
        out,
        stride,
        add,
    } = job;
    let (k, n) = (p.k, p.n);
    let count = rows.div_ceil(ROWS);
    let (base, extra) = (rows / count.max(1), rows % count.max(1));
    for (pi, panel) in p.data.chunks_exact(k * PANEL).enumerate() {
        let (w, _) = S::as_simd_f32s(panel);
        let w = &w[..k * NV];
        let col = pi * PANEL;
        let mut r0 = 0;
        for b in 0..count {
            let len = base + usize::from(b < extra);
            let x = &x[r0 * k..rows * k];
            let out = &mut out[r0 * stride..];
            let at = Block {
                k,
                n,
                stride,
                col,
                add,
            };
            match len {
                1 => block::<S, NV, 1>(simd, w, x, out, at),
                2 => block::<S, NV, 2>(simd, w, x, out, at),
                3 => block::<S, NV, 3>(simd, w, x, out, at),
                4 => block::<S, NV, 4>(simd, w, x, out, at),
                5 => block::<S, NV, 5>(simd, w, x, out, at),
                _ => block::<S, NV, ROWS>(simd, w, x, out, at),
            }
            r0 += len;
        }
    }
}

/// Where a block's sums go: columns `col..col + PANEL` of an output of `n` columns (those
/// past `n` not written), the sums over `k`, started from the output when `add`.
#[derive(Clone, Copy)]
struct Block {
    k: usize,
    n: usize,
    /// Values from one output row to the next.
    stride: usize,
    col: usize,
    add: bool,
}

/// `R` rows of `x` (stride `k`) times one panel `w` (`k` rows of `NV` vectors) into `out`
/// (stride `n`) as [`Block`] says.
#[inline(always)]
fn block<S: Simd, const NV: usize, const R: usize>(
    simd: S,
    w: &[S::f32s],
    x: &[f32],
    out: &mut [f32],
    Block {
        k,
        n,
        stride,
        col,
        add,
    }: Block,
) {
    let xs: [&[f32]; R] = std::array::from_fn(|r| &x[r * k..(r + 1) * k]);
    let width = PANEL.min(n - col);
    let mut acc = [[simd.splat_f32s(0.0); NV]; R];
    if add {
        // Into the sums by value (as they leave below), so they stay in registers.
        for (r, acc) in acc.iter_mut().enumerate() {
            let mut start = [0f32; PANEL];
            start[..width].copy_from_slice(&out[r * stride + col..r * stride + col + width]);
            let (src, _) = S::as_simd_f32s(&start);
            for (a, s) in acc.iter_mut().zip(src) {
                *a = *s;
            }
        }
    }
    for kk in 0..k {
        let wv = &w[kk * NV..(kk + 1) * NV];
        for (acc, xr) in acc.iter_mut().zip(&xs) {
            let xv = simd.splat_f32s(xr[kk]);
            for (a, wv) in acc.iter_mut().zip(wv) {
                *a = simd.mul_add_f32s(xv, *wv, *a);
            }
        }
    }
    // The sums leave by value, vector by vector: copying them out as a slice of `acc` kept
    // `acc` in memory, and the loop above then stored every sum back to the stack each step
    // (a third of the speed).
    for (r, acc) in acc.into_iter().enumerate() {
        let mut sums = [0f32; PANEL];
        let (dst, _) = S::as_mut_simd_f32s(&mut sums);
        for (d, a) in dst.iter_mut().zip(acc) {
            *d = a;
        }
        let dst = &mut out[r * stride + col..r * stride + col + width];
        // A constant length for a full panel: inline moves, not a call to memmove.
        if let Ok(full) = <&mut [f32; PANEL]>::try_from(&mut *dst) {
            *full = sums;
        } else {
            dst.copy_from_slice(&sums[..width]);
        }
    }
}

/// The product without vectors (pulp's scalar path: an x86-64 without AVX2, or another
/// architecture). Plain multiply and add: `f32::mul_add` there would be a libm call per term.
fn plain(job: Product<'_>) {
    let Product {
        p,
        x,
        rows,
        out,
        stride,
        add,
    } = job;
    let (k, n) = (p.k, p.n);
    for r in 0..rows {
        let o = &mut out[r * stride..r * stride + n];
        if !add {
            o.fill(0.0);
        }
        for (pi, panel) in p.data.chunks_exact(k * PANEL).enumerate() {
            let col = pi * PANEL;
            let width = PANEL.min(n - col);
            for kk in 0..k {
                let xv = x[r * k + kk];
                let wrow = &panel[kk * PANEL..kk * PANEL + width];
                for (o, w) in o[col..col + width].iter_mut().zip(wrow) {
                    *o += xv * w;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values in [-1, 1) from a small xorshift generator.
    fn values(len: usize, mut state: u64) -> Vec<f32> {
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// The packed product against the textbook triple loop in f64, at every row count from 1
    /// to past two blocks and at widths that fill panels and that leave the last one short.
    #[test]
    fn packed_product_is_the_textbook_product() {
        for (k, n) in [(256, 1024), (4, 16), (3, 8), (7, 37), (1, 1)] {
            let w = values(k * n, 0x9E37_79B9 + (k * n) as u64);
            // The same matrix packed from row-major values and from its transpose's.
            let wt: Vec<f32> = (0..n * k).map(|i| w[(i % k) * n + i / k]).collect();
            let panels = Panels::pack(&w, k, n, (n, 1));
            assert_eq!(Panels::pack(&wt, k, n, (1, k)).data, panels.data);
            for rows in 1..=23 {
                let x = values(rows * k, 77 + rows as u64);
                let start = values(rows * n, 99 + rows as u64);
                let mut out = vec![f32::NAN; rows * n];
                panels.product(&x, rows, &mut out);
                let mut added = start.clone();
                panels.product_add(&x, rows, &mut added);
                // Into every other block of `n` columns of rows `2n + 3` apart.
                let stride = 2 * n + 3;
                let mut wide_out = vec![f32::NAN; rows * stride];
                panels.product_strided(&x, rows, &mut wide_out[n..], stride);
                for r in 0..rows {
                    assert_eq!(
                        wide_out[r * stride + n..r * stride + 2 * n],
                        out[r * n..(r + 1) * n],
                        "strided rows {rows}"
                    );
                    assert!(wide_out[r * stride..r * stride + n]
                        .iter()
                        .all(|v| v.is_nan()));
                }
                for r in 0..rows {
                    for j in 0..n {
                        let want: f64 = (0..k)
                            .map(|kk| f64::from(x[r * k + kk]) * f64::from(w[kk * n + j]))
                            .sum();
                        let tol = 1e-5 * (k as f64).sqrt().max(1.0);
                        let got = f64::from(out[r * n + j]);
                        assert!(
                            (got - want).abs() <= tol,
                            "k {k} n {n} rows {rows}: [{r}][{j}] = {got}, want {want}"
                        );
                        let got = f64::from(added[r * n + j]) - f64::from(start[r * n + j]);
                        assert!(
                            (got - want).abs() <= tol,
                            "k {k} n {n} rows {rows}, added: [{r}][{j}] = {got}, want {want}"
                        );
                    }
                }
            }
        }
    }

    /// Packing into a buffer that held a larger matrix gives what a fresh pack gives (the
    /// padding columns zeroed again).
    #[test]
    fn repacking_reuses_the_buffer() {
        let mut p = Panels::pack(&values(40 * 50, 3), 40, 50, (50, 1));
        for (k, n) in [(7, 5), (3, 17), (40, 50)] {
            let w = values(k * n, 11 + k as u64);
            for strides in [(n, 1), (1, k)] {
                p.repack(&w, k, n, strides);
                let fresh = Panels::pack(&w, k, n, strides);
                assert_eq!((p.k, p.n, &p.data), (fresh.k, fresh.n, &fresh.data));
            }
        }
    }

    /// The lane-free path (what a CPU without a usable vector width runs) against the vector
    /// path, on the recurrence's shape.
    #[test]
    fn plain_path_agrees_with_the_vector_path() {
        let (k, n, rows) = (64, 96, 9);
        let w = values(k * n, 5);
        let x = values(rows * k, 6);
        let panels = Panels::pack(&w, k, n, (n, 1));
        // Into zeros (the product), then adding to values already there.
        for (add, start) in [(false, vec![0f32; rows * n]), (true, values(rows * n, 7))] {
            let (mut vector, mut scalar) = (start.clone(), start);
            if add {
                panels.product_add(&x, rows, &mut vector);
            } else {
                panels.product(&x, rows, &mut vector);
            }
            plain(Product {
                p: &panels,
                x: &x,
                rows,
                out: &mut scalar,
                stride: n,
                add,
            });
            for (a, b) in vector.iter().zip(&scalar) {
                assert!((a - b).abs() <= 1e-5, "add {add}: {a} vs {b}");
            }
        }
    }
}
