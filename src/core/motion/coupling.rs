//! The affine coupling layer of `G` (eq. 6-10), written once for every engine that runs it.
//!
//! One layer reads the coordinates `z^a` and writes `z^b`:
//!
//! ```text
//! z^b <- z^b * exp(s(z^a)) + t(z^a),   s(z) = c phi(z)^T W_s,   t(z) = c zeta(z)^T W_t
//! ```
//!
//! with the random Fourier features `phi_i(z) = cos(a_i^T z + b_i)` (eq. 7-8), the swish
//! features `zeta_{i,c}(z) = sigmoid(g_i^T z) z_c` (eq. 9-10) and `c = sqrt(2 / m)`.
//!
//! Here are the features ([`feature_1d`], [`Coupling::feature`]), the one evaluator of `s`
//! and `t` ([`Coupling::st`], which the exact flow and the training tape share; the tape
//! records the features through a [`FeatureSink`]), their Jacobian ([`Coupling::st_jacobian`],
//! for `dG/dx` and the inference tables), the coupling step and its inverse ([`couple`],
//! [`uncouple`], [`Coupling::step`]), and for 2-D the tangent form the reference SDS-EF's
//! engine uses ([`coupling_forward`] / [`coupling_backward`], [`solve_with_tangents`]). Every function is generic over the
//! [`Elementary`] functions it runs on (the std library's, or the branch-free [`FastMath`]
//! that vectorises; its kernels [`sin_cos_fast`] and [`exp_fast`] are generic over the
//! [`Arithmetic`], [`Rounded`] or [`Fused`]), and inlined, so the engines cost what their
//! hand-written copies did.
//! The reverse mode of the training ([`super::train`]'s tape) is here too: the adjoints of
//! the step ([`Coupling::step_backward`]) and of `s, t` with respect to `z^a` and the
//! weights ([`Coupling::st_backward`], from the features the tape recorded). The candle
//! graph of [`super::train::reference`] stays apart: it is the independent oracle of the
//! tests (the reference SDS-EF's gradient is checked against finite differences).

/// One affine coupling layer: which coordinates it reads (`a`) and writes (`b`), its fixed
/// random features and the offsets of its trained weights in the flow's `theta`.
#[derive(Debug, Clone, PartialEq)]
pub struct Coupling {
    pub a_off: usize,
    pub a_len: usize,
    pub b_off: usize,
    pub b_len: usize,
    /// RFF frequencies `a_i`, row-major `m x a_len`.
    pub freq: Vec<f64>,
    /// RFF phases `b_i`, `m`.
    pub phase: Vec<f64>,
    /// Swish gate directions `g_i`, row-major `m x a_len`.
    pub gate: Vec<f64>,
    /// Offset of `W_s` (`m x b_len`, row-major) in `theta`.
    pub ws_off: usize,
    /// Offset of `W_t` (`(a_len * m) x b_len`, row `c * m + i`) in `theta`.
    pub wt_off: usize,
}

/// The logistic sigmoid.
#[inline]
pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The elementary functions a layer is evaluated with.
pub trait Elementary {
    /// `(sin x, cos x)`.
    fn sin_cos(x: f64) -> (f64, f64);
    /// `cos x`.
    fn cos(x: f64) -> f64;
    /// `e^x`.
    fn exp(x: f64) -> f64;
    /// `1 / (1 + e^{-x})`.
    #[inline(always)]
    fn sigmoid(x: f64) -> f64 {
        1.0 / (1.0 + Self::exp(-x))
    }
}

/// The std library's functions (the flow and its tables).
#[derive(Debug, Clone, Copy)]
pub struct StdMath;

impl Elementary for StdMath {
    #[inline(always)]
    fn sin_cos(x: f64) -> (f64, f64) {
        x.sin_cos()
    }
    #[inline(always)]
    fn cos(x: f64) -> f64 {
        x.cos()
    }
    #[inline(always)]
    fn exp(x: f64) -> f64 {
        x.exp()
    }
}

/// [`sin_cos_fast`] and [`exp_fast`] with [`Fused`] arithmetic: branch-free, so loops over
/// them vectorise (the training tape; the reference SDS-EF's engine calls the kernels with
/// [`Rounded`] arithmetic).
#[derive(Debug, Clone, Copy)]
pub struct FastMath;

impl Elementary for FastMath {
    #[inline(always)]
    fn sin_cos(x: f64) -> (f64, f64) {
        sin_cos_fast::<Fused>(x)
    }
    #[inline(always)]
    fn cos(x: f64) -> f64 {
        sin_cos_fast::<Fused>(x).1
    }
    #[inline(always)]
    fn exp(x: f64) -> f64 {
        exp_fast::<Fused>(x)
    }
}

/// Feature `i` of a layer with a one-dimensional `a` half at `z`, from its frequency,
/// phase and gate: `(sin, cos)` of `freq z + phase` and `sigmoid(gate z)`.
#[inline(always)]
pub fn feature_1d<E: Elementary>(freq: f64, phase: f64, gate: f64, z: f64) -> (f64, f64, f64) {
    let (sin, cos) = E::sin_cos(freq * z + phase);
    (sin, cos, E::sigmoid(gate * z))
}

/// The partial sums of a layer's features (feature `i` adds into lane `i % FEATURE_BLOCK`),
/// and the features per block of the layers of more than two dimensions, each evaluated
/// before it is summed, so that the evaluation vectorises.
const FEATURE_BLOCK: usize = 8;

/// Features per chunk in the 2-D case of [`Coupling::st`] (a multiple of
/// `FEATURE_BLOCK`, so feature `i` of a chunk adds into lane `i % FEATURE_BLOCK` whatever
/// the chunk's start).
const FEATURE_CHUNK: usize = 64;

/// The features `start..start + arg.len()` from their arguments: `cos(arg)`, `sin(arg)` (0
/// unless the sink needs it) and `sigmoid(gate_arg)`, evaluated in one loop (which vectorises
/// with [`FastMath`]) into the sink's slots, or into `scratch` where the sink keeps nothing;
/// returns `[cos, sin, sigmoid]`.
#[inline(always)]
fn feature_functions<'a, E: Elementary, F: FeatureSink, const N: usize>(
    sink: &'a mut F,
    scratch: &'a mut [[f64; N]; 3],
    start: usize,
    arg: &[f64],
    gate_arg: &[f64],
) -> [&'a mut [f64]; 3] {
    let n = arg.len();
    let [cos, sin, sigmoid] = sink.slots(start, n).unwrap_or_else(|| {
        let [c, s, g] = scratch;
        [&mut c[..n], &mut s[..n], &mut g[..n]]
    });
    let (gate_arg, sin_n, cos_n, sigmoid_n) = (
        &gate_arg[..n],
        &mut sin[..n],
        &mut cos[..n],
        &mut sigmoid[..n],
    );
    for j in 0..n {
        (sin_n[j], cos_n[j]) = if F::SIN {
            E::sin_cos(arg[j])
        } else {
            (0.0, E::cos(arg[j]))
        };
        sigmoid_n[j] = E::sigmoid(gate_arg[j]);
    }
    [cos, sin, sigmoid]
}

/// Adds `values[i]` into `lanes[i % FEATURE_BLOCK]`, a block at a time.
#[inline(always)]
fn add_into_lanes(lanes: &mut [f64; FEATURE_BLOCK], values: &[f64]) {
    let blocks = values.chunks_exact(FEATURE_BLOCK);
    let rest = blocks.remainder();
    for block in blocks {
        for (lane, v) in lanes.iter_mut().zip(block) {
            *lane += v;
        }
    }
    for (lane, v) in lanes.iter_mut().zip(rest) {
        *lane += v;
    }
}

/// The sum of a block's partial sums in one fixed order (a tree of pairs), so that every
/// build adds the same numbers the same way.
#[inline(always)]
fn lane_sum(lanes: &[f64; FEATURE_BLOCK]) -> f64 {
    const { assert!(FEATURE_BLOCK == 8, "the tree below adds eight lanes") };
    let quad: [f64; 4] = std::array::from_fn(|j| lanes[j] + lanes[j + 4]);
    (quad[0] + quad[2]) + (quad[1] + quad[3])
}

/// Where [`Coupling::st`] puts each feature it evaluates: nowhere (`()`), or the training
/// tape. `SIN`: the sink needs the sines too.
pub trait FeatureSink {
    const SIN: bool;
    /// The sink's slots for features `start..start + n`, `[cos, sin, sigmoid]` (`n` each),
    /// which [`Coupling::st`] evaluates the features into: `cos(a_i^T z + b_i)`, its sine
    /// (0 unless `SIN`), `sigmoid(g_i^T z)`. `None`: the sink keeps nothing, and the
    /// features go to scratch space.
    fn slots(&mut self, start: usize, n: usize) -> Option<[&mut [f64]; 3]>;
}

impl FeatureSink for () {
    const SIN: bool = false;
    #[inline(always)]
    fn slots(&mut self, _: usize, _: usize) -> Option<[&mut [f64]; 3]> {
        None
    }
}

/// `z^b e^s + t`, the coupling step of one coordinate (`e_s = e^s`).
#[inline(always)]
pub fn couple(zb: f64, e_s: f64, t: f64) -> f64 {
    zb * e_s + t
}

/// `(z^b - t) e^{-s}`, the inverse of [`couple`].
#[inline(always)]
pub fn uncouple(zb: f64, s: f64, t: f64) -> f64 {
    (zb - t) * (-s).exp()
}

impl Coupling {
    /// Number of entries of `W_s`.
    pub fn ws_len(&self) -> usize {
        self.phase.len() * self.b_len
    }
    /// Number of entries of `W_t`.
    pub fn wt_len(&self) -> usize {
        self.phase.len() * self.a_len * self.b_len
    }

    /// Feature normaliser `c = sqrt(2 / m)` of eq. (8) and (10).
    #[inline]
    pub fn feature_scale(&self) -> f64 {
        (2.0 / self.phase.len() as f64).sqrt()
    }

    /// This layer's `W_s` and `W_t` in `theta`.
    #[inline(always)]
    pub fn weights<'a>(&self, theta: &'a [f64]) -> (&'a [f64], &'a [f64]) {
        let m = self.phase.len();
        (
            &theta[self.ws_off..self.ws_off + m * self.b_len],
            &theta[self.wt_off..self.wt_off + m * self.a_len * self.b_len],
        )
    }

    /// The arguments of feature `i` at `za` (any `a_len`): `a_i^T z + b_i` and `g_i^T z`.
    #[inline(always)]
    fn feature_arguments(&self, i: usize, za: &[f64]) -> (f64, f64) {
        let al = self.a_len;
        let mut arg = self.phase[i];
        let mut garg = 0.0;
        for (q, &zq) in za[..al].iter().enumerate() {
            arg += self.freq[i * al + q] * zq;
            garg += self.gate[i * al + q] * zq;
        }
        (arg, garg)
    }

    /// Feature `i` at `za` (any `a_len`): `(sin, cos)` of `a_i^T z + b_i` and
    /// `sigmoid(g_i^T z)`; the sine is 0 unless `with_sin`.
    #[inline(always)]
    pub fn feature<E: Elementary>(&self, i: usize, za: &[f64], with_sin: bool) -> (f64, f64, f64) {
        let (arg, garg) = self.feature_arguments(i, za);
        let (sin, cos) = if with_sin {
            E::sin_cos(arg)
        } else {
            (0.0, E::cos(arg))
        };
        (sin, cos, E::sigmoid(garg))
    }

    /// `s(z^a)` and `t(z^a)` (exact sums) written to `s`, `t` (`b_len` each), every feature
    /// handed to `sink` on the way: the one evaluator of eq. (7-10).
    #[inline(always)]
    pub fn st<E: Elementary, F: FeatureSink>(
        &self,
        theta: &[f64],
        za: &[f64],
        s: &mut [f64],
        t: &mut [f64],
        sink: &mut F,
    ) {
        let m = self.phase.len();
        let (al, bl) = (self.a_len, self.b_len);
        let (ws, wt) = self.weights(theta);
        let c = self.feature_scale();
        s[..bl].fill(0.0);
        t[..bl].fill(0.0);
        if al == 1 && bl == 1 {
            // The 2-D case, `c` outside the sums, in chunks of up to `FEATURE_CHUNK`
            // features: the chunk's arguments, then their functions (loops of a length
            // known only at run time, which the compiler vectorises whole, with
            // [`FastMath`]), then the products added lane by lane into `FEATURE_BLOCK`
            // partial sums, feature `i` into lane `i % FEATURE_BLOCK` (independent chains
            // of additions, not one running sum), which [`lane_sum`] adds up at the end.
            let z = za[0];
            let (mut ss, mut tt) = ([0.0; FEATURE_BLOCK], [0.0; FEATURE_BLOCK]);
            let mut start = 0;
            while start < m {
                let n = FEATURE_CHUNK.min(m - start);
                let range = start..start + n;
                let (freq, phase, gate) = (
                    &self.freq[range.clone()],
                    &self.phase[range.clone()],
                    &self.gate[range.clone()],
                );
                let (mut arg, mut gate_arg) = ([0.0; FEATURE_CHUNK], [0.0; FEATURE_CHUNK]);
                for j in 0..n {
                    arg[j] = freq[j] * z + phase[j];
                    gate_arg[j] = gate[j] * z;
                }
                let mut scratch = [[0.0; FEATURE_CHUNK]; 3];
                let [cos, _, sg] = feature_functions::<E, F, FEATURE_CHUNK>(
                    sink,
                    &mut scratch,
                    start,
                    &arg[..n],
                    &gate_arg[..n],
                );
                let (ws, wt) = (&ws[range.clone()], &wt[range]);
                let mut product = [0.0; FEATURE_CHUNK];
                for j in 0..n {
                    product[j] = cos[j] * ws[j];
                }
                add_into_lanes(&mut ss, &product[..n]);
                for j in 0..n {
                    product[j] = sg[j] * wt[j];
                }
                add_into_lanes(&mut tt, &product[..n]);
                start += n;
            }
            s[0] = c * lane_sum(&ss);
            t[0] = c * lane_sum(&tt) * z;
            return;
        }
        // In blocks too: a block's arguments (those of [`Coupling::feature`]), their
        // functions, then the sums into `s` and `t` feature by feature.
        let mut start = 0;
        while start < m {
            let n = FEATURE_BLOCK.min(m - start);
            let (mut arg, mut gate_arg) = ([0.0; FEATURE_BLOCK], [0.0; FEATURE_BLOCK]);
            for j in 0..n {
                (arg[j], gate_arg[j]) = self.feature_arguments(start + j, za);
            }
            let mut scratch = [[0.0; FEATURE_BLOCK]; 3];
            let [cos, _, sg] = feature_functions::<E, F, FEATURE_BLOCK>(
                sink,
                &mut scratch,
                start,
                &arg[..n],
                &gate_arg[..n],
            );
            for j in 0..n {
                let i = start + j;
                for b in 0..bl {
                    s[b] += c * cos[j] * ws[i * bl + b];
                }
                for q in 0..al {
                    let zeta = c * sg[j] * za[q];
                    for b in 0..bl {
                        t[b] += zeta * wt[(q * m + i) * bl + b];
                    }
                }
            }
            start += n;
        }
    }

    /// `ds/dz^a` and `dt/dz^a` at `za` (exact), row-major `b_len x a_len`.
    pub fn st_jacobian(&self, theta: &[f64], za: &[f64], ds: &mut [f64], dt: &mut [f64]) {
        let m = self.phase.len();
        let (al, bl) = (self.a_len, self.b_len);
        let (ws, wt) = self.weights(theta);
        ds[..al * bl].fill(0.0);
        dt[..al * bl].fill(0.0);
        let c = self.feature_scale();
        for i in 0..m {
            let (sn, _, sg) = self.feature::<StdMath>(i, za, true);
            let dsg = sg * (1.0 - sg);
            for j in 0..bl {
                for q in 0..al {
                    ds[j * al + q] -= c * sn * self.freq[i * al + q] * ws[i * bl + j];
                }
            }
            for (cc, &zc) in za[..al].iter().enumerate() {
                let row = (cc * m + i) * bl;
                for j in 0..bl {
                    let w = c * wt[row + j];
                    for q in 0..al {
                        let dzeta =
                            dsg * self.gate[i * al + q] * zc + if q == cc { sg } else { 0.0 };
                        dt[j * al + q] += w * dzeta;
                    }
                }
            }
        }
    }

    /// The coupling step on the point `z` (in place) given `s`, `t` at its `a` half:
    /// [`couple`] forward, [`uncouple`] if `inverse`.
    #[inline(always)]
    pub fn step(&self, z: &mut [f64], s: &[f64], t: &[f64], inverse: bool) {
        for j in 0..self.b_len {
            let zb = &mut z[self.b_off + j];
            *zb = if inverse {
                uncouple(*zb, s[j], t[j])
            } else {
                couple(*zb, s[j].exp(), t[j])
            };
        }
    }

    /// The adjoint of [`Coupling::step`] from the input point `zin`, the output `zout` and
    /// `s`: `gz` holds dL/d(output) on entry and, in its `b` half, dL/d(input) on exit
    /// (the `a` half passes through; [`Coupling::st_backward`] adds its share); writes
    /// dL/ds and dL/dt (`b_len` each).
    #[inline(always)]
    #[expect(
        clippy::too_many_arguments,
        reason = "the layer's inputs, its recorded features and the gradients it adds to are separate slices"
    )]
    pub fn step_backward(
        &self,
        zin: &[f64],
        zout: &[f64],
        s: &[f64],
        gz: &mut [f64],
        gs: &mut [f64],
        gt: &mut [f64],
        inverse: bool,
    ) {
        for j in 0..self.b_len {
            let g = gz[self.b_off + j];
            if inverse {
                // z' = (z - t) e^{-s}
                let e = (-s[j]).exp();
                gs[j] = -g * zout[self.b_off + j];
                gt[j] = -g * e;
                gz[self.b_off + j] = g * e;
            } else {
                // z' = z e^{s} + t
                let e = s[j].exp();
                gs[j] = g * zin[self.b_off + j] * e;
                gt[j] = g;
                gz[self.b_off + j] = g * e;
            }
        }
    }

    /// The adjoint of [`Coupling::st`] at `za` from the features it recorded (`cos`, `sin`,
    /// `sigmoid`, `m` each) and dL/ds, dL/dt (`gs`, `gt`): adds dL/dW_s and dL/dW_t to
    /// `grad` (indexed like `theta`) and dL/dz^a to `gza` (`a_len`).
    #[inline(always)]
    #[expect(
        clippy::too_many_arguments,
        reason = "the layer's inputs, its recorded features and the gradients it adds to are separate slices"
    )]
    pub fn st_backward(
        &self,
        theta: &[f64],
        za: &[f64],
        [cs, sn, sg]: [&[f64]; 3],
        gs: &[f64],
        gt: &[f64],
        grad: &mut [f64],
        gza: &mut [f64],
    ) {
        let m = self.phase.len();
        let (al, bl) = (self.a_len, self.b_len);
        let c = self.feature_scale();
        let (ws_off, wt_off) = (self.ws_off, self.wt_off);
        if al == 1 && bl == 1 {
            let z0 = za[0];
            let (gs0, gt0) = (gs[0], gt[0]);
            let (ws, wt) = self.weights(theta);
            let (head, tail) = grad.split_at_mut(wt_off);
            let (gws, gwt) = (&mut head[ws_off..ws_off + m], &mut tail[..m]);
            let (cs, sn, sg) = (&cs[..m], &sn[..m], &sg[..m]);
            let (freq, gate) = (&self.freq[..m], &self.gate[..m]);
            // The two weight gradients, feature by feature (a loop the compiler vectorises).
            for i in 0..m {
                gws[i] += c * cs[i] * gs0;
                gwt[i] += c * sg[i] * z0 * gt0;
            }
            // dL/dz^a in chunks: each feature's share, then the shares added into
            // `FEATURE_BLOCK` partial sums, feature `i` into lane `i % FEATURE_BLOCK`
            // (independent chains of additions, as in [`Coupling::st`]), which [`lane_sum`]
            // adds up.
            let mut lanes = [0.0; FEATURE_BLOCK];
            let mut start = 0;
            while start < m {
                let n = FEATURE_CHUNK.min(m - start);
                let range = start..start + n;
                let (sn, sg) = (&sn[range.clone()], &sg[range.clone()]);
                let (freq, gate) = (&freq[range.clone()], &gate[range.clone()]);
                let (ws, wt) = (&ws[range.clone()], &wt[range]);
                let mut share = [0.0; FEATURE_CHUNK];
                for j in 0..n {
                    let g = sg[j];
                    share[j] = -sn[j] * freq[j] * ws[j] * gs0
                        + wt[j] * gt0 * (g * (1.0 - g) * gate[j] * z0 + g);
                }
                add_into_lanes(&mut lanes, &share[..n]);
                start += n;
            }
            gza[0] = c * lane_sum(&lanes);
            return;
        }
        for i in 0..m {
            let mut gsi = 0.0;
            for j in 0..bl {
                grad[ws_off + i * bl + j] += c * cs[i] * gs[j];
                gsi += gs[j] * theta[ws_off + i * bl + j];
            }
            let g = sg[i];
            let dg = g * (1.0 - g);
            let mut gate_dot = 0.0; // sum_cc gti_cc * za_cc
            let mut gti = [0.0; super::model::MAX_DIM];
            for cc in 0..al {
                let row = wt_off + (cc * m + i) * bl;
                for j in 0..bl {
                    grad[row + j] += c * g * za[cc] * gt[j];
                    gti[cc] += gt[j] * theta[row + j];
                }
                gate_dot += gti[cc] * za[cc];
            }
            for q in 0..al {
                gza[q] += c
                    * (-sn[i] * self.freq[i * al + q] * gsi
                        + dg * self.gate[i * al + q] * gate_dot
                        + g * gti[q]);
            }
        }
    }
}

/// Per-layer record of one sample's tangent-form forward pass, for the backward pass (2-D:
/// one `a` and one `b` coordinate per layer).
#[derive(Debug, Clone, Copy, Default)]
pub struct LayerRec {
    pub za: f64,
    pub zb: f64,
    /// `a` and `b` components of the two tangents entering the layer.
    pub ua: [f64; 2],
    pub ub: [f64; 2],
    /// `e^s`, `s'`, `s''`, `t'`, `t''` (derivatives with respect to `z^a`).
    pub e: f64,
    pub sp: f64,
    pub spp: f64,
    pub tp: f64,
    pub tpp: f64,
}

/// One 2-D coupling layer's forward step on the point `z` and its two tangents `u`
/// (`u[e]` is `dz/dx_e`): `z^b <- z^b e^s + t(z^a)` ([`couple`]), the tangents by the chain
/// rule, with `e = e^s`, `sp = s'`, `tp = t'` at `z^a`. [`coupling_backward`] is its adjoint.
#[inline(always)]
pub fn coupling_forward(
    z: &mut [f64; 2],
    u: &mut [[f64; 2]; 2],
    p: usize,
    q: usize,
    [e, sp, t, tp]: [f64; 4],
) {
    let coef = z[q] * e * sp + tp;
    for ue in u.iter_mut() {
        ue[q] = ue[q] * e + coef * ue[p];
    }
    z[q] = couple(z[q], e, t);
}

/// `J^-1 v` for the 2-D flow Jacobian `J` whose columns are the tangents `u`
/// (`J[r][e] = u[e][r]`).
#[inline(always)]
pub fn solve_with_tangents(u: &[[f64; 2]; 2], v: [f64; 2]) -> [f64; 2] {
    let (j00, j10, j01, j11) = (u[0][0], u[0][1], u[1][0], u[1][1]);
    let det = j00 * j11 - j01 * j10;
    [
        (j11 * v[0] - j01 * v[1]) / det,
        (j00 * v[1] - j10 * v[0]) / det,
    ]
}

/// `J^-T v` for the same `J` as [`solve_with_tangents`] (the backward pass's adjoint).
#[inline(always)]
pub fn solve_transposed_with_tangents(u: &[[f64; 2]; 2], v: [f64; 2]) -> [f64; 2] {
    let (j00, j10, j01, j11) = (u[0][0], u[0][1], u[1][0], u[1][1]);
    let det = j00 * j11 - j01 * j10;
    [
        (j11 * v[0] - j10 * v[1]) / det,
        (j00 * v[1] - j01 * v[0]) / det,
    ]
}

/// One 2-D coupling layer's reverse step (`z^b <- z^b e^s + t`, tangents `u^b <- u^b e^s +
/// (z^b e^s s' + t') u^a`), shared by both velocity engines: from the adjoints `gz`, `gu` of
/// the layer's output point and tangents, those of its input (in place); returns the
/// adjoints of `s, s', t, t'`.
#[inline(always)]
pub fn coupling_backward(
    r: &LayerRec,
    p: usize,
    q: usize,
    gz: &mut [f64; 2],
    gu: &mut [[f64; 2]; 2],
) -> [f64; 4] {
    let coef = r.zb * r.e * r.sp + r.tp;
    let gzb = gz[q];
    let (mut pp, mut qq) = (0.0, 0.0);
    for (e, gue) in gu.iter().enumerate() {
        pp += gue[q] * r.ua[e];
        qq += gue[q] * r.ub[e];
    }
    let gs = r.e * (gzb * r.zb + qq + pp * r.zb * r.sp);
    let gt = gzb;
    let gsp = pp * r.zb * r.e;
    let gtp = pp;
    gz[q] = gzb * r.e + pp * r.e * r.sp;
    gz[p] += gs * r.sp + gt * r.tp + gsp * r.spp + gtp * r.tpp;
    for ue in gu.iter_mut() {
        let gb = ue[q];
        ue[q] = gb * r.e;
        ue[p] += gb * coef;
    }
    [gs, gsp, gt, gtp]
}

/// How [`sin_cos_fast`] and [`exp_fast`] multiply and add.
pub trait Arithmetic {
    /// `a b + c`.
    fn mul_add(a: f64, b: f64, c: f64) -> f64;
    /// `c[0] + c[1] z + ... + c[5] z^5`.
    fn poly_6(c: &[f64; 6], z: f64) -> f64;
    /// `c[0] + c[1] r + ... + c[12] r^12`.
    fn poly_13(c: &[f64; 13], r: f64) -> f64;
}

/// Every product rounded before it is added, polynomials by Horner's rule: the arithmetic of
/// the reference SDS-EF's engine ([`super::reference_ef`]), whose measured figures rest on
/// it, on any x86-64 build.
#[derive(Debug, Clone, Copy)]
pub struct Rounded;

impl Arithmetic for Rounded {
    #[inline(always)]
    fn mul_add(a: f64, b: f64, c: f64) -> f64 {
        a * b + c
    }
    #[inline(always)]
    fn poly_6(c: &[f64; 6], z: f64) -> f64 {
        c[0] + z * (c[1] + z * (c[2] + z * (c[3] + z * (c[4] + z * c[5]))))
    }
    #[inline(always)]
    fn poly_13(c: &[f64; 13], r: f64) -> f64 {
        let mut p = c[12];
        for &ck in c[..12].iter().rev() {
            p = p * r + ck;
        }
        p
    }
}

/// Fused multiply-adds (one rounding each), polynomials by Estrin's scheme (powers of the
/// argument times independent pairs, so the chain of dependent operations is three long for
/// six coefficients, not five, and four for thirteen, not twelve): the training tape's
/// ([`FastMath`]), on the AVX2 build with FMA where the CPU has them (README, "Measured").
/// Every build gives the same bits; where the CPU has no FMA instruction `f64::mul_add` is a
/// library call, correct but slow.
#[derive(Debug, Clone, Copy)]
pub struct Fused;

impl Arithmetic for Fused {
    #[inline(always)]
    fn mul_add(a: f64, b: f64, c: f64) -> f64 {
        a.mul_add(b, c)
    }
    #[inline(always)]
    fn poly_6(c: &[f64; 6], z: f64) -> f64 {
        let z2 = z * z;
        z2.mul_add(
            z2.mul_add(c[5].mul_add(z, c[4]), c[3].mul_add(z, c[2])),
            c[1].mul_add(z, c[0]),
        )
    }
    #[inline(always)]
    fn poly_13(c: &[f64; 13], r: f64) -> f64 {
        let (r2, r4) = (r * r, r * r * (r * r));
        let pair = |k: usize| c[k + 1].mul_add(r, c[k]);
        let low = r4.mul_add(pair(6).mul_add(r2, pair(4)), pair(2).mul_add(r2, pair(0)));
        let high = r4.mul_add(c[12], pair(10).mul_add(r2, pair(8)));
        (r4 * r4).mul_add(high, low)
    }
}

/// `(sin x, cos x)` without branches (so loops over it vectorise): Cody-Waite reduction by
/// `pi/2` with a three-part constant (exact products for `|x| < 2^20`), fdlibm's kernel
/// polynomials on `[-pi/4, pi/4]`, quadrant by bit operations. Within a few ulp of
/// `f64::sin_cos` for the feature arguments here (`|x|` below about 1e5; tested).
#[inline(always)]
#[expect(
    clippy::excessive_precision,
    reason = "fdlibm's constants, as published"
)]
pub fn sin_cos_fast<A: Arithmetic>(x: f64) -> (f64, f64) {
    // 1.5 * 2^52: adding it rounds to an integer, whose low bits the mantissa then holds.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    const PIO2_1: f64 = 1.570_796_326_734_125_614_17;
    const PIO2_2: f64 = 6.077_100_506_303_965_976_6e-11;
    const PIO2_2T: f64 = 2.022_266_248_795_950_631_54e-21;
    const S: [f64; 6] = [
        -1.666_666_666_666_663_243_48e-1,
        8.333_333_333_322_489_461_24e-3,
        -1.984_126_982_985_794_931_34e-4,
        2.755_731_370_707_006_767_89e-6,
        -2.505_076_025_340_686_341_95e-8,
        1.589_690_995_211_550_102_21e-10,
    ];
    const C: [f64; 6] = [
        4.166_666_666_666_660_190_37e-2,
        -1.388_888_888_887_410_957_49e-3,
        2.480_158_728_947_672_941_78e-5,
        -2.755_731_435_139_066_330_35e-7,
        2.087_572_321_298_174_827_90e-9,
        -1.135_964_755_778_819_482_65e-11,
    ];
    let kf = A::mul_add(x, std::f64::consts::FRAC_2_PI, MAGIC);
    let q = kf.to_bits();
    let k = kf - MAGIC;
    let r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_2T;
    let z = r * r;
    let sin = A::mul_add(r * z, A::poly_6(&S, z), r);
    let cos = A::mul_add(z * z, A::poly_6(&C, z), A::mul_add(-0.5, z, 1.0));
    // Quadrant q mod 4: (s, c), (c, -s), (-s, -c), (-c, s).
    let swap = 0u64.wrapping_sub(q & 1);
    let (sb, cb) = (sin.to_bits(), cos.to_bits());
    let out_s = (sb & !swap) | (cb & swap);
    let out_c = (cb & !swap) | (sb & swap);
    (
        f64::from_bits(out_s ^ ((q & 2) << 62)),
        f64::from_bits(out_c ^ ((q.wrapping_add(1) & 2) << 62)),
    )
}

/// `1 / k!` for `k = 0..=12`, the Taylor coefficients of [`exp_fast`].
const INV_FACTORIAL: [f64; 13] = [
    1.0,
    1.0,
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
];

/// `e^x` without branches, `x` clamped to `[-700, 700]`: reduction by `ln 2` (two-part
/// constant), degree-12 Taylor polynomial on `|r| <= ln(2) / 2`, scaling by building
/// `2^n`. Within a few ulp of `f64::exp` (tested).
#[inline(always)]
#[expect(
    clippy::excessive_precision,
    reason = "fdlibm's constants, as published"
)]
#[expect(
    clippy::manual_clamp,
    reason = "max / min rather than clamp: a NaN argument gives e^-700, not NaN, as always"
)]
pub fn exp_fast<A: Arithmetic>(x: f64) -> f64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
    let x = x.max(-700.0).min(700.0);
    let nf = A::mul_add(x, std::f64::consts::LOG2_E, MAGIC);
    let n = nf - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = A::poly_13(&INV_FACTORIAL, r);
    // The low 12 bits of nf's mantissa are n mod 4096; n + 1023 lies in [1, 2046].
    let scale = f64::from_bits((nf.to_bits().wrapping_add(1023) & 0x7ff) << 52);
    p * scale
}

/// Whether the AVX2 builds of the reference SDS-EF's kernels may run here.
pub(super) fn have_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the AVX2 builds of the training tape's kernels (with fused multiply-adds) may run
/// here.
pub(super) fn have_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Both arithmetics' kernels: worst error against the std library's.
    fn worst_errors<A: Arithmetic>() -> (f64, f64) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let ulp = |a: f64, b: f64| (a - b).abs() / b.abs().max(f64::MIN_POSITIVE) / f64::EPSILON;
        let (mut worst_sc, mut worst_e) = (0.0f64, 0.0f64);
        for k in 0..200_000 {
            let x = if k % 2 == 0 {
                rng.random_range(-60.0..60.0)
            } else {
                rng.random_range(-1e5..1e5)
            };
            let (s, c) = sin_cos_fast::<A>(x);
            let (s0, c0) = x.sin_cos();
            worst_sc = worst_sc.max((s - s0).abs()).max((c - c0).abs());
            let y = rng.random_range(-700.0..700.0);
            worst_e = worst_e.max(ulp(exp_fast::<A>(y), y.exp()));
        }
        assert_eq!(exp_fast::<A>(0.0), 1.0);
        assert_eq!(sin_cos_fast::<A>(0.0), (0.0, 1.0));
        assert!(exp_fast::<A>(-1e4) > 0.0 && exp_fast::<A>(1e4).is_finite());
        (worst_sc, worst_e)
    }

    #[test]
    fn fast_sin_cos_and_exp_agree_with_std() {
        for (name, (worst_sc, worst_e)) in [
            ("rounded", worst_errors::<Rounded>()),
            ("fused", worst_errors::<Fused>()),
        ] {
            assert!(
                worst_sc < 4.0 * f64::EPSILON,
                "{name}: sin/cos error {worst_sc:e}"
            );
            assert!(worst_e < 8.0, "{name}: exp error {worst_e} ulp");
        }
    }

    /// [`Rounded`] is, bit for bit, the arithmetic the reference SDS-EF's engine was measured
    /// with: a hash of the bits of 60 000 values against the one the kernels gave before
    /// [`Fused`] was added (commit 0054a7d).
    #[test]
    fn the_rounded_kernels_give_the_bits_they_always_gave() {
        let mut h: u64 = 0;
        for k in 0..20_000u64 {
            let x = (k as f64 - 10_000.0) * 0.0123;
            let (s, c) = sin_cos_fast::<Rounded>(x);
            let e = exp_fast::<Rounded>(x * 0.05);
            for b in [s.to_bits(), c.to_bits(), e.to_bits()] {
                h = (h.rotate_left(7) ^ b).wrapping_mul(0x9e37_79b9_7f4a_7c15);
            }
        }
        assert_eq!(h, 0x1909_43d7_f4c0_51fd);
    }
}
