//! 3x3 "same" convolutions for the DPT heads, without im2col.
//!
//! candle 0.11's CPU conv2d builds im2col tiles with scalar loops and scattered stores, which
//! made the DPT heads ~6x slower than PyTorch. Here the input is zero-padded once; on a
//! "wide" output grid of H x (W+2) (two throw-away columns per row), the window of every
//! kernel tap is then one contiguous run of each padded channel plane, so each of the 9 taps is
//! a single GEMM `[Cout, Cin] x [Cin, H*(W+2)]` accumulated in place. Same maths, full GEMM
//! speed, and only the padded copy as extra memory. On AVX-512 and AVX2 (FMA) CPUs the pass runs
//! the same wide-grid layout through the register-blocked microkernels of `conv_direct.rs`
//! instead of gemm (output channels a multiple of 8: every DPT layer).
//!
//! The backward pass uses the same trick: the input gradient is this convolution of the output
//! gradient with the flipped, transposed kernel, and the kernel gradient is, per tap, one GEMM
//! `[Cout, H*(W+2)] x [H*(W+2), Cin]` of the output gradient (zero in the spare columns) with
//! the shifted padded input. candle's own conv2d backward (conv_transpose2d and a
//! whole-image-kernel conv) ran on scalar dot products and took about half of a training step.
//! Non-CPU devices and other dtypes use candle's conv2d (the model's `Conv3x3` decides).

use super::conv_direct as conv_kernel;
use super::conv_kernel_grad::{self, KernelGradInput};
use super::f32_contiguous;
use super::scratch::with_scratch;
use super::threading::{chunks_for_each, for_each_index, map_collect, num_threads, threaded};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use std::cell::RefCell;

/// The forward pass's input layout for stride `st` (1 or 2): `st * st` phase planes per
/// channel, `Q_ab[r][c] = x[st r + a - 1][st c + b - 1]` (zero outside the image). Output
/// (oy, ox) sits at wide position `j = oy * qw + ox`, and its tap (ky, kx) reads phase
/// `(ky % st, kx % st)` at `j + (ky / st) * qw + kx / st`: every tap is one GEMM with unit
/// column stride. For stride 1 this is the single zero-padded plane of `(h+2) x (w+2)` (plus
/// two spare elements) that the backward pass uses too.
struct PhaseGrid {
    st: usize,
    ho: usize,
    wo: usize,
    qh: usize,
    qw: usize,
    /// Elements per phase plane (two spare ones keep the last tap's run in bounds).
    plane: usize,
}

impl PhaseGrid {
    fn new(h: usize, w: usize, st: usize) -> Self {
        let (ho, wo) = ((h - 1) / st + 1, (w - 1) / st + 1);
        let (qh, qw) = (ho + 2 / st, wo + 2 / st);
        Self {
            st,
            ho,
            wo,
            qh,
            qw,
            plane: qh * qw + 2,
        }
    }

    fn wide(&self) -> usize {
        self.ho * self.qw
    }

    /// The runs of real outputs among wide columns `[j0, j0 + cols)`: `(start, len)` pairs
    /// that skip the spare columns at the end of each grid row.
    fn valid_runs(&self, j0: usize, cols: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        let end = j0 + cols;
        let first_row = j0 / self.qw;
        (first_row..end.div_ceil(self.qw)).filter_map(move |oy| {
            let start = j0.max(oy * self.qw);
            let stop = end.min(oy * self.qw + self.wo);
            (start < stop).then(|| (start, stop - start))
        })
    }

    /// Offset of tap t's run inside the `[phase][Cin][plane]` buffer of `cin` channels.
    fn tap_offset(&self, t: usize, cin: usize) -> usize {
        let (ky, kx, st) = (t / 3, t % 3, self.st);
        ((ky % st) * st + kx % st) * cin * self.plane + (ky / st) * self.qw + kx / st
    }

    /// Fills the first `st * st * cin * plane` elements of `dst` from one image `[cin, h, w]`,
    /// padding included: every element is written, so `dst` may hold anything before (a
    /// reused scratch buffer).
    fn fill(&self, img: &[f32], cin: usize, h: usize, w: usize, dst: &mut [f32]) {
        let st = self.st;
        let planes = &mut dst[..st * st * cin * self.plane];
        chunks_for_each(planes, self.plane, planes.len(), |i, q| {
            let (phase, ci) = (i / cin, i % cin);
            let (a, bb) = (phase / st, phase % st);
            let (rows, spare) = q.split_at_mut(self.qh * self.qw);
            spare.fill(0.0);
            for (r, row) in rows.chunks_mut(self.qw).enumerate() {
                let Some(y) = (st * r + a).checked_sub(1).filter(|&y| y < h) else {
                    row.fill(0.0);
                    continue;
                };
                let src = &img[(ci * h + y) * w..(ci * h + y + 1) * w];
                if st == 1 {
                    row[0] = 0.0;
                    row[1..1 + w].copy_from_slice(src);
                    row[1 + w..].fill(0.0);
                    continue;
                }
                for (c, v) in row.iter_mut().enumerate() {
                    *v = match (st * c + bb).checked_sub(1).filter(|&xx| xx < w) {
                        Some(xx) => src[xx],
                        None => 0.0,
                    };
                }
            }
        });
    }
}

/// `[Cout][Cin][3x3]` kernel -> `[9][Cout][Cin]` per-tap matrices (`to_taps`), or back.
fn reorder_taps(src: &[f32], cout: usize, cin: usize, to_taps: bool) -> Vec<f32> {
    let mut dst = vec![0f32; 9 * cout * cin];
    for co in 0..cout {
        for ci in 0..cin {
            for t in 0..9 {
                let (kernel, tap) = ((co * cin + ci) * 9 + t, (t * cout + co) * cin + ci);
                if to_taps {
                    dst[tap] = src[kernel];
                } else {
                    dst[kernel] = src[tap];
                }
            }
        }
    }
    dst
}

/// `[Cout, Cin, 3, 3]` -> `[Cin, Cout, 3, 3]` with the taps reversed: the kernel whose "same"
/// convolution of the output gradient is the input gradient.
fn flipped_transposed(w: &Tensor) -> Result<Tensor> {
    let (cout, cin, _, _) = w.dims4()?;
    let rev: Vec<u32> = (0..9u32).rev().collect();
    let rev = Tensor::new(rev.as_slice(), w.device())?;
    w.detach()
        .transpose(0, 1)?
        .contiguous()?
        .reshape((cin, cout, 9))?
        .index_select(&rev, 2)?
        .reshape((cin, cout, 3, 3))
}

/// The kernel gradient: inputs x `[N, Cin, H, W]` and the output gradient `[N, Cout, H, W]`.
struct Conv3x3KernelGrad;

impl CustomOp2 for Conv3x3KernelGrad {
    fn name(&self) -> &'static str {
        "conv3x3-same-kernel-grad"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(xs, xl, "conv3x3: input")?;
        let g = f32_contiguous(gs, gl, "conv3x3: output gradient")?;
        let (n, cin, h, wd) = xl.shape().dims4()?;
        let (gn, cout, gh, gw) = gl.shape().dims4()?;
        if (gn, gh, gw) != (n, h, wd) {
            candle_core::bail!(
                "conv3x3 backward: gradient {:?} does not fit input {:?}",
                gl.shape(),
                xl.shape()
            );
        }
        let grid = PhaseGrid::new(h, wd, 1);
        let (pw, plane, wide) = (grid.qw, grid.plane, grid.wide());
        // Every image's padded input, and its output gradient on the wide grid (the spare
        // columns stay zero, so the throw-away outputs of the forward pass contribute nothing).
        // The padded planes go in the thread's scratch buffer, as in the forward pass (`fill`
        // writes every element); the wide gradient must start at zero.
        let taps = with_scratch(&PADDED, n * cin * plane, |padded| {
            let mut gwide = vec![0f32; n * cout * wide];
            for b in 0..n {
                grid.fill(
                    &x[b * cin * h * wd..(b + 1) * cin * h * wd],
                    cin,
                    h,
                    wd,
                    &mut padded[b * cin * plane..(b + 1) * cin * plane],
                );
                let gb = &g[b * cout * h * wd..(b + 1) * cout * h * wd];
                let wb = &mut gwide[b * cout * wide..(b + 1) * cout * wide];
                for (plane_g, plane_w) in gb.chunks_exact(h * wd).zip(wb.chunks_exact_mut(wide)) {
                    for (j, len) in grid.valid_runs(0, wide) {
                        let (y, xx) = (j / pw, j % pw);
                        plane_w[j..j + len].copy_from_slice(&plane_g[y * wd + xx..][..len]);
                    }
                }
            }
            let padded = &*padded;
            // The sums run over the grid's columns: a [Cout, Cin] result per tap is too small for
            // gemm to split over threads, so the columns are split instead, each piece summing into
            // its own partial kernel, and the partials are added at the end.
            let work = n * 9 * cout * cin * wide;
            let pieces = if threaded(work) {
                (2 * num_threads()).div_ceil(n).max(1)
            } else {
                1
            };
            let piece = wide.div_ceil(pieces).max(1);
            let offsets: [usize; 9] = std::array::from_fn(|t| grid.tap_offset(t, cin));
            let partials = map_collect(n * pieces, work, |task| {
                let (b, p) = (task / pieces, task % pieces);
                let j0 = (p * piece).min(wide);
                let len = piece.min(wide - j0);
                let mut taps = vec![0f32; 9 * cout * cin]; // [9][Cout][Cin]
                if len == 0 {
                    return taps;
                }
                let lhs = &gwide[b * cout * wide..(b + 1) * cout * wide];
                let rhs = &padded[b * cin * plane..(b + 1) * cin * plane];
                if conv_kernel_grad::available(cout) {
                    let input = KernelGradInput {
                        g: lhs,
                        ld: wide,
                        x: rhs,
                        plane,
                        offsets,
                        cout,
                        cin,
                    };
                    conv_kernel_grad::accumulate(&input, j0, len, &mut taps);
                    return taps;
                }
                for (t, &offset) in offsets.iter().enumerate() {
                    // SAFETY: dst is the [Cout, Cin] block of tap t inside `taps`; lhs reads
                    // columns j0..j0+len of the cout x wide row-major `lhs`; rhs element (j, ci) is
                    // rhs[ci * plane + offset + j0 + j] with offset + j0 + j < (h+2) * pw + 2 =
                    // plane. All are live Vecs of these sizes.
                    unsafe {
                        gemm::gemm(
                            cout,
                            cin,
                            len,
                            taps.as_mut_ptr().add(t * cout * cin),
                            1,
                            cin as isize,
                            false,
                            lhs.as_ptr().add(j0),
                            1,
                            wide as isize,
                            rhs.as_ptr().add(offset + j0),
                            plane as isize,
                            1,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            gemm::Parallelism::None,
                        );
                    }
                }
                taps
            });
            let mut taps = vec![0f32; 9 * cout * cin];
            for partial in &partials {
                for (t, v) in taps.iter_mut().zip(partial) {
                    *t += v;
                }
            }
            taps
        });
        let out = reorder_taps(&taps, cout, cin, false);
        Ok((CpuStorage::F32(out), Shape::from((cout, cin, 3, 3))))
    }
}
/// Floats of one column tile's working set (accumulator plus the three kernel rows' input
/// runs), 1 MiB: 1 MiB and 4 MiB tiles timed the same within noise.
const TILE_FLOATS: usize = 1 << 18;

thread_local! {
    /// The padded input planes, kept by the calling thread between convolutions: a fresh
    /// buffer for every convolution spent more time in page faults than the fill itself.
    static PADDED: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// One column tile's outputs, per worker thread.
    static TILE: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The output buffer, shared by the tiles, which write disjoint elements of it.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: the pointer is only written through at elements that exactly one tile owns (see the
// forward pass), while the Vec it points into outlives the parallel loop.
unsafe impl Send for OutPtr {}
// SAFETY: shared between the tiles for the same reason: no element is written by two of them,
// and none is read while the loop runs.
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The address of element `i` (a method, so closures capture the Sync wrapper rather
    /// than its raw-pointer field).
    ///
    /// # Safety
    /// `i` must lie inside the buffer.
    unsafe fn at(self, i: usize) -> *mut f32 {
        self.0.add(i)
    }
}

/// The shifted-GEMM path (CPUs without AVX-512, or `cout` not a multiple of 8): 9 gemm
/// calls, one per tap, accumulate one tile's `cout x cols` outputs into `dst` (row stride
/// `ld`).
#[allow(clippy::too_many_arguments)]
fn gemm_tile(
    padded: &[f32],
    taps: &[f32],
    offsets: &[usize; 9],
    plane: usize,
    cin: usize,
    cout: usize,
    j0: usize,
    cols: usize,
    dst: &mut [f32],
    ld: usize,
) {
    assert!(taps.len() == 9 * cout * cin && dst.len() >= (cout.max(1) - 1) * ld + cols);
    assert!(
        cin == 0 || (cin - 1) * plane + offsets.iter().max().unwrap() + j0 + cols <= padded.len()
    );
    for (t, &offset) in offsets.iter().enumerate() {
        // SAFETY: dst is cout x cols (row stride ld, checked above); lhs is the tap's
        // cout x cin block of `taps`; rhs reads, for channel ci, elements
        // offset + j0 + ci * plane + c for c < cols, inside `padded` (checked above).
        unsafe {
            gemm::gemm(
                cout,
                cols,
                cin,
                dst.as_mut_ptr(),
                1,
                ld as isize,
                t > 0,
                taps.as_ptr().add(t * cout * cin),
                1,
                cin as isize,
                padded.as_ptr().add(offset + j0),
                1,
                plane as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
}

/// Columns per tile of the microkernel path for a wide grid of `wide` columns whose taps reach
/// `reach` columns past a tile. Its outputs live in registers, so the budget is the input run
/// of one channel block, `CI_BLOCK x (tile + reach)` floats, in a quarter of L2 (a half and
/// an eighth timed the same or slower). Tiles come in a multiple of the thread count, so no
/// thread waits for a last odd tile.
fn direct_tile(wide: usize, reach: usize) -> usize {
    use conv_kernel::{CI_BLOCK, COLS};
    let max = (TILE_FLOATS / 4 / CI_BLOCK).saturating_sub(reach).max(COLS);
    let threads = num_threads();
    let tiles = wide.div_ceil(max).div_ceil(threads) * threads;
    wide.div_ceil(tiles).div_ceil(COLS) * COLS
}

struct Conv3x3Same<'a> {
    stride: usize,
    /// Inference only (the backward pass knows neither): a per-channel bias and an output
    /// ReLU applied as the outputs are stored.
    bias: Option<&'a [f32]>,
    relu: bool,
}

impl Conv3x3Same<'static> {
    fn plain(stride: usize) -> Self {
        Self {
            stride,
            bias: None,
            relu: false,
        }
    }
}

impl CustomOp2 for Conv3x3Same<'_> {
    fn name(&self) -> &'static str {
        "conv3x3-same-shifted-gemm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(xs, xl, "conv3x3: input")?;
        let w = f32_contiguous(ws, wl, "conv3x3: kernel")?;
        let (n, cin, h, wd) = xl.shape().dims4()?;
        let (cout, cin_w, kh, kw) = wl.shape().dims4()?;
        if cin_w != cin || kh != 3 || kw != 3 {
            candle_core::bail!(
                "conv3x3: weight {:?} does not fit input {:?}",
                wl.shape(),
                xl.shape()
            );
        }
        if let Some(b) = &self.bias {
            if b.len() != cout {
                candle_core::bail!("conv3x3: {} bias values for {cout} channels", b.len());
            }
        }
        let st = self.stride;
        if st == 0 || st > 2 {
            candle_core::bail!("conv3x3: stride {st} is not 1 or 2");
        }
        let grid = PhaseGrid::new(h, wd, st);
        let (ho, wo, qw, wide) = (grid.ho, grid.wo, grid.qw, grid.wide());
        let direct = conv_kernel::available(cout);
        // The wide grid in column tiles: a tile's outputs and the input runs its taps read
        // stay in L2 across the 9 taps (one GEMM over the whole grid re-streamed both from
        // memory 9 times: 66-130 GFLOP/s on the DPT heads' full-resolution layers), and the
        // tiles give the threads independent work. The microkernel keeps its outputs in
        // registers, so its tiles budget for the input run alone: the tile's columns plus the
        // taps' reach (two grid rows at stride 1), for every input channel.
        let tile = if direct {
            direct_tile(wide, grid.tap_offset(8, 1) % grid.plane)
        } else {
            (TILE_FLOATS / (3 * cin + cout)).clamp(256, 8192).min(wide)
        };
        let tiles = wide.div_ceil(tile);
        // Weights per tap, [9][Cout][Cin], for gemm; or in the microkernel's order.
        let taps = if direct {
            conv_kernel::pack_weights(w, cout, cin)
        } else {
            reorder_taps(w, cout, cin, true)
        };
        // Not zeroed: the tiles below write every output element (they partition the wide
        // grid, and its valid runs cover each output row), and a calloc of reused heap memory
        // is a memset on one thread while the others wait (90 MB for a 296 x 296 layer).
        let out_len = n * cout * ho * wo;
        let mut out: Vec<f32> = Vec::with_capacity(out_len);
        let offsets: [usize; 9] = std::array::from_fn(|t| grid.tap_offset(t, cin));
        // The microkernel's last column block may read up to COLS - 1 floats past the grid.
        let padded_len = st * st * cin * grid.plane + conv_kernel::COLS;
        with_scratch(&PADDED, padded_len, |padded| {
            for b in 0..n {
                grid.fill(
                    &x[b * cin * h * wd..(b + 1) * cin * h * wd],
                    cin,
                    h,
                    wd,
                    padded,
                );
                let padded = &*padded;
                // SAFETY: image b's [cout, ho, wo] block lies inside out's capacity (n images).
                let image_start = unsafe { out.as_mut_ptr().add(b * cout * ho * wo) };
                let image_out = OutPtr(image_start);
                for_each_index(tiles, 9 * cout * cin * wide, |ti| {
                    let j0 = ti * tile;
                    let cols = tile.min(wide - j0);
                    with_scratch(&TILE, cout * tile, |dst| {
                        if direct {
                            let input = conv_kernel::TapInput {
                                x: padded,
                                offsets,
                                plane: grid.plane,
                                cin,
                            };
                            let bias = self.bias;
                            conv_kernel::conv_tile(
                                &input, &taps, bias, self.relu, cout, j0, cols, dst, tile,
                            );
                        } else {
                            gemm_tile(
                                padded, &taps, &offsets, grid.plane, cin, cout, j0, cols, dst, tile,
                            );
                        }
                        // The gemm path adds the bias and applies the ReLU as it copies out.
                        let post = !direct && (self.bias.is_some() || self.relu);
                        let (bias, relu) = (self.bias, self.relu);
                        for (co, src) in dst.chunks(tile).enumerate() {
                            let shift = bias.filter(|_| post).map_or(0.0, |b| b[co]);
                            for (j, len) in grid.valid_runs(j0, cols) {
                                let (oy, ox) = (j / qw, j % qw);
                                let run = &src[j - j0..][..len];
                                // SAFETY: (co, oy, ox..ox+len) lies inside this image's
                                // [cout, ho, wo] block of `out` (valid_runs keeps ox + len
                                // <= wo and oy < ho), and the tiles partition the wide
                                // grid, so no two tiles write the same element.
                                let row = unsafe {
                                    std::slice::from_raw_parts_mut(
                                        image_out.at((co * ho + oy) * wo + ox),
                                        len,
                                    )
                                };
                                row.copy_from_slice(run);
                                if post {
                                    for v in row.iter_mut() {
                                        *v += shift;
                                        if relu {
                                            *v = v.max(0.0);
                                        }
                                    }
                                }
                            }
                        }
                    });
                });
            }
        });
        // SAFETY: the loop above wrote all out_len elements (see the allocation).
        unsafe { out.set_len(out_len) };
        Ok((CpuStorage::F32(out), Shape::from((n, cout, ho, wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if self.stride != 1 {
            candle_core::bail!("conv3x3: the backward pass is for stride 1 only");
        }
        let grad = grad.contiguous()?;
        let grad_x = grad.apply_op2_no_bwd(&flipped_transposed(w)?, &Conv3x3Same::plain(1))?;
        let grad_w = x
            .detach()
            .contiguous()?
            .apply_op2_no_bwd(&grad, &Conv3x3KernelGrad)?;
        Ok((Some(grad_x), Some(grad_w)))
    }
}

/// `relu?(conv3x3(x, w) + b)` at stride 1 as one node of the training graph: the bias and
/// the ReLU are applied as the outputs are stored, as in inference. Composed, the same layer is
/// three nodes over the full output (convolution, bias, ReLU), and candle's backward pass
/// zero-fills and adds a gradient buffer for each.
struct Conv3x3BiasRelu {
    relu: bool,
}

impl CustomOp3 for Conv3x3BiasRelu {
    fn name(&self) -> &'static str {
        "conv3x3-bias-relu"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let b = f32_contiguous(bs, bl, "conv3x3: bias")?;
        let cout = wl.shape().dims4()?.0;
        if b.len() != cout {
            candle_core::bail!(
                "conv3x3: bias of {} values for kernel {:?}",
                b.len(),
                wl.shape()
            );
        }
        Conv3x3Same {
            stride: 1,
            bias: Some(b),
            relu: self.relu,
        }
        .cpu_fwd(xs, xl, ws, wl)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        // Through the ReLU: an output that was clamped passes no gradient.
        let grad = if self.relu {
            grad.apply_op2_no_bwd(&res.detach().contiguous()?, &PassWherePositive)?
        } else {
            grad
        };
        let grad_b = grad.apply_op1_no_bwd(&ChannelSum)?;
        let grad_x = grad.apply_op2_no_bwd(&flipped_transposed(w)?, &Conv3x3Same::plain(1))?;
        let grad_w = x
            .detach()
            .contiguous()?
            .apply_op2_no_bwd(&grad, &Conv3x3KernelGrad)?;
        Ok((Some(grad_x), Some(grad_w), Some(grad_b)))
    }
}

/// `grad` where `out > 0`, 0 elsewhere: the gradient through a ReLU whose output is `out`.
struct PassWherePositive;

impl CustomOp2 for PassWherePositive {
    fn name(&self) -> &'static str {
        "relu-backward"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        os: &CpuStorage,
        ol: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_contiguous(gs, gl, "relu backward: gradient")?;
        let o = f32_contiguous(os, ol, "relu backward: output")?;
        if g.len() != o.len() {
            candle_core::bail!(
                "relu backward: gradient {:?} for output {:?}",
                gl.shape(),
                ol.shape()
            );
        }
        let out = g
            .iter()
            .zip(o)
            .map(|(&g, &o)| if o > 0.0 { g } else { 0.0 })
            .collect();
        Ok((CpuStorage::F32(out), gl.shape().clone()))
    }
}

/// `x + b` for `x` [N, C, H, W] and a per-channel bias `b` [C].
struct ChannelBias;

impl CustomOp2 for ChannelBias {
    fn name(&self) -> &'static str {
        "channel-bias-add"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(xs, xl, "channel bias: input")?;
        let b = f32_contiguous(bs, bl, "channel bias: bias")?;
        let (_, c, h, w) = xl.shape().dims4()?;
        if b.len() != c {
            candle_core::bail!(
                "channel bias of {} values for input {:?}",
                b.len(),
                xl.shape()
            );
        }
        let mut out = x.to_vec();
        for (i, plane) in out.chunks_mut((h * w).max(1)).enumerate() {
            let v = b[i % c];
            plane.iter_mut().for_each(|p| *p += v);
        }
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let grad_b = grad.apply_op1_no_bwd(&ChannelSum)?;
        Ok((Some(grad), Some(grad_b)))
    }
}

/// Per-channel sums of [N, C, H, W] -> [C] (the bias gradient), one contiguous pass.
struct ChannelSum;

impl candle_core::CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "channel-sum"
    }

    fn cpu_fwd(&self, gs: &CpuStorage, gl: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_contiguous(gs, gl, "channel bias: gradient")?;
        let (_, c, h, w) = gl.shape().dims4()?;
        let mut sums = vec![0f64; c];
        for (i, plane) in g.chunks((h * w).max(1)).enumerate() {
            sums[i % c] += plane.iter().map(|&v| v as f64).sum::<f64>();
        }
        let sums = sums.into_iter().map(|v| v as f32).collect();
        Ok((CpuStorage::F32(sums), Shape::from(c)))
    }
}

/// The 3x3 convolution (padding 1, stride `stride` of 1 or 2) of f32 CPU tensors x
/// [N, Cin, H, W] and w [Cout, Cin, 3, 3], with an optional per-channel `bias` [Cout] and the
/// ReLU that follows (`relu`) applied as the outputs are stored. Inference only.
pub fn conv3x3(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    bias: Option<&[f32]>,
    relu: bool,
) -> Result<Tensor> {
    let op = Conv3x3Same { stride, bias, relu };
    x.contiguous()?.apply_op2_no_bwd(&w.contiguous()?, &op)
}

/// The 3x3 "same" convolution (stride 1, no bias) of f32 CPU tensors x [N, Cin, H, W] and
/// w [Cout, Cin, 3, 3], with a backward pass for both (training).
pub fn conv3x3_differentiable(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&w.contiguous()?, Conv3x3Same::plain(1))
}

/// `conv3x3(x, w) + b`, then a ReLU when `relu`, at stride 1 (padding 1), for f32 CPU tensors
/// x [N, Cin, H, W], w [Cout, Cin, 3, 3] and b [Cout], as one differentiable op: the backward
/// pass gives the input, kernel and bias gradients (training).
pub fn conv3x3_bias_differentiable(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    relu: bool,
) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, Conv3x3BiasRelu { relu })
}

/// `x + b` for f32 CPU tensors x [N, C, H, W] and a per-channel bias b [C]. With
/// `differentiable` its backward sums the gradient per channel plane in one pass: candle's
/// `broadcast_add` backward reduces over N, H and W with a strided loop, about a fifth of a
/// training step in the DPT heads.
pub fn channel_bias(x: &Tensor, b: &Tensor, differentiable: bool) -> Result<Tensor> {
    let x = x.contiguous()?;
    let b = b.contiguous()?;
    if differentiable {
        x.apply_op2(&b, ChannelBias)
    } else {
        x.apply_op2_no_bwd(&b, &ChannelBias)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{all_finite, max_abs_diff, poison_heap};
    use candle_core::{DType, Device};

    /// Random input `[n, cin, h, w]`, kernel `[cout, cin, 3, 3]` and bias `[cout]`.
    fn random_conv(n: usize, cin: usize, cout: usize, h: usize, w: usize) -> [Tensor; 3] {
        let dev = Device::Cpu;
        [
            Tensor::randn(0f32, 1.0, (n, cin, h, w), &dev).unwrap(),
            Tensor::randn(0f32, 1.0, (cout, cin, 3, 3), &dev).unwrap(),
            Tensor::randn(0f32, 1.0, cout, &dev).unwrap(),
        ]
    }

    fn host(t: &Tensor) -> Vec<f32> {
        t.to_vec1::<f32>().unwrap()
    }

    /// candle's conv2d (padding 1) plus the bias: the reference.
    fn candle_conv(x: &Tensor, k: &Tensor, b: &Tensor, stride: usize) -> Tensor {
        let cout = b.dim(0).unwrap();
        x.conv2d(k, 1, stride, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap())
            .unwrap()
    }

    #[test]
    fn matches_candle_conv2d() {
        // Output channels that are a multiple of 8 take the AVX-512 microkernel (where the CPU
        // has it), the others the gemm path. The shapes run one after another on this thread,
        // smaller after larger, so the reused padding buffer holds stale values each time.
        for (n, cin, cout, h, w) in [
            (2, 3, 5, 7, 9),
            (1, 8, 4, 1, 1),
            (1, 4, 6, 5, 1),
            (3, 16, 16, 12, 10),
            // Several column tiles, the last one partial.
            (1, 40, 8, 37, 61),
            // Three blocks of input channels, the last one partial.
            (1, 130, 16, 20, 30),
            (1, 2, 8, 3, 4),
        ] {
            let [x, k, b] = random_conv(n, cin, cout, h, w);
            let ours = conv3x3(&x, &k, 1, Some(&host(&b)), false).unwrap();
            let d = max_abs_diff(&ours, &candle_conv(&x, &k, &b, 1));
            // Sums of 9 * cin products of unit-variance terms, in another order than candle's.
            let tol = 1e-4 * ((9 * cin) as f32 / 100.0).sqrt().max(1.0);
            assert!(d < tol, "{n} {cin} {cout} {h} {w}: {d}");
        }
    }

    /// The output starts uninitialised: every element must be written, on both paths, at
    /// stride 1 and 2, with several column tiles and an odd last one.
    #[test]
    fn every_output_element_is_written() {
        for (n, cin, cout, h, w) in [(2, 5, 6, 9, 11), (1, 40, 8, 37, 61), (2, 16, 16, 13, 7)] {
            let [x, k, b] = random_conv(n, cin, cout, h, w);
            let bias = host(&b);
            poison_heap(n * cout * h * w);
            assert!(
                all_finite(&conv3x3(&x, &k, 1, Some(&bias), false).unwrap()),
                "{n} {cin} {cout} {h} {w}"
            );
            let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
            poison_heap(n * cout * ho * wo);
            let y = conv3x3(&x, &k, 2, Some(&bias), false).unwrap();
            assert_eq!(y.dims4().unwrap(), (n, cout, ho, wo));
            assert!(all_finite(&y), "stride 2: {n} {cin} {cout} {h} {w}");
        }
    }

    #[test]
    fn fused_relu_matches_conv_then_relu() {
        for (cin, cout) in [(12, 16), (7, 5)] {
            let [x, k, b] = random_conv(2, cin, cout, 9, 13);
            let ours = conv3x3(&x, &k, 1, Some(&host(&b)), true).unwrap();
            let theirs = candle_conv(&x, &k, &b, 1).relu().unwrap();
            let d = max_abs_diff(&ours, &theirs);
            assert!(d < 1e-4, "{cin} -> {cout}: {d}");
            assert!(
                ours.flatten_all()
                    .unwrap()
                    .min(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    >= 0.0
            );
        }
    }

    #[test]
    fn valid_runs_skip_the_spare_columns() {
        // 3 x 4 outputs on a grid of rows of 6 (two spare columns each).
        let grid = PhaseGrid::new(3, 4, 1);
        assert_eq!(grid.qw, 6);
        let runs: Vec<_> = grid.valid_runs(2, 12).collect();
        assert_eq!(runs, vec![(2, 2), (6, 4), (12, 2)]);
        assert_eq!(grid.valid_runs(4, 2).count(), 0);
    }

    #[test]
    fn stride2_matches_candle_conv2d() {
        // Odd and even sides (the padded row is rounded up to an even length), one pixel, and
        // several column tiles.
        for (n, cin, cout, h, w) in [
            (2, 3, 5, 7, 9),
            (1, 4, 6, 8, 6),
            (1, 2, 3, 1, 1),
            (1, 5, 2, 2, 7),
            (1, 40, 8, 75, 93),
        ] {
            let [x, k, b] = random_conv(n, cin, cout, h, w);
            let ours = conv3x3(&x, &k, 2, Some(&host(&b)), false).unwrap();
            let theirs = candle_conv(&x, &k, &b, 2);
            assert_eq!(ours.dims(), theirs.dims(), "{n} {cin} {cout} {h} {w}");
            let d = max_abs_diff(&ours, &theirs);
            assert!(d < 1e-4, "{n} {cin} {cout} {h} {w}: {d}");
        }
    }

    /// The gradients of `sum(y * r)` with respect to the input, kernel and bias (`r` a fixed
    /// random weighting of the outputs, so every output element matters).
    fn weighted_grads(y: &Tensor, r: &Tensor, args: [&Tensor; 3]) -> [Tensor; 3] {
        let g = (y * r).unwrap().sum_all().unwrap().backward().unwrap();
        args.map(|t| g.get(t).expect("gradient").clone())
    }

    /// Each of the input, kernel and bias gradients within 1e-3 of the reference's.
    fn assert_grads_close(ours: &[Tensor; 3], theirs: &[Tensor; 3], case: &str) {
        for (name, (a, b)) in ["input", "kernel", "bias"]
            .iter()
            .zip(ours.iter().zip(theirs))
        {
            assert_eq!(a.dims(), b.dims(), "{name}");
            let d = max_abs_diff(a, b);
            assert!(d < 1e-3, "{name}, {case}: {d}");
        }
    }

    #[test]
    fn gradients_match_candle_conv2d() {
        use candle_core::Var;
        let dev = Device::Cpu;
        // The last case is large enough for the kernel gradient to split over threads.
        for (n, cin, cout, h, w) in [
            (2, 3, 5, 7, 9),
            (1, 4, 6, 5, 1),
            (3, 8, 4, 6, 11),
            (2, 8, 8, 40, 36),
        ] {
            let x = Var::randn(0f32, 1.0, (n, cin, h, w), &dev).unwrap();
            let k = Var::randn(0f32, 1.0, (cout, cin, 3, 3), &dev).unwrap();
            let b = Var::randn(0f32, 1.0, cout, &dev).unwrap();
            let r = Tensor::randn(0f32, 1.0, (n, cout, h, w), &dev).unwrap();
            let args = [x.as_tensor(), k.as_tensor(), b.as_tensor()];
            let y = conv3x3_differentiable(x.as_tensor(), k.as_tensor()).unwrap();
            let ours = weighted_grads(&channel_bias(&y, b.as_tensor(), true).unwrap(), &r, args);
            let composed = candle_conv(x.as_tensor(), k.as_tensor(), b.as_tensor(), 1);
            let theirs = weighted_grads(&composed, &r, args);
            assert_grads_close(&ours, &theirs, &format!("{n} {cin} {cout} {h} {w}"));
        }
    }

    /// The fused op's value and gradients against the composed convolution, bias and ReLU
    /// (candle's conv2d, broadcast_add, relu).
    #[test]
    fn fused_bias_relu_gradients_match_the_composed_ops() {
        use candle_core::Var;
        let dev = Device::Cpu;
        for relu in [false, true] {
            for (n, cin, cout, h, w) in [(2, 3, 5, 7, 9), (1, 4, 6, 5, 1), (3, 8, 4, 6, 11)] {
                let x = Var::randn(0f32, 1.0, (n, cin, h, w), &dev).unwrap();
                let k = Var::randn(0f32, 1.0, (cout, cin, 3, 3), &dev).unwrap();
                let b = Var::randn(0f32, 1.0, cout, &dev).unwrap();
                let r = Tensor::randn(0f32, 1.0, (n, cout, h, w), &dev).unwrap();
                let args = [x.as_tensor(), k.as_tensor(), b.as_tensor()];
                let fused =
                    conv3x3_bias_differentiable(x.as_tensor(), k.as_tensor(), b.as_tensor(), relu)
                        .unwrap();
                let composed = candle_conv(x.as_tensor(), k.as_tensor(), b.as_tensor(), 1);
                let composed = if relu {
                    composed.relu().unwrap()
                } else {
                    composed
                };
                let case = format!("relu {relu}, {n} {cin} {cout} {h} {w}");
                assert!(max_abs_diff(&fused, &composed) < 1e-4, "value, {case}");
                let ours = weighted_grads(&fused, &r, args);
                let theirs = weighted_grads(&composed, &r, args);
                assert_grads_close(&ours, &theirs, &case);
            }
        }
    }

    /// Central finite differences of a weighted sum of the fused op's outputs (f32, so the
    /// step is large and the tolerance loose) against its backward pass, on entries of each
    /// argument, skipping the entries whose step crosses the ReLU's kink.
    #[test]
    fn fused_bias_relu_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let (n, cin, cout, h, w) = (1, 3, 4, 5, 6);
        // Seeded: how many sampled entries sit away from the kink depends on the draw, and an
        // unseeded one left too few now and then.
        use crate::kernels::test_util::seeded_normal;
        let x = seeded_normal((n, cin, h, w), 1.0, 1, &dev);
        let k = seeded_normal((cout, cin, 3, 3), 0.5, 2, &dev);
        let b = seeded_normal(cout, 1.0, 3, &dev);
        let r = seeded_normal((n, cout, h, w), 1.0, 4, &dev);
        let f = |x: &Tensor, k: &Tensor, b: &Tensor| -> f64 {
            let y = conv3x3_bias_differentiable(x, k, b, true).unwrap();
            (y * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        let vars = [x, k, b].map(|t| candle_core::Var::from_tensor(&t).unwrap());
        let y = conv3x3_bias_differentiable(
            vars[0].as_tensor(),
            vars[1].as_tensor(),
            vars[2].as_tensor(),
            true,
        )
        .unwrap();
        let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let eps = 1e-2f32;
        let mut checked = 0;
        for (arg, var) in vars.iter().enumerate() {
            let base: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let g: Vec<f32> = grads
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            for i in (0..base.len()).step_by(base.len().div_ceil(7)) {
                let at = |d: f32| {
                    let mut v = base.clone();
                    v[i] += d;
                    let t = Tensor::from_vec(v, var.as_tensor().shape(), &dev).unwrap();
                    let mut args: Vec<Tensor> =
                        vars.iter().map(|v| v.as_tensor().detach()).collect();
                    args[arg] = t;
                    f(&args[0], &args[1], &args[2])
                };
                // Skip an entry whose step moves an output across the ReLU's kink: there the
                // one-sided slopes differ (the loss is piecewise linear in each entry).
                let (plus, minus, mid) = (at(eps), at(-eps), at(0.0));
                let (right, left) = ((plus - mid) / eps as f64, (mid - minus) / eps as f64);
                if (right - left).abs() > 5e-3 * (1.0 + right.abs()) {
                    continue;
                }
                let numeric = (plus - minus) / (2.0 * eps as f64);
                let analytic = g[i] as f64;
                assert!(
                    (numeric - analytic).abs() < 2e-2 * (1.0 + analytic.abs()),
                    "argument {arg} entry {i}: finite difference {numeric}, backward {analytic}"
                );
                checked += 1;
            }
        }
        assert!(checked >= 12, "only {checked} entries away from the kink");
    }

    #[test]
    fn channel_bias_matches_broadcast_add_with_gradients() {
        use candle_core::Var;
        let dev = Device::Cpu;
        let x = Var::randn(0f32, 1.0, (2, 5, 3, 4), &dev).unwrap();
        let b = Var::randn(0f32, 1.0, 5, &dev).unwrap();
        let r = Tensor::randn(0f32, 1.0, (2, 5, 3, 4), &dev).unwrap();
        let run = |y: Tensor| {
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let gx = g.get(x.as_tensor()).unwrap().clone();
            let gb = g.get(b.as_tensor()).unwrap().clone();
            (y, gx, gb)
        };
        let ours = run(channel_bias(x.as_tensor(), b.as_tensor(), true).unwrap());
        let theirs = run(x
            .as_tensor()
            .broadcast_add(&b.as_tensor().reshape((1, 5, 1, 1)).unwrap())
            .unwrap());
        assert!(max_abs_diff(&ours.0, &theirs.0) < 1e-6);
        assert!(max_abs_diff(&ours.1, &theirs.1) < 1e-6);
        assert_eq!(ours.2.dims(), &[5]);
        assert!(max_abs_diff(&ours.2, &theirs.2) < 1e-4);
        // A bias of the wrong length is an error, not a panic.
        let bad = Tensor::zeros(4, DType::F32, &dev).unwrap();
        assert!(channel_bias(x.as_tensor(), &bad, true).is_err());
    }
}
