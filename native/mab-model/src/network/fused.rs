// ---------------------------------------------------------------------------------------------
// The whole network as one candle op.
//
// candle's autograd pays, per node, for a zero-filled gradient buffer and an add, and the
// network as plain ops is several dozen nodes over (B·T, 512) tensors; most of a training step
// went there and to page faults. So `Mab::forward` runs the network as a single custom op whose
// forward and backward are written out here: matmuls go through candle (the AVX-512 gemm),
// except the attention core's small per-head products, which run on our packed kernel with
// their softmax ([`super::attention_core`]); everything between them (bias, activation,
// positions, head split, residual, LSTM gates, dropout, copy-through) is one fused pass over
// the rows. `Mab::forward_reference` is the same function in candle ops; tests hold the two
// together.
// ---------------------------------------------------------------------------------------------

use super::attention_core::{core_backward, core_forward_rows};
use super::*;
use std::ops::Range;

pub(super) fn cpu_tensor(v: Vec<f32>, shape: impl Into<Shape>) -> candle_core::Result<Tensor> {
    Tensor::from_vec(v, shape, &Device::Cpu)
}

/// Runs `f` on a contiguous f32 CPU tensor's values without copying them.
fn read<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let (st, layout) = t.storage_and_layout();
    match &*st {
        Storage::Cpu(cpu) => {
            let s = cpu.as_slice::<f32>()?;
            let v = layout
                .contiguous_offsets()
                .and_then(|(a, b)| s.get(a..b))
                .ok_or_else(|| candle_core::Error::Msg("mab: buffer not contiguous".into()))?;
            Ok(f(v))
        }
        _ => Err(candle_core::Error::Msg(
            "mab: the fused network runs on the CPU".into(),
        )),
    }
}

pub(super) fn values(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// Something added row-wise after the activation: row `r` of the output gets row
/// `r % rows` of `data` (or row `map[r]` with a map), and row `r % rows` of `then` when given.
#[derive(Clone, Copy)]
struct RowAdd<'a> {
    data: &'a [f32],
    rows: usize,
    map: Option<&'a [usize]>,
    then: Option<&'a [f32]>,
}

impl<'a> RowAdd<'a> {
    /// Row `r % rows` of `data`.
    fn cyclic(data: &'a [f32], rows: usize) -> RowAdd<'a> {
        RowAdd {
            data,
            rows,
            map: None,
            then: None,
        }
    }
}

/// `act(pre + bias) (+ add)` over rows of width `bias.len()`, written over `pre` (a fresh
/// matmul output): no second buffer to allocate, zero and fault in.
fn bias_act(
    pre: Tensor,
    bias: &[f32],
    act: Option<Activation>,
    add: Option<RowAdd<'_>>,
) -> candle_core::Result<Tensor> {
    pre.inplace_op1(&BiasAct { bias, act, add })?;
    Ok(pre)
}

struct BiasAct<'a> {
    bias: &'a [f32],
    act: Option<Activation>,
    add: Option<RowAdd<'a>>,
}

/// The contiguous f32 values of a CPU storage, for writing in place.
fn values_mut<'s>(
    storage: &'s mut CpuStorage,
    layout: &Layout,
) -> candle_core::Result<&'s mut [f32]> {
    let range = layout.contiguous_offsets();
    match (storage, range) {
        (CpuStorage::F32(v), Some((a, b))) => v
            .get_mut(a..b)
            .ok_or_else(|| candle_core::Error::Msg("mab: layout outside its buffer".into())),
        _ => Err(candle_core::Error::Msg(
            "mab: in-place pass needs contiguous f32 values".into(),
        )),
    }
}

impl InplaceOp1 for BiasAct<'_> {
    fn name(&self) -> &'static str {
        "mab-bias-act"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let w = self.bias.len();
        let p = values_mut(storage, layout)?;
        if w == 0 || p.len() % w != 0 {
            return Err(candle_core::Error::Msg(format!(
                "mab: {} values are not rows of {w}",
                p.len()
            )));
        }
        let (bias, act, add) = (self.bias, self.act, self.add);
        p.par_chunks_mut(w)
            .enumerate()
            .with_min_len(32)
            .for_each(|(r, o)| {
                wide(
                    #[inline(always)]
                    || bias_act_row(o, r, bias, act, add),
                )
            });
        Ok(())
    }
}

/// Row `r` of [`BiasAct`]: bias, activation, then the row added.
#[inline(always)]
fn bias_act_row(
    o: &mut [f32],
    r: usize,
    bias: &[f32],
    act: Option<Activation>,
    add: Option<RowAdd<'_>>,
) {
    let w = bias.len();
    for (o, b) in o.iter_mut().zip(bias) {
        *o += b;
    }
    activate_in_place(o, act);
    if let Some(a) = add {
        let at = a.map.map_or(r % a.rows, |m| m[r]);
        for (o, s) in o.iter_mut().zip(&a.data[at * w..(at + 1) * w]) {
            *o += s;
        }
        if let Some(then) = a.then {
            let at = r % a.rows;
            for (o, s) in o.iter_mut().zip(&then[at * w..(at + 1) * w]) {
                *o += s;
            }
        }
    }
}

/// Softmax over one row of attention scores, in place.
#[inline(always)]
pub(super) fn softmax_row(row: &mut [f32]) {
    // The maximum and the sum run as eight interleaved partial results, and the exponentials
    // in a loop of their own: a single running value is a chain kept in order, which held
    // the whole row (exponentials included) to one lane.
    const LANES: usize = 8;
    let mut part = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (m, x) in part.iter_mut().zip(c) {
            *m = m.max(*x);
        }
    }
    // Plain loops to finish, not iterator folds: those are calls that run outside the wide
    // mode.
    let mut mx = f32::NEG_INFINITY;
    for x in part.iter().chain(chunks.remainder()) {
        mx = mx.max(*x);
    }
    for e in row.iter_mut() {
        *e = fast_exp(*e - mx);
    }
    let mut part = [0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (s, x) in part.iter_mut().zip(c) {
            *s += x;
        }
    }
    let mut sum = 0.0;
    for x in part.iter().chain(chunks.remainder()) {
        sum += x;
    }
    let inv = 1.0 / sum;
    for e in row.iter_mut() {
        *e *= inv;
    }
}

/// The activation over a row, with the variant chosen outside the loop so each loop vectorises.
#[inline(always)]
fn activate_in_place(o: &mut [f32], act: Option<Activation>) {
    match act {
        None => {}
        Some(Activation::Relu) => o.iter_mut().for_each(|v| *v = v.max(0.0)),
        Some(Activation::LeakyRelu { slope }) => o
            .iter_mut()
            .for_each(|v| *v = if *v > 0.0 { *v } else { *v * slope }),
        Some(Activation::Tanh) => o.iter_mut().for_each(|v| *v = v.tanh()),
    }
}

/// The gradient through an activation, read off its output `y`.
fn act_grad(g: &Tensor, y: &Tensor, act: Activation) -> candle_core::Result<Tensor> {
    let shape = g.shape().clone();
    let out = read(g, |g| {
        read(y, |y| {
            let mut out = vec![0f32; g.len()];
            out.par_chunks_mut(4096)
                .zip(g.par_chunks(4096).zip(y.par_chunks(4096)))
                .for_each(|(o, (g, y))| {
                    let it = o.iter_mut().zip(g.iter().zip(y));
                    match act {
                        Activation::Relu => {
                            it.for_each(|(o, (g, y))| *o = if *y > 0.0 { *g } else { 0.0 })
                        }
                        Activation::LeakyRelu { slope } => {
                            it.for_each(|(o, (g, y))| *o = if *y > 0.0 { *g } else { *g * slope })
                        }
                        Activation::Tanh => it.for_each(|(o, (g, y))| *o = *g * (1.0 - y * y)),
                    }
                });
            out
        })
    })??;
    cpu_tensor(out, shape)
}

/// Sum over rows of an `(N, w)` buffer (a bias gradient). Blocks of rows are summed in
/// parallel and the partial sums added in block order, so the result does not depend on how
/// rayon happened to split the work (training runs must repeat bit for bit).
fn col_sum(t: &Tensor, w: usize) -> candle_core::Result<Vec<f32>> {
    read(t, |v| {
        let partial: Vec<Vec<f32>> = v
            .par_chunks(w * 256)
            .map(|block| {
                let mut acc = vec![0f32; w];
                for row in block.chunks_exact(w) {
                    for (a, x) in acc.iter_mut().zip(row) {
                        *a += x;
                    }
                }
                acc
            })
            .collect();
        let mut total = vec![0f32; w];
        for p in &partial {
            for (a, x) in total.iter_mut().zip(p) {
                *a += x;
            }
        }
        total
    })
}

/// Elementwise product with a saved buffer (dropout).
fn times(t: &Tensor, m: &[f32]) -> candle_core::Result<Tensor> {
    let shape = t.shape().clone();
    let v = read(t, |v| {
        v.iter().zip(m).map(|(a, b)| a * b).collect::<Vec<f32>>()
    })?;
    cpu_tensor(v, shape)
}

/// The weights, as the fused passes want them.
struct HostWeights {
    enc: Vec<(Tensor, Vec<f32>)>,
    /// q, k and v weights `(D, D)` each (the forward runs three products: three outputs of
    /// `(N, D)` go through the gemm faster than one of `(N, 3D)`, and no concatenation).
    qkv_parts: [Tensor; 3],
    /// The three stacked `(3D, D)`, for the backward pass only.
    qkv_w: Option<Tensor>,
    qkv_b: Vec<f32>,
    out_w: Tensor,
    out_b: Vec<f32>,
    w_ih: [Tensor; 2],
    /// The recurrent weights packed for the forward steps, once per call for all groups.
    whh_fwd: [Panels; 2],
    /// The same for the backward steps, for the backward pass only.
    whh_bwd: Option<[Panels; 2]>,
    lstm_bias: [Vec<f32>; 2],
    dec: Vec<(Tensor, Vec<f32>)>,
    /// The sinusoidal positions `(T, D)` of a forward pass, made once per call.
    pe: Option<Vec<f32>>,
    /// The positions' share of q, k and v (`pe · W`, `(T, D)` each), when rows that are the
    /// same frame share the per-frame layers ([`NetOp::with_frames`]).
    pe_qkv: Option<[Vec<f32>; 3]>,
}

/// What the forward pass keeps for the backward pass.
struct NetTape {
    trunk: TrunkKept,
    lstm: LstmTape,
    drop: Option<Vec<f32>>,
    hd: Tensor,
    dec: Vec<Tensor>,
}

pub(super) struct NetOp {
    net: Mab,
    batch: usize,
    time: usize,
    drop: Option<Vec<f32>>,
    record: bool,
    /// The frame of each row (`b·T + t`), when windows overlap ([`NetOp::with_frames`]).
    frames: Option<Vec<usize>>,
    /// Each group's tape ([`NetOp::groups`]), for the backward pass.
    saved: SavedTape<Vec<NetTape>>,
}

impl NetOp {
    /// The op for `net` on `batch` windows of `time` frames, with `drop` (the dropout scales,
    /// or none); `record` keeps what the backward pass needs.
    pub(super) fn new(
        net: &Mab,
        batch: usize,
        time: usize,
        drop: Option<Vec<f32>>,
        record: bool,
    ) -> NetOp {
        NetOp {
            net: net.clone(),
            batch,
            time,
            drop,
            record,
            frames: None,
            saved: SavedTape::new("mab"),
        }
    }

    /// Inference on overlapping windows: `frames` names the frame of each row, rows of one
    /// frame having the same input. The layers before the positions are added (the encoder)
    /// then run once per frame, and so do the attention's input products, through their
    /// linearity: `(h + pe_t)·W = h·W + pe_t·W`, the second term made for the `T` slots
    /// and kept between calls ([`pe_qkv`]).
    pub(super) fn with_frames(mut self, frames: Vec<usize>) -> NetOp {
        self.frames = Some(frames);
        self
    }
}

/// The rows of a batch that are the same frame ([`NetOp::with_frames`]).
struct SharedRows {
    /// The first row of each distinct frame, in order of appearance.
    first: Vec<usize>,
    /// For each row, its frame's index in `first`.
    of_row: Vec<usize>,
}

impl SharedRows {
    /// The distinct frames of `frames`; an error if two rows of a frame differ in `x` (`xw`
    /// per row) or `m` (`c` per row).
    fn new(
        frames: &[usize],
        (x, xw): (&[f32], usize),
        (m, c): (&[f32], usize),
    ) -> candle_core::Result<SharedRows> {
        let mut at = std::collections::HashMap::with_capacity(frames.len());
        let mut first = Vec::new();
        let mut of_row = Vec::with_capacity(frames.len());
        for (r, f) in frames.iter().enumerate() {
            let u = *at.entry(*f).or_insert_with(|| {
                first.push(r);
                first.len() - 1
            });
            let r0 = first[u];
            // Bit for bit (a NaN equals itself here).
            let same_bits = |v: &[f32], w: usize| {
                v[r * w..(r + 1) * w]
                    .iter()
                    .zip(&v[r0 * w..(r0 + 1) * w])
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            };
            let same = same_bits(x, xw) && same_bits(m, c);
            if !same {
                return Err(candle_core::Error::Msg(format!(
                    "mab: rows {r0} and {r} are both frame {f} but their inputs differ"
                )));
            }
            of_row.push(u);
        }
        Ok(SharedRows { first, of_row })
    }
}

impl Mab {
    /// Every trainable tensor in a fixed order (the order of the fused op's flat weight input).
    pub(super) fn params(&self) -> Vec<&Tensor> {
        let mut v = Vec::new();
        for l in &self.encoder {
            v.push(&l.weight);
            v.push(&l.bias);
        }
        let a = &self.attention;
        for l in [&a.q_proj, &a.k_proj, &a.v_proj, &a.out_proj] {
            v.push(&l.weight);
            v.push(&l.bias);
        }
        for d in [&self.bilstm.fwd, &self.bilstm.bwd] {
            v.extend([&d.w_ih, &d.w_hh, &d.b_ih, &d.b_hh]);
        }
        for l in &self.decoder {
            v.push(&l.weight);
            v.push(&l.bias);
        }
        v
    }

    /// The weights for one pass; `backward` adds the stacked copies only the backward pass
    /// reads.
    fn host_weights(&self, backward: bool) -> candle_core::Result<HostWeights> {
        let dense = |l: &Dense| -> candle_core::Result<(Tensor, Vec<f32>)> {
            Ok((l.weight.detach().contiguous()?, values(&l.bias)?))
        };
        let a = &self.attention;
        let qkv_parts = [
            a.q_proj.weight.detach().contiguous()?,
            a.k_proj.weight.detach().contiguous()?,
            a.v_proj.weight.detach().contiguous()?,
        ];
        let qkv_w = if backward {
            Some(Tensor::cat(&qkv_parts, 0)?)
        } else {
            None
        };
        let qkv_b: Vec<f32> = [&a.q_proj.bias, &a.k_proj.bias, &a.v_proj.bias]
            .iter()
            .map(|b| values(b))
            .collect::<candle_core::Result<Vec<_>>>()?
            .concat();
        let (f, b) = (&self.bilstm.fwd, &self.bilstm.bwd);
        let (w0, w1) = (values(&f.w_hh)?, values(&b.w_hh)?);
        let h = self.cfg.lstm_hidden;
        let whh_fwd = forward_panels([&w0, &w1], h);
        let whh_bwd = backward.then(|| backward_panels([&w0, &w1], h));
        let lb = |d: &LstmDirection| values(&(&d.b_ih.detach() + &d.b_hh.detach())?);
        Ok(HostWeights {
            enc: self
                .encoder
                .iter()
                .map(dense)
                .collect::<candle_core::Result<_>>()?,
            qkv_parts,
            qkv_w,
            qkv_b,
            out_w: a.out_proj.weight.detach().contiguous()?,
            out_b: values(&a.out_proj.bias)?,
            w_ih: [f.w_ih.detach().contiguous()?, b.w_ih.detach().contiguous()?],
            whh_fwd,
            whh_bwd,
            lstm_bias: [lb(f)?, lb(b)?],
            dec: self
                .decoder
                .iter()
                .map(dense)
                .collect::<candle_core::Result<_>>()?,
            pe: None,
            pe_qkv: None,
        })
    }

    /// [`Mab::host_weights`] for a forward pass of `op`: with the positions, and their share
    /// of q, k and v when the rows share frames.
    fn pass_weights(&self, op: &NetOp) -> candle_core::Result<HostWeights> {
        let mut hw = self.host_weights(false)?;
        let (t, dim) = (op.time, self.cfg.model_dim());
        if self.cfg.position == PositionEncoding::Sinusoidal {
            let pe = sinusoidal_values(t, dim, self.cfg.position_scale);
            if op.frames.is_some() && !op.record {
                hw.pe_qkv = Some(pe_qkv(
                    &hw.qkv_parts,
                    &pe,
                    (t, dim),
                    self.cfg.position_scale,
                )?);
            }
            hw.pe = Some(pe);
        }
        Ok(hw)
    }
}

/// The positions' share of q, k and v last made, with the weights it was made from: a fill
/// makes one network call per batch of windows, and callers fill take after take with one
/// model, so the same `T` rows of products would be made again each call (about 1% of a
/// 1,000-frame fill at one thread).
struct PeQkvCache {
    key: (usize, usize, u32),
    weights: [Vec<f32>; 3],
    pe_qkv: [Vec<f32>; 3],
}

static PE_QKV: std::sync::Mutex<Option<PeQkvCache>> = std::sync::Mutex::new(None);

/// `pe · W` for the q, k and v weights `w` (`(D, D)` each) and positions `pe` (`(T, D)`),
/// from [`PE_QKV`] when the weights are the ones it was made from (compared value for value:
/// a model being trained changes its weights in place).
fn pe_qkv(
    w: &[Tensor; 3],
    pe: &[f32],
    (t, dim): (usize, usize),
    scale: f32,
) -> candle_core::Result<[Vec<f32>; 3]> {
    let key = (t, dim, scale.to_bits());
    let mut cache = PE_QKV
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(c) = cache.as_ref() {
        let mut same = c.key == key;
        for (w, kept) in w.iter().zip(&c.weights) {
            same = same && read(w, |w| w == &kept[..])?;
        }
        if same {
            return Ok(c.pe_qkv.clone());
        }
    }
    let pe_t = cpu_tensor(pe.to_vec(), (t, dim))?;
    let part = |w: &Tensor| values(&pe_t.matmul(&w.t()?)?);
    let made = [part(&w[0])?, part(&w[1])?, part(&w[2])?];
    *cache = Some(PeQkvCache {
        key,
        weights: [values(&w[0])?, values(&w[1])?, values(&w[2])?],
        pe_qkv: made.clone(),
    });
    Ok(made)
}

/// The gradients of a pass's positions and mask.
type InputGrads = (Vec<f32>, Vec<f32>);

/// What the encoder and the attention keep of one pass for the backward pass.
struct TrunkKept {
    inp: Tensor,
    enc: Vec<Tensor>,
    a0: Tensor,
    /// q (scaled), k, v `(B·heads, T, d)` and the softmax `(B·heads, T, T)`, row-major.
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    p: Vec<f32>,
    om: Tensor,
    a1: Tensor,
}

/// The encoder, attention and BiLSTM of one pass (everything before the dropout).
struct Trunk {
    kept: TrunkKept,
    /// The BiLSTM's output, `(B·T, 2H)` row-major.
    hl: Vec<f32>,
    lstm: Option<LstmTape>,
}

/// The matrix-product FLOP of `rows` rows through dense `layers` (2 per multiply-add).
fn layers_flop(layers: &[(Tensor, Vec<f32>)], rows: usize) -> f64 {
    layers
        .iter()
        .map(|(w, _)| 2.0 * rows as f64 * w.elem_count() as f64)
        .sum()
}

/// How many groups a training pass splits its batch into (see [`NetOp::groups`]): a fixed
/// number, so that the gradients, summed over the groups, do not depend on the thread count.
const TRAINING_GROUPS: usize = 2;

impl NetOp {
    /// The windows of a batch are independent until the loss, so a pass runs them as groups
    /// of near-equal size, each group's whole pass (and, in training, its backward pass) a
    /// task on rayon's pool: each thread then runs its groups' products end to end, at the
    /// one-thread kernels' efficiency, instead of every product being split between the
    /// threads and joined again dozens of times per pass. Inference makes one group per
    /// thread (two per thread were 5-8% slower at two threads once the recurrence streamed
    /// its packed weights once per group and step): a window's output does not depend on the
    /// rows beside it in a product, so the grouping changes no bit of it (tested below). Training makes
    /// [`TRAINING_GROUPS`] groups at any thread count and adds their weight gradients in
    /// group order. The window ranges.
    fn groups(&self) -> Vec<Range<usize>> {
        let threads = rayon::current_num_threads();
        let parts = if self.record {
            TRAINING_GROUPS
        } else {
            threads
        }
        .min(self.batch)
        .max(1);
        let (base, extra) = (self.batch / parts, self.batch % parts);
        let mut start = 0;
        (0..parts)
            .map(|i| {
                let len = base + usize::from(i < extra);
                start += len;
                start - len..start
            })
            .collect()
    }

    /// The values of windows `g` in a buffer of `width` values per frame.
    fn rows(&self, g: &Range<usize>, width: usize) -> Range<usize> {
        g.start * self.time * width..g.end * self.time * width
    }

    /// `f(op, index, windows)` for each group of windows ([`NetOp::groups`]), `op` the op of
    /// that group alone (its dropout scales cut from this op's), in parallel; the results in
    /// group order.
    fn per_group<R: Send>(
        &self,
        f: impl Fn(&NetOp, usize, &Range<usize>) -> candle_core::Result<R> + Sync,
    ) -> candle_core::Result<Vec<R>> {
        let groups = self.groups();
        if groups.len() == 1 {
            return Ok(vec![f(self, 0, &groups[0])?]);
        }
        let width = self.net.cfg.lstm_output();
        groups
            .into_par_iter()
            .enumerate()
            .map(|(i, g)| {
                let drop = self.drop.as_ref().map(|d| d[self.rows(&g, width)].to_vec());
                let mut op = NetOp::new(&self.net, g.len(), self.time, drop, self.record);
                op.frames = self.frames.as_ref().map(|f| f[self.rows(&g, 1)].to_vec());
                f(&op, i, &g)
            })
            .collect()
    }

    /// The output, and in training each group's tape.
    fn forward(&self, x: &[f32], m: &[f32]) -> candle_core::Result<(Vec<f32>, Vec<NetTape>)> {
        let hw = self.net.pass_weights(self)?;
        let (xw, c) = (self.net.cfg.position_input(), self.net.cfg.channels());
        let parts = self.per_group(|op, _, g| {
            op.forward_with(&hw, &x[self.rows(g, xw)], &m[self.rows(g, c)])
        })?;
        let mut out = Vec::with_capacity(x.len() / xw * self.net.cfg.output_dim());
        let mut tapes = Vec::new();
        for (o, tape) in parts {
            out.extend_from_slice(&o);
            tapes.extend(tape);
        }
        Ok((out, tapes))
    }

    fn forward_with(
        &self,
        hw: &HostWeights,
        x: &[f32],
        m: &[f32],
    ) -> candle_core::Result<(Vec<f32>, Option<NetTape>)> {
        let Trunk { kept, hl, lstm } = self.trunk(hw, x, m)?;
        let hl = match &self.drop {
            Some(mask) => hl.iter().zip(mask).map(|(a, b)| a * b).collect(),
            None => hl,
        };
        let n = self.batch * self.time;
        let mut marks = Marks::start();
        let hd_t = cpu_tensor(hl, (n, self.net.cfg.lstm_output()))?;
        let (pred, dec) = self.decode(&hw.dec, hd_t.clone())?;
        marks.mark("fwd dropout, decoder", layers_flop(&hw.dec, n));
        let ow = self.net.cfg.output_dim();
        let out = read(&pred, |pred| {
            let mut out = pred.to_vec();
            for (r, row) in out.chunks_exact_mut(ow).enumerate() {
                self.copy_through(row, r, x, m);
            }
            out
        })?;
        marks.mark("fwd copy-through", 0.0);
        let tape = match (self.record, lstm) {
            (true, Some(lstm)) => Some(NetTape {
                trunk: kept,
                lstm,
                drop: self.drop.clone(),
                hd: hd_t,
                dec,
            }),
            _ => None,
        };
        Ok((out, tape))
    }

    /// The output without dropout, then once per generator with dropout drawn from it (as
    /// [`NetOp::forward`] draws it), the trunk run once for all of them. In the dropout passes
    /// only the rows `rows` picks (all without it) go through the decoder again; the others
    /// keep the output without dropout. Each generator still draws the masks of every row, so
    /// its stream is the one `forward` would consume.
    pub(super) fn forward_passes(
        &self,
        x: &[f32],
        m: &[f32],
        rngs: &mut [DropoutRng],
        rows: Option<&[bool]>,
    ) -> candle_core::Result<Vec<Vec<f32>>> {
        let cfg = &self.net.cfg;
        let hw = self.net.pass_weights(self)?;
        let (xw, c) = (cfg.position_input(), cfg.channels());
        let hl = self
            .per_group(|op, _, g| Ok(op.trunk(&hw, &x[self.rows(g, xw)], &m[self.rows(g, c)])?.hl))?
            .concat();
        let (n, w, ow) = (self.batch * self.time, cfg.lstm_output(), cfg.output_dim());
        let picked = |r: usize| rows.is_none_or(|s| s.get(r).copied().unwrap_or(false));
        let Some(((w0, b0), rest)) = hw.dec.split_first() else {
            return Err(candle_core::Error::Msg(
                "mab: a decoder without layers".into(),
            ));
        };
        // The decoder's first layer is linear in its input, and dropout zeroes a fraction p
        // of it and scales the rest by s = 1/(1 − p): a pass's product is s·(W₀h − W₀h_d),
        // h_d the dropped entries only. So W₀h is made once, and each pass takes out the
        // columns of W₀ of its dropped entries (about p of them) instead of a whole product.
        let d0 = b0.len();
        let z0 = values(&cpu_tensor(hl.clone(), (n, w))?.matmul(&w0.t()?)?)?;
        let w0t = values(&w0.t()?.contiguous()?)?;
        let keep = 1.0 / (1.0 - cfg.dropout);
        // The first layer's output (before bias and activation) for every pass, stacked: the
        // rows without dropout, then each pass's picked rows.
        let rows_picked: Vec<usize> = (0..n).filter(|&r| picked(r)).collect();
        let mut stacked = vec![0f32; (n + rngs.len() * rows_picked.len()) * d0];
        stacked[..n * d0].copy_from_slice(&z0);
        let mut picks = Vec::new();
        for (i, (rng, block)) in rngs
            .iter_mut()
            .zip(stacked[n * d0..].chunks_mut(rows_picked.len().max(1) * d0))
            .enumerate()
        {
            // The masks are drawn in order, pass by pass; the rows of a pass then take out
            // their dropped columns in parallel.
            let drop = rng.dropout_values(n * w, cfg.dropout);
            block
                .par_chunks_mut(d0)
                .zip(rows_picked.par_iter())
                .with_min_len(16)
                .for_each(|(out, &r)| {
                    // At the CPU's vector width (plain multiply and subtract: the same bits
                    // at any width).
                    wide(
                        #[inline(always)]
                        || {
                            out.copy_from_slice(&z0[r * d0..(r + 1) * d0]);
                            for (j, (h, d)) in hl[r * w..(r + 1) * w]
                                .iter()
                                .zip(&drop[r * w..(r + 1) * w])
                                .enumerate()
                            {
                                if *d == 0.0 {
                                    let wj = &w0t[j * d0..(j + 1) * d0];
                                    for (o, wv) in out.iter_mut().zip(wj) {
                                        *o -= h * wv;
                                    }
                                }
                            }
                            for o in out.iter_mut() {
                                *o *= keep;
                            }
                        },
                    )
                });
            picks.extend(rows_picked.iter().map(|&r| (i, r)));
        }
        let total = stacked.len() / d0;
        let first = (!rest.is_empty()).then_some(cfg.activation);
        let h = bias_act(cpu_tensor(stacked, (total, d0))?, b0, first, None)?;
        let (pred, _) = self.decode(rest, h)?;
        read(&pred, |pred| {
            let mut base = pred[..n * ow].to_vec();
            for (r, row) in base.chunks_exact_mut(ow).enumerate() {
                self.copy_through(row, r, x, m);
            }
            let mut outs = vec![base; 1 + rngs.len()];
            for (k, &(i, r)) in picks.iter().enumerate() {
                let row = &mut outs[1 + i][r * ow..(r + 1) * ow];
                row.copy_from_slice(&pred[(n + k) * ow..(n + k + 1) * ow]);
                self.copy_through(row, r, x, m);
            }
            outs
        })
    }

    /// Decoder `layers` (the last one linear) over rows of their input: the last layer's
    /// output, and with a tape every layer's.
    fn decode(
        &self,
        layers: &[(Tensor, Vec<f32>)],
        h: Tensor,
    ) -> candle_core::Result<(Tensor, Vec<Tensor>)> {
        let act = self.net.cfg.activation;
        let mut h = h;
        let mut dec = Vec::new();
        let nd = layers.len();
        for (i, (w, bias)) in layers.iter().enumerate() {
            let a = (i + 1 < nd).then_some(act);
            h = bias_act(h.matmul(&w.t()?)?, bias, a, None)?;
            if self.record {
                dec.push(h.clone());
            }
        }
        Ok((h, dec))
    }

    /// Row `r` of the output: the positions with observed entries copied from the input, then
    /// the raw mixing weights.
    fn copy_through(&self, row: &mut [f32], r: usize, x: &[f32], m: &[f32]) {
        let cfg = &self.net.cfg;
        let (c, xw) = (cfg.channels(), cfg.position_input());
        for j in 0..c {
            let i = r * c + j;
            row[j] = m[i] * x[r * xw + j] + (1.0 - m[i]) * row[j];
        }
    }

    fn trunk(&self, hw: &HostWeights, x: &[f32], m: &[f32]) -> candle_core::Result<Trunk> {
        let cfg = &self.net.cfg;
        let (b, t) = (self.batch, self.time);
        let n = b * t;
        let c = cfg.channels();
        // x holds per row the positions then the stacked fills; the first layer's input is
        // positions, mask, stacked fills.
        let (xw, iw) = (cfg.position_input(), cfg.input_dim());
        let act = cfg.activation;
        let record = self.record;
        let mut marks = Marks::start();
        let nf = n as f64;
        // Rows of one frame go through the per-frame layers once (inference only: the tape
        // keeps every row's activations).
        let shared = match (&self.frames, record) {
            (Some(frames), false) => Some(SharedRows::new(frames, (x, xw), (m, c))?),
            _ => None,
        };
        let enc_rows = shared.as_ref().map_or(n, |s| s.first.len());

        let mut inp = vec![0f32; enc_rows * iw];
        for (u, row) in inp.chunks_exact_mut(iw).enumerate() {
            let r = shared.as_ref().map_or(u, |s| s.first[u]);
            let xr = &x[r * xw..(r + 1) * xw];
            row[..c].copy_from_slice(&xr[..c]);
            row[c..2 * c].copy_from_slice(&m[r * c..(r + 1) * c]);
            row[2 * c..].copy_from_slice(&xr[c..]);
        }
        let inp = cpu_tensor(inp, (enc_rows, iw))?;
        let dim = cfg.model_dim();
        let pe = hw.pe.as_deref();
        // Without a tape the positions go into the last encoder layer's pass; the tape keeps
        // that layer's activations without them (its gradient is read off them).
        let fuse_pe =
            !record && shared.is_none() && hw.enc.last().is_some_and(|(_, bias)| bias.len() == dim);
        let mut h = inp.clone();
        let mut enc = Vec::new();
        let ne = hw.enc.len();
        for (i, (w, bias)) in hw.enc.iter().enumerate() {
            let add = match &pe {
                Some(pe) if fuse_pe && i + 1 == ne => Some(RowAdd::cyclic(pe, t)),
                _ => None,
            };
            h = bias_act(h.matmul(&w.t()?)?, bias, Some(act), add)?;
            if record {
                enc.push(h.clone());
            }
        }
        // With shared frames the attention's input is not made (its products run over the
        // frames, and its residual reads each row's frame and slot).
        let a0 = match (&pe, &shared) {
            (_, Some(_)) => h.clone(),
            (Some(pe), None) if !fuse_pe => {
                let rows = RowAdd::cyclic(pe, t);
                let v = read(&h, |hv| {
                    let mut out = hv.to_vec();
                    out.par_chunks_mut(dim).enumerate().for_each(|(r, o)| {
                        let src = &rows.data[(r % t) * dim..(r % t + 1) * dim];
                        for (o, s) in o.iter_mut().zip(src) {
                            *o += s;
                        }
                    });
                    out
                })?;
                cpu_tensor(v, (n, dim))?
            }
            _ => h.clone(),
        };
        marks.mark("fwd encoder", layers_flop(&hw.enc, enc_rows));

        // Attention: q, k, v as three products, heads folded into the batch.
        let (nh, hd) = (cfg.attention_heads, cfg.head_dim);
        let scale = 1.0 / (hd as f32).sqrt();
        let window = t * dim;
        // (N, D) rows `b·T + t` -> (B·heads, T, d), plus bias, times `sc`; a window at a time.
        // With shared frames the product runs over the frames, and each row adds its slot's
        // share of the positions (`pe_w`).
        let split = |w: &Tensor,
                     bias: &[f32],
                     sc: f32,
                     pe_w: Option<&[f32]>|
         -> candle_core::Result<Vec<f32>> {
            let proj = match &shared {
                Some(_) => h.matmul(&w.t()?)?,
                None => a0.matmul(&w.t()?)?,
            };
            read(&proj, |s| {
                let mut o = vec![0f32; n * dim];
                o.par_chunks_mut(window).enumerate().for_each(|(wi, o)| {
                    for ti in 0..t {
                        let r = wi * t + ti;
                        let src_row = shared.as_ref().map_or(r, |sh| sh.of_row[r]);
                        let row = &s[src_row * dim..(src_row + 1) * dim];
                        for hh in 0..nh {
                            let dst = &mut o[(hh * t + ti) * hd..(hh * t + ti + 1) * hd];
                            let src = &row[hh * hd..(hh + 1) * hd];
                            let bb = &bias[hh * hd..(hh + 1) * hd];
                            match pe_w {
                                Some(pw) => {
                                    let pw = &pw[ti * dim + hh * hd..ti * dim + (hh + 1) * hd];
                                    for (((d, x), p), bv) in dst.iter_mut().zip(src).zip(pw).zip(bb)
                                    {
                                        *d = (x + p + bv) * sc;
                                    }
                                }
                                None => {
                                    for ((d, x), bv) in dst.iter_mut().zip(src).zip(bb) {
                                        *d = (x + bv) * sc;
                                    }
                                }
                            }
                        }
                    }
                });
                o
            })
        };
        let [wq, wk, wv] = &hw.qkv_parts;
        let pe_w = |i: usize| match (&shared, &hw.pe_qkv) {
            (Some(_), Some(p)) => Some(&p[i][..]),
            _ => None,
        };
        let q = split(wq, &hw.qkv_b[..dim], scale, pe_w(0))?;
        let k = split(wk, &hw.qkv_b[dim..2 * dim], 1.0, pe_w(1))?;
        let v = split(wv, &hw.qkv_b[2 * dim..3 * dim], 1.0, pe_w(2))?;
        let square = 2.0 * nf * (dim * dim) as f64;
        let qkv_rows = enc_rows as f64 / nf;
        marks.mark("fwd attention q, k, v", 3.0 * square * qkv_rows);
        let (p, om) = core_forward_rows(&q, &k, &v, (b, nh), t, hd);
        let core = 2.0 * 2.0 * nf * (t * dim) as f64;
        marks.mark("fwd attention scores, softmax, values", core);
        let om = cpu_tensor(om, (n, dim))?;
        let a1 = read(&a0, |a0v| -> candle_core::Result<Tensor> {
            let residual = match &shared {
                // The frame's encoder output, then the slot's position.
                Some(sh) => RowAdd {
                    data: a0v,
                    rows: t,
                    map: Some(&sh.of_row),
                    then: pe,
                },
                None => RowAdd::cyclic(a0v, n),
            };
            bias_act(om.matmul(&hw.out_w.t()?)?, &hw.out_b, None, Some(residual))
        })??;
        marks.mark("fwd attention output", square);

        // BiLSTM: one input projection per direction, then the recurrence.
        let hdim = cfg.lstm_hidden;
        let gx0 = a1.matmul(&hw.w_ih[0].t()?)?;
        let gx1 = a1.matmul(&hw.w_ih[1].t()?)?;
        marks.mark(
            "fwd LSTM input products",
            2.0 * 2.0 * nf * (dim * 4 * hdim) as f64,
        );
        let d = Dims {
            batch: b,
            time: t,
            hidden: hdim,
        };
        let (hl, lstm) = read(&gx0, |g0| {
            read(&gx1, |g1| {
                let proj = |data| Projection {
                    data,
                    stride: 4 * hdim,
                    offset: 0,
                };
                lstm_forward(
                    d,
                    [proj(g0), proj(g1)],
                    [&hw.lstm_bias[0], &hw.lstm_bias[1]],
                    &hw.whh_fwd,
                    record,
                )
            })
        })???;
        drop((gx0, gx1));
        marks.mark(
            "fwd LSTM recurrence",
            2.0 * 2.0 * nf * (hdim * 4 * hdim) as f64,
        );
        Ok(Trunk {
            kept: TrunkKept {
                inp,
                enc,
                a0,
                q,
                k,
                v,
                p,
                om,
                a1,
            },
            hl,
            lstm,
        })
    }

    /// Gradients of the flat weights and, when `inputs`, of `x` and `mask` (training takes
    /// its inputs from data, so their gradients, the first layer's largest product among
    /// them, are skipped there).
    fn backward(
        &self,
        tape: &NetTape,
        x: &[f32],
        m: &[f32],
        dout: &[f32],
        inputs: bool,
    ) -> candle_core::Result<(Option<InputGrads>, Vec<f32>)> {
        let cfg = &self.net.cfg;
        let (b, t) = (self.batch, self.time);
        let n = b * t;
        let c = cfg.channels();
        let dim = cfg.model_dim();
        let act = cfg.activation;
        let hw = self.net.host_weights(true)?;
        let missing = || candle_core::Error::Msg("mab: backward weights not prepared".into());
        let qkv_w = hw.qkv_w.as_ref().ok_or_else(missing)?;
        let whh = hw.whh_bwd.as_ref().ok_or_else(missing)?;
        let mut marks = Marks::start();
        let nf = n as f64;
        // Each weight's gradient and the input's: twice the forward products.
        let twice = |layers: &[(Tensor, Vec<f32>)]| 2.0 * layers_flop(layers, n);
        // Gradients in `params()` order, filled from the back.
        let mut grads: Vec<Vec<f32>> = Vec::new();

        // Decoder (last layer linear).
        let pred = tape
            .dec
            .last()
            .ok_or_else(|| candle_core::Error::Msg("mab: decoder has no layers".into()))?;
        let pred_v = values(pred)?;
        let ow = cfg.output_dim();
        let mut dpred = dout.to_vec();
        for (r, row) in dpred.chunks_exact_mut(ow).enumerate() {
            for j in 0..c {
                row[j] *= 1.0 - m[r * c + j];
            }
        }
        let mut g = cpu_tensor(dpred, (n, ow))?;
        let nd = hw.dec.len();
        let mut dec_grads = Vec::new();
        for i in (0..nd).rev() {
            let (w, bias) = &hw.dec[i];
            let dpre = if i + 1 == nd {
                g
            } else {
                act_grad(&g, &tape.dec[i], act)?
            };
            let input = if i == 0 { &tape.hd } else { &tape.dec[i - 1] };
            let db = col_sum(&dpre, bias.len())?;
            let dw = dpre.t()?.matmul(input)?;
            g = dpre.matmul(w)?;
            dec_grads.push((values(&dw)?, db));
        }
        marks.mark("bwd decoder", twice(&hw.dec));

        // Dropout, then the BiLSTM.
        if let Some(mask) = &tape.drop {
            g = times(&g, mask)?;
        }
        let hdim = cfg.lstm_hidden;
        let d = Dims {
            batch: b,
            time: t,
            hidden: hdim,
        };
        let (dgx, dbias, dwhh) = read(&g, |gv| lstm_backward(d, &tape.lstm, gv, whh))??;
        marks.mark(
            "bwd LSTM recurrence",
            2.0 * 4.0 * nf * (hdim * 4 * hdim) as f64,
        );
        let [dgx0, dgx1] = dgx;
        let dgx0 = cpu_tensor(dgx0, (n, 4 * hdim))?;
        let dgx1 = cpu_tensor(dgx1, (n, 4 * hdim))?;
        let dwih0 = dgx0.t()?.matmul(&tape.trunk.a1)?;
        let dwih1 = dgx1.t()?.matmul(&tape.trunk.a1)?;
        let da1 = (dgx0.matmul(&hw.w_ih[0])? + dgx1.matmul(&hw.w_ih[1])?)?;
        drop((dgx0, dgx1));
        marks.mark(
            "bwd LSTM input products",
            2.0 * 4.0 * nf * (dim * 4 * hdim) as f64,
        );

        // Attention output projection and residual.
        let dwo = da1.t()?.matmul(&tape.trunk.om)?;
        let dbo = col_sum(&da1, dim)?;
        let dom = da1.matmul(&hw.out_w)?;
        marks.mark("bwd attention output", 4.0 * nf * (dim * dim) as f64);
        let (nh, hd) = (cfg.attention_heads, cfg.head_dim);
        let scale = 1.0 / (hd as f32).sqrt();
        // (N, D) rows `b·T + t` -> (B·heads, T, d), a window at a time.
        let d_o = read(&dom, |s| {
            let mut o = vec![0f32; n * dim];
            o.par_chunks_mut(t * dim)
                .zip(s.par_chunks(t * dim))
                .for_each(|(o, s)| {
                    for ti in 0..t {
                        for hh in 0..nh {
                            let dst = (hh * t + ti) * hd;
                            let src = ti * dim + hh * hd;
                            o[dst..dst + hd].copy_from_slice(&s[src..src + hd]);
                        }
                    }
                });
            o
        })?;
        let kept = &tape.trunk;
        let (dq, dk, dv) = core_backward(&d_o, &kept.p, &kept.q, &kept.k, &kept.v, b * nh, t, hd);
        marks.mark(
            "bwd attention scores, softmax, values",
            4.0 * 2.0 * nf * (t * dim) as f64,
        );
        let mut dqkv = vec![0f32; n * 3 * dim];
        dqkv.par_chunks_mut(3 * dim)
            .enumerate()
            .with_min_len(t)
            .for_each(|(r, row)| {
                let (bi, ti) = (r / t, r % t);
                for hh in 0..nh {
                    let src = ((bi * nh + hh) * t + ti) * hd;
                    for e in 0..hd {
                        let j = hh * hd + e;
                        row[j] = dq[src + e] * scale;
                        row[dim + j] = dk[src + e];
                        row[2 * dim + j] = dv[src + e];
                    }
                }
            });
        drop((dq, dk, dv));
        let dqkv = cpu_tensor(dqkv, (n, 3 * dim))?;
        let dbqkv = col_sum(&dqkv, 3 * dim)?;
        let dwqkv = values(&dqkv.t()?.matmul(&tape.trunk.a0)?)?;
        let da0 = (&da1 + dqkv.matmul(qkv_w)?)?;
        drop(da1);
        marks.mark("bwd attention q, k, v", 3.0 * 4.0 * nf * (dim * dim) as f64);

        // Encoder; positions are constants.
        let mut g = da0;
        let ne = hw.enc.len();
        let mut enc_grads = Vec::new();
        for i in (0..ne).rev() {
            let (w, bias) = &hw.enc[i];
            let dpre = act_grad(&g, &tape.trunk.enc[i], act)?;
            let input = if i == 0 {
                &tape.trunk.inp
            } else {
                &tape.trunk.enc[i - 1]
            };
            let db = col_sum(&dpre, bias.len())?;
            let dw = dpre.t()?.matmul(input)?;
            if i > 0 || inputs {
                g = dpre.matmul(w)?;
            }
            enc_grads.push((values(&dw)?, db));
        }
        let first = hw
            .enc
            .first()
            .map_or(0.0, |(w, _)| 2.0 * nf * w.elem_count() as f64);
        marks.mark(
            "bwd encoder",
            twice(&hw.enc) - if inputs { 0.0 } else { first },
        );
        let dinputs = if inputs {
            let dinp = values(&g)?;
            let (xw, iw) = (cfg.position_input(), cfg.input_dim());
            let mut dx = vec![0f32; n * xw];
            let mut dm = vec![0f32; n * c];
            for r in 0..n {
                for j in 0..c {
                    let (i, o) = (r * c + j, r * ow + j);
                    dx[r * xw + j] = dinp[r * iw + j] + m[i] * dout[o];
                    dm[i] = dinp[r * iw + c + j] + dout[o] * (x[r * xw + j] - pred_v[o]);
                }
                dx[r * xw + c..(r + 1) * xw].copy_from_slice(&dinp[r * iw + 2 * c..(r + 1) * iw]);
            }
            Some((dx, dm))
        } else {
            None
        };

        // Flatten in `params()` order.
        for (dw, db) in enc_grads.into_iter().rev() {
            grads.push(dw);
            grads.push(db);
        }
        let dd = dim * dim;
        for part in 0..3 {
            grads.push(dwqkv[part * dd..(part + 1) * dd].to_vec());
            grads.push(dbqkv[part * dim..(part + 1) * dim].to_vec());
        }
        grads.push(values(&dwo)?);
        grads.push(dbo);
        let [db0, db1] = dbias;
        for (dir, (dwih, db)) in [(dwih0, db0), (dwih1, db1)].into_iter().enumerate() {
            grads.push(values(&dwih)?);
            grads.push(values(&dwhh.get(dir)?)?);
            grads.push(db.clone());
            grads.push(db);
        }
        for (dw, db) in dec_grads.into_iter().rev() {
            grads.push(dw);
            grads.push(db);
        }
        let flat = grads.concat();
        marks.mark("bwd input gradients, gather", 0.0);
        Ok((dinputs, flat))
    }
}

impl CustomOp3 for NetOp {
    fn name(&self) -> &'static str {
        "mab-network"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        _s3: &CpuStorage,
        _l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s1, l1, "mab: the positions")?;
        let m = contiguous(s2, l2, "mab: the mask")?;
        let c = self.net.cfg.channels();
        let rows = self.batch * self.time;
        if x.len() != rows * self.net.cfg.position_input() || m.len() != rows * c {
            return Err(candle_core::Error::Msg(format!(
                "mab: {} positions and {} mask values for {} windows × {} frames × {c}",
                x.len(),
                m.len(),
                self.batch,
                self.time
            )));
        }
        // The whole pass runs on one of rayon's workers: its joins and parallel loops then
        // start from inside the pool instead of each waking a worker from outside (dozens of
        // thread hand-overs per call, which cost most at one thread).
        let (out, tapes) = rayon::scope(|_| self.forward(x, m))?;
        if self.record {
            self.saved.keep(tapes);
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((self.batch, self.time, self.net.cfg.output_dim())),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        mask: &Tensor,
        flat: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let tapes = self.saved.recorded()?;
        let (xv, mv, gv) = (values(x)?, values(mask)?, values(grad_res)?);
        let cfg = &self.net.cfg;
        let (xw, c, ow) = (cfg.position_input(), cfg.channels(), cfg.output_dim());
        let inputs = x.track_op() || mask.track_op();
        let parts = rayon::scope(|_| {
            self.per_group(|op, i, g| {
                let tape = tapes.get(i).ok_or_else(|| {
                    candle_core::Error::Msg("mab: a group without its tape".into())
                })?;
                op.backward(
                    tape,
                    &xv[self.rows(g, xw)],
                    &mv[self.rows(g, c)],
                    &gv[self.rows(g, ow)],
                    inputs,
                )
            })
        })?;
        let (mut dx, mut dm, mut dw) = (Vec::new(), Vec::new(), Vec::new());
        for (dinputs, gw) in parts {
            if let Some((gx, gm)) = dinputs {
                dx.extend_from_slice(&gx);
                dm.extend_from_slice(&gm);
            }
            if dw.is_empty() {
                dw = gw;
            } else {
                for (a, b) in dw.iter_mut().zip(&gw) {
                    *a += b;
                }
            }
        }
        if dw.len() != flat.elem_count() {
            return Err(candle_core::Error::Msg(format!(
                "mab: {} weight gradients for {} weights",
                dw.len(),
                flat.elem_count()
            )));
        }
        let (dx, dm) = if inputs {
            (
                Some(cpu_tensor(dx, x.shape().clone())?),
                Some(cpu_tensor(dm, mask.shape().clone())?),
            )
        } else {
            (None, None)
        };
        Ok((dx, dm, Some(cpu_tensor(dw, flat.elem_count())?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::init_varmap;

    fn values_of(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max)
    }

    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits())
    }

    /// Inference runs a batch as groups of windows ([`NetOp::groups`], at two threads or
    /// more): the result must be the reference network's, and each window's output, bit for
    /// bit, the one it gets on its own (one window, one group, 64 rows per product).
    #[test]
    fn grouped_inference_is_each_window_alone() {
        let cfg = Config {
            stacked: 1,
            ..Config::default()
        };
        let (_vm, net) = init_varmap(&cfg, 3).unwrap();
        let net = net.detached();
        let (b, t) = (9, 64);
        let mut rng = DropoutRng::new(5);
        let (xw, c) = (cfg.position_input(), cfg.channels());
        let x: Vec<f32> = (0..b * t * xw)
            .map(|_| 2.0 * rng.next_f32() - 1.0)
            .collect();
        let m: Vec<f32> = (0..b * t * c)
            .map(|_| (rng.next_f32() < 0.7) as u8 as f32)
            .collect();
        let xt = Tensor::from_slice(&x, (b, t, xw), &Device::Cpu).unwrap();
        let mt = Tensor::from_slice(&m, (b, t, c), &Device::Cpu).unwrap();
        let groups = NetOp::new(&net, b, t, None, false).groups();
        assert_eq!(groups.iter().map(|g| g.len()).sum::<usize>(), b);
        if rayon::current_num_threads() > 1 {
            assert!(groups.len() > 1);
        }
        let all = values_of(&net.forward(&xt, &mt, None).unwrap());
        let reference = values_of(&net.forward_reference(&xt, &mt, None).unwrap());
        let worst = largest_difference(&all, &reference);
        assert!(worst < 1e-5, "grouped output off the reference by {worst}");
        let ow = cfg.output_dim();
        for w in 0..b {
            let one = values_of(
                &net.forward(
                    &xt.narrow(0, w, 1).unwrap(),
                    &mt.narrow(0, w, 1).unwrap(),
                    None,
                )
                .unwrap(),
            );
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&all[w * t * ow..(w + 1) * t * ow]),
                bits(&one),
                "window {w}"
            );
        }
        // One thread runs the batch as one group: the same bits again.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let single = pool.install(|| {
            assert_eq!(NetOp::new(&net, b, t, None, false).groups().len(), 1);
            values_of(&net.forward(&xt, &mt, None).unwrap())
        });
        assert!(
            same_bits(&all, &single),
            "one thread and several give different bits"
        );
        // The dropout passes share the grouped trunk: pass 0 is the plain output.
        let mut rngs = [DropoutRng::new(9)];
        let passes = net.forward_passes(&xt, &mt, &mut rngs, None, None).unwrap();
        assert_eq!(values_of(&passes[0]), all);
        // Overlapping windows (frames shared between rows, `with_frames`): the same bits at
        // one thread and at several, and the grouped output near the plain one.
        let starts = [0, 48, 96, 144, 192, 240, 288, 336, 350];
        let frames: Vec<usize> = starts.iter().flat_map(|&s| s..s + t).collect();
        let clip: Vec<f32> = (0..(350 + t) * (xw + c))
            .map(|_| 2.0 * rng.next_f32() - 1.0)
            .collect();
        let (xs, ms): (Vec<f32>, Vec<f32>) = (
            frames
                .iter()
                .flat_map(|&f| clip[f * (xw + c)..f * (xw + c) + xw].to_vec())
                .collect(),
            frames
                .iter()
                .flat_map(|&f| {
                    clip[f * (xw + c) + xw..(f + 1) * (xw + c)]
                        .iter()
                        .map(|v| (*v > -0.4) as u8 as f32)
                })
                .collect(),
        );
        let xt = Tensor::from_slice(&xs, (b, t, xw), &Device::Cpu).unwrap();
        let mt = Tensor::from_slice(&ms, (b, t, c), &Device::Cpu).unwrap();
        let shared = values_of(&net.forward_frames(&xt, &mt, &frames).unwrap());
        let one = pool.install(|| values_of(&net.forward_frames(&xt, &mt, &frames).unwrap()));
        assert!(
            same_bits(&shared, &one),
            "shared frames: one thread and several give different bits"
        );
        let plain = values_of(&net.forward(&xt, &mt, None).unwrap());
        let worst = largest_difference(&plain, &shared);
        assert!(
            worst < 1e-5,
            "shared frames off the plain output by {worst}"
        );
    }
}
