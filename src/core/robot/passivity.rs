//! Passivity of the variable impedance: the energy tank that lets a learned stiffness vary
//! only on energy the controller has dissipated, and the monitor that measures, for any
//! controller, the energy its variable part injects and the Kronander-Billard margin.
//!
//! **The split.** A variable stiffness is `K_p = k_min I + K_var`, `K_var` positive
//! semidefinite (`k_min` the policy's lower bound, [`super::ImpedancePolicy::stiffness_floor_n_per_m`]).
//! In the error coordinates `x~ = x - x_r` the constant part `k_min` is a passive spring;
//! the damping force `-K_v xd` (on the arm's velocity, not the error's) removes
//! `x~'^T K_v xd` from them, `x~' = xd - xd_r`; the variable part is a force
//! `w = K_var (x_r - x)` whose power into the arm is `P_var = w^T x~'`
//! (docs/method.md#passivity-and-the-energy-tank).
//! A stiffness that rises while the spring is stretched makes `int P_var dt` grow: energy
//! the person feels as the robot pushing back harder than it was pushed.
//!
//! **The tank** (Ferraguti, Secchi and Fantuzzi, "A tank-based approach to impedance control
//! with variable stiffness", ICRA 2013), as a decorator of any [`ImpedancePolicy`], the way
//! the limiter wraps any controller ([`EnergyTank`]): the tank holds energy `T`; it fills with
//! the power the damping removes, `max(0, x~'^T K_v xd)`, up to its capacity (their `sigma`
//! switch); it pays `P_var`; and it scales `K_var` by `gamma`, which falls from 1 to 0 as `T`
//! nears its floor (their `gamma` is a switch; here a smoothstep over a band, rising no
//! faster than [`TANK_SCALE_RISE_PER_S`], so the stiffness moves smoothly unless one tick's
//! cost exceeds the reserve), never letting `T` go below the floor in one tick. So, tick by
//! tick and exactly in the controller's own accounting, the variable part has injected no
//! more than the tank's initial energy plus what it was filled with: `tank_budget_j`.
//!
//! **The monitor** ([`PassivityMonitor`]) watches any controller's output (a constant
//! stiffness has no variable part, and it reports none): the variable
//! part's energy `energy_injected_j = int P_var dt`, the tank's lowest level, and the
//! sufficient condition of Kronander and Billard ("Stability considerations for variable
//! impedance control", IEEE T-RO 2016): for `M x'' + D x' + K x = 0` the origin is stable if
//! some `alpha > 0` has `D - alpha M > 0` and `K' + alpha D' - 2 alpha K < 0`. With `M` the
//! task-space inertia `Lambda = (J_v M(q)^-1 J_v^T)^-1`, the margin at an instant is
//! `sup over alpha in (0, alpha_D) of 2 alpha - lambda_max(K^-1 (K' + alpha D'))` (1/s), with
//! `alpha_D = lambda_min(Lambda^-1 D)`; in 1-D with a constant damping it is
//! `2 d/m - k'/k`, the issue's `k'/k < 2 alpha < 2 d/m`. It is an instantaneous reading (the
//! theorem asks for one `alpha` for all time, and `Lambda` changes with the pose); a
//! negative margin is not instability, only the loss of that certificate.

use nalgebra::{DMatrix, Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::control::{ControlOutput, Impedance, ImpedancePolicy};
use super::dynamics::{Workspace, cholesky_in_place, cholesky_solve_in_place};
use super::model::Chain;

/// The tank's floor as a share of its capacity: the reserve it never spends (Ferraguti et
/// al. keep `T > epsilon > 0`; their `epsilon` is a choice too).
pub const TANK_FLOOR_SHARE: f64 = 0.01;
/// The band above the floor over which `K_var` is cut smoothly, as a share of the capacity.
pub const TANK_CUT_BAND_SHARE: f64 = 0.1;

/// How fast `gamma` may rise, per second (falling is never limited): franka_ros's stiffness
/// filter rate (0.005 per 1 ms tick, [`super::control::FRANKA_STIFFNESS_FILTER_PER_MS`]), so
/// a refilled tank brings `K_var` back no faster than the learned stiffness itself moves.
/// Without it the smoothstep followed the level up within a few ticks after a cut, and the
/// stiffness's jump back cost the Kronander-Billard margin 20-75 /s in the randomised runs.
pub const TANK_SCALE_RISE_PER_S: f64 = 5.0;

/// An energy tank's settings, J.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TankParams {
    /// The most the tank holds (Ferraguti et al.'s upper bound): the largest energy the
    /// variable part can ever release at once.
    pub capacity_j: f64,
    /// The level at the start, `<= capacity_j`.
    pub initial_j: f64,
    /// The reserve never spent.
    pub floor_j: f64,
    /// The band above the floor over which `K_var` is cut smoothly to zero.
    pub cut_band_j: f64,
}

impl TankParams {
    /// A tank that starts full, with [`TANK_FLOOR_SHARE`] and [`TANK_CUT_BAND_SHARE`].
    pub fn full(capacity_j: f64) -> Self {
        Self {
            capacity_j,
            initial_j: capacity_j,
            floor_j: TANK_FLOOR_SHARE * capacity_j,
            cut_band_j: TANK_CUT_BAND_SHARE * capacity_j,
        }
    }

    /// Why these settings are not a tank, if they are not: every value finite,
    /// `0 <= floor < initial <= capacity`, a positive band that ends within the capacity.
    pub fn check(&self) -> Result<(), String> {
        let values = [
            ("capacity_j", self.capacity_j),
            ("initial_j", self.initial_j),
            ("floor_j", self.floor_j),
            ("cut_band_j", self.cut_band_j),
        ];
        if let Some((name, v)) = values.iter().find(|(_, v)| !v.is_finite()) {
            return Err(format!("energy tank: {name} = {v} is not a finite number"));
        }
        if !(self.floor_j >= 0.0
            && self.floor_j < self.initial_j
            && self.initial_j <= self.capacity_j)
        {
            return Err(format!(
                "energy tank: needs 0 <= floor_j ({}) < initial_j ({}) <= capacity_j ({})",
                self.floor_j, self.initial_j, self.capacity_j
            ));
        }
        if self.cut_band_j <= 0.0 || self.floor_j + self.cut_band_j > self.capacity_j {
            return Err(format!(
                "energy tank: cut_band_j ({}) must be positive and end within the capacity \
                 (floor_j + cut_band_j <= capacity_j {})",
                self.cut_band_j, self.capacity_j
            ));
        }
        Ok(())
    }
}

/// An energy tank's state after a tick, J (and the scale it put on `K_var`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct TankReading {
    /// The energy in the tank.
    pub level_j: f64,
    /// The initial energy plus all the energy stored since: what the variable part may
    /// ever have injected.
    pub budget_j: f64,
    /// What the variable part has injected so far, `int gamma P_var dt` (net).
    pub injected_j: f64,
    /// `gamma` of this tick, in `[0, 1]`: the share of `K_var` applied.
    pub scale: f64,
}

/// The power the variable part `K_var` puts into the arm in the error coordinates (module
/// docs), W: `P_var = (K_var (x_r - x))^T x~'`, `x~' = xd - xd_r` the error velocity.
pub fn variable_power_w(
    k_var: &Matrix3<f64>,
    x_r: &Vector3<f64>,
    x: &Vector3<f64>,
    error_velocity: &Vector3<f64>,
) -> f64 {
    (k_var * (x_r - x)).dot(error_velocity)
}

/// The power the damping force `-K_v xd` removes from the error coordinates, W:
/// `max(0, x~'^T K_v xd)` (it acts on `xd`, not on `x~'`: nothing while the arm stands and
/// the reference moves on).
pub fn damping_removal_w(
    damping: &Matrix3<f64>,
    error_velocity: &Vector3<f64>,
    xd: &Vector3<f64>,
) -> f64 {
    error_velocity.dot(&(damping * xd)).max(0.0)
}

/// The reference's velocity from its successive positions, one control period apart
/// (zero at the first tick and after a reset).
#[derive(Debug, Clone, Copy, Default)]
struct ReferenceVelocity {
    last: Option<Vector3<f64>>,
}

impl ReferenceVelocity {
    fn next(&mut self, x_r: &Vector3<f64>, dt_s: f64) -> Vector3<f64> {
        let velocity = self
            .last
            .map_or_else(Vector3::zeros, |last| (x_r - last) / dt_s);
        self.last = Some(*x_r);
        velocity
    }
}

/// An [`ImpedancePolicy`] whose stiffness above `k_min` is paid from an energy tank (module
/// docs). The damping is the inner policy's. Allocation-free.
pub struct EnergyTank<P> {
    inner: P,
    params: TankParams,
    floor_n_per_m: f64,
    dt_s: f64,
    reference_velocity: ReferenceVelocity,
    reading: TankReading,
}

impl<P: ImpedancePolicy> EnergyTank<P> {
    /// Wraps `inner`, whose stiffness is `k_min I + K_var` with `k_min = floor_n_per_m`, for a
    /// controller ticking every `dt_s`. Errors name the bad setting.
    pub fn new(
        inner: P,
        params: TankParams,
        floor_n_per_m: f64,
        dt_s: f64,
    ) -> Result<Self, String> {
        params.check()?;
        if !(floor_n_per_m.is_finite() && floor_n_per_m >= 0.0) {
            return Err(format!("energy tank: stiffness floor {floor_n_per_m} N/m"));
        }
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(format!("energy tank: control period {dt_s} s"));
        }
        Ok(Self {
            inner,
            params,
            floor_n_per_m,
            dt_s,
            reference_velocity: ReferenceVelocity::default(),
            reading: TankReading {
                level_j: params.initial_j,
                budget_j: params.initial_j,
                injected_j: 0.0,
                scale: 1.0,
            },
        })
    }

    /// `gamma` for the level `level_j` when the variable part asks for `power_w`: the
    /// smoothstep over the band above the floor, risen from the last tick's by at most
    /// [`TANK_SCALE_RISE_PER_S`], and never more than the level above the floor can pay for
    /// this tick.
    fn scale(&self, level_j: f64, power_w: f64) -> f64 {
        let TankParams {
            floor_j,
            cut_band_j,
            ..
        } = self.params;
        let u = ((level_j - floor_j) / cut_band_j).clamp(0.0, 1.0);
        let smooth =
            (u * u * (3.0 - 2.0 * u)).min(self.reading.scale + TANK_SCALE_RISE_PER_S * self.dt_s);
        let cost = power_w * self.dt_s;
        if cost > 0.0 {
            smooth.min(((level_j - floor_j) / cost).max(0.0))
        } else {
            smooth
        }
    }
}

impl<P: ImpedancePolicy> ImpedancePolicy for EnergyTank<P> {
    fn impedance(
        &mut self,
        x_r: &Vector3<f64>,
        x: &Vector3<f64>,
        xd: &Vector3<f64>,
        f_e: &Vector3<f64>,
    ) -> Impedance {
        let asked = self.inner.impedance(x_r, x, xd, f_e);
        let error_velocity = xd - self.reference_velocity.next(x_r, self.dt_s);
        let k_min = Matrix3::identity() * self.floor_n_per_m;
        let k_var = asked.stiffness_n_per_m - k_min;
        // A non-finite input (the limiter stops the arm on one) must not poison the level.
        let finite_or_zero = |p: f64| if p.is_finite() { p } else { 0.0 };
        let power_w = finite_or_zero(variable_power_w(&k_var, x_r, x, &error_velocity));
        // Only what the damping removes fills the tank.
        let dissipated_w = finite_or_zero(damping_removal_w(
            &asked.damping_n_s_per_m,
            &error_velocity,
            xd,
        ));
        let r = &mut self.reading;
        // Fill first (up to the capacity), then pay.
        let stored = (dissipated_w * self.dt_s).min((self.params.capacity_j - r.level_j).max(0.0));
        r.level_j += stored;
        r.budget_j += stored;
        let scale = self.scale(self.reading.level_j, power_w);
        let r = &mut self.reading;
        let paid = scale * power_w * self.dt_s;
        r.injected_j += paid;
        // Energy the variable part gives back beyond the capacity is not kept.
        r.level_j = (r.level_j - paid).min(self.params.capacity_j);
        r.scale = scale;
        Impedance {
            stiffness_n_per_m: k_min + k_var * scale,
            damping_n_s_per_m: asked.damping_n_s_per_m,
        }
    }
    fn reset(&mut self) {
        self.reference_velocity = ReferenceVelocity::default();
        self.inner.reset();
    }
    fn stiffness_floor_n_per_m(&self) -> Option<f64> {
        Some(self.floor_n_per_m)
    }
    fn tank(&self) -> Option<TankReading> {
        Some(self.reading)
    }
}

/// Control ticks between two Kronander-Billard readings (10 ms at 1 kHz, the recordings'
/// rate): the margin needs the task-space inertia (a mass matrix and its factorisation),
/// and `K'` over a window is steadier than over one tick.
pub const KB_EVERY_TICKS: u32 = 10;

/// What the monitor has seen since its last reset.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct PassivityReading {
    /// Whether the controller has a variable part (else the other fields stay 0 / `None`).
    pub variable: bool,
    /// `int P_var dt` (J, net), from the controller's output (with a tank, the tank's own
    /// count of the same power).
    pub energy_injected_j: f64,
    /// The largest value the running `int P_var dt` reached (J).
    pub energy_injected_peak_j: f64,
    /// The tank's latest state and its lowest level, if there is a tank.
    pub tank: Option<TankReading>,
    pub tank_energy_min_j: Option<f64>,
    /// The Kronander-Billard margin: the latest and the worst reading (1/s), `None` before
    /// the first.
    pub kb_margin_per_s: Option<f64>,
    pub kb_margin_min_per_s: Option<f64>,
    /// Time with a negative margin, s.
    pub kb_violation_s: f64,
}

impl PassivityReading {
    /// The injected energy, J, if the controller has a variable part.
    pub fn injected_j(&self) -> Option<f64> {
        self.variable.then_some(self.energy_injected_j)
    }
}

/// The last Kronander-Billard sample's stiffness and damping.
#[derive(Debug, Clone, Copy)]
struct GainSample {
    stiffness: Matrix3<f64>,
    damping: Matrix3<f64>,
    ticks_ago: u32,
}

/// The passivity monitor of any controller (module docs). Feed it every tick's output
/// with [`Self::observe`]. Allocation-free after construction.
#[derive(Debug, Clone)]
pub struct PassivityMonitor {
    ws: Workspace,
    jac: DMatrix<f64>,
    mass: DMatrix<f64>,
    column: Vec<f64>,
    reference_velocity: ReferenceVelocity,
    last_gains: Option<GainSample>,
    reading: PassivityReading,
}

impl PassivityMonitor {
    pub fn new(chain: &Chain) -> Self {
        let n = chain.dof();
        Self {
            ws: chain.workspace(),
            jac: DMatrix::zeros(6, n),
            mass: DMatrix::zeros(n, n),
            column: vec![0.0; n],
            reference_velocity: ReferenceVelocity::default(),
            last_gains: None,
            reading: PassivityReading::default(),
        }
    }

    /// Forgets everything: a new controller, a new run.
    pub fn reset(&mut self) {
        self.reference_velocity = ReferenceVelocity::default();
        self.last_gains = None;
        self.reading = PassivityReading::default();
    }

    pub fn reading(&self) -> &PassivityReading {
        &self.reading
    }

    /// One tick of the controller: its output `out` at joint positions `q`, period `dt_s`.
    pub fn observe(&mut self, chain: &Chain, q: &[f64], out: &ControlOutput, dt_s: f64) {
        let (Some(floor), Some(stiffness), Some(damping), Some(x_r)) = (
            out.stiffness_floor_n_per_m,
            out.stiffness_n_per_m,
            out.damping_n_s_per_m,
            out.reference_m,
        ) else {
            self.reference_velocity = ReferenceVelocity::default();
            return;
        };
        let error_velocity = out.tip_velocity_m_per_s - self.reference_velocity.next(&x_r, dt_s);
        let k_var = stiffness - Matrix3::identity() * floor;
        let power_w = variable_power_w(&k_var, &x_r, &out.tip_m, &error_velocity);
        let r = &mut self.reading;
        r.variable = true;
        r.energy_injected_j += power_w * dt_s;
        r.energy_injected_peak_j = r.energy_injected_peak_j.max(r.energy_injected_j);
        if let Some(tank) = out.tank {
            r.tank = Some(tank);
            r.tank_energy_min_j = Some(
                r.tank_energy_min_j
                    .map_or(tank.level_j, |m| m.min(tank.level_j)),
            );
        }
        match &mut self.last_gains {
            Some(last) if last.ticks_ago + 1 < KB_EVERY_TICKS => last.ticks_ago += 1,
            _ => self.sample_kb(chain, q, &stiffness, &damping, dt_s),
        }
    }

    /// A Kronander-Billard reading against the last sample's gains.
    fn sample_kb(
        &mut self,
        chain: &Chain,
        q: &[f64],
        stiffness: &Matrix3<f64>,
        damping: &Matrix3<f64>,
        dt_s: f64,
    ) {
        let previous = self.last_gains.replace(GainSample {
            stiffness: *stiffness,
            damping: *damping,
            ticks_ago: 0,
        });
        let Some(previous) = previous else {
            return;
        };
        let Some(inertia_inv) = self.task_inertia_inverse(chain, q) else {
            return;
        };
        let window_s = f64::from(previous.ticks_ago + 1) * dt_s;
        let stiffness_rate = (stiffness - previous.stiffness) / window_s;
        let damping_rate = (damping - previous.damping) / window_s;
        let Some(margin) = kb_margin(
            &inertia_inv,
            stiffness,
            damping,
            &stiffness_rate,
            &damping_rate,
        ) else {
            return;
        };
        let r = &mut self.reading;
        r.kb_margin_per_s = Some(margin);
        r.kb_margin_min_per_s = Some(r.kb_margin_min_per_s.map_or(margin, |m| m.min(margin)));
        if margin < 0.0 {
            r.kb_violation_s += window_s;
        }
    }

    /// `Lambda^-1 = J_v M(q)^-1 J_v^T`; `None` if `M` is not positive definite.
    fn task_inertia_inverse(&mut self, chain: &Chain, q: &[f64]) -> Option<Matrix3<f64>> {
        chain.jacobian(q, &mut self.ws, &mut self.jac);
        chain.mass_matrix_after_kinematics(&mut self.ws, &mut self.mass);
        cholesky_in_place(&mut self.mass).ok()?;
        let mut inverse = Matrix3::zeros();
        for b in 0..3 {
            for (i, c) in self.column.iter_mut().enumerate() {
                *c = self.jac[(b, i)];
            }
            cholesky_solve_in_place(&self.mass, &mut self.column);
            for a in 0..3 {
                inverse[(a, b)] = (0..self.column.len())
                    .map(|i| self.jac[(a, i)] * self.column[i])
                    .sum();
            }
        }
        Some((inverse + inverse.transpose()) * 0.5)
    }
}

/// Golden-section steps of the search for the best `alpha` (the margin is concave in
/// `alpha`: `2 alpha` minus the largest eigenvalue of a matrix affine in it); 24 steps
/// shrink the interval to `1e-5` of `alpha_D`.
const KB_ALPHA_SEARCH_STEPS: u32 = 24;

/// The Kronander-Billard margin (module docs), 1/s: the supremum over `alpha` in
/// `(0, alpha_D)` of `2 alpha - lambda_max(K^-1 (K' + alpha D'))`, with
/// `alpha_D = lambda_min(Lambda^-1 D)`. `None` if `K` or `D` is not positive definite.
pub fn kb_margin(
    inertia_inv: &Matrix3<f64>,
    stiffness: &Matrix3<f64>,
    damping: &Matrix3<f64>,
    stiffness_rate: &Matrix3<f64>,
    damping_rate: &Matrix3<f64>,
) -> Option<f64> {
    // The eigenvalues of Lambda^-1 D are those of L^T Lambda^-1 L, D = L L^T.
    let damping_factor = damping.cholesky()?.l();
    let decay = (damping_factor.transpose() * inertia_inv * damping_factor).symmetric_eigenvalues();
    let alpha_max = decay.min();
    if alpha_max.is_nan() || alpha_max <= 0.0 {
        return None;
    }
    // Those of K^-1 R are those of L^-1 R L^-T, K = L L^T.
    let inverse_factor = stiffness.cholesky()?.l().try_inverse()?;
    let margin = |alpha: f64| {
        let rate = stiffness_rate + damping_rate * alpha;
        let symmetric = (rate + rate.transpose()) * 0.5;
        2.0 * alpha
            - (inverse_factor * symmetric * inverse_factor.transpose())
                .symmetric_eigenvalues()
                .max()
    };
    let ratio = (5f64.sqrt() - 1.0) / 2.0;
    let (mut lo, mut hi) = (0.0, alpha_max);
    let (mut a, mut b) = (hi - ratio * (hi - lo), lo + ratio * (hi - lo));
    let (mut fa, mut fb) = (margin(a), margin(b));
    for _ in 0..KB_ALPHA_SEARCH_STEPS {
        if fa < fb {
            lo = a;
            (a, fa) = (b, fb);
            b = lo + ratio * (hi - lo);
            fb = margin(b);
        } else {
            hi = b;
            (b, fb) = (a, fa);
            a = hi - ratio * (hi - lo);
            fa = margin(a);
        }
    }
    Some(
        [fa, fb, margin(lo), margin(hi)]
            .into_iter()
            .fold(f64::NEG_INFINITY, f64::max),
    )
}

#[cfg(test)]
mod tests;
