//! The human force sources: keyboard, mouse drag, a scripted virtual human and the replay
//! of a recording ([`replay`]). Each one writes [`HumanIntent`] and nothing else, so the
//! robot plugin never knows which source pushed.
//!
//! Per physics step, in [`SimSystems::ReadInput`]: [`HumanInputSystems::Reset`] zeroes
//! the intent, [`HumanInputSystems::Sources`] add their forces to the channel they drive (in a fixed
//! order: keyboard, mouse, virtual human, replay),
//! [`HumanInputSystems::Clip`] clips each channel to [`HumanIntent::MAX_FORCE_N`] and
//! counts the clips. Per frame: the pointer ray, the channel toggle (Tab), the keyboard
//! hand's speed (`+`/`-`), grabbing with the left mouse button, and the force arrows.
//!
//! Keyboard axes (robot base frame, z up): Right/Left arrow = +/-y, Up/Down arrow = +/-x,
//! PageUp/PageDown = +/-z; the keys move the keyboard's hand ([`KeyboardHand`]).

use bevy::gizmos::config::GizmoConfigStore;
use bevy::prelude::*;

use super::palette;
use bevy::window::PrimaryWindow;

use impedance_lfd_core::phase_reference::{PhaseGate, PhaseReference};
use impedance_lfd_core::recording::TaskScene;

use super::frame::{
    base_from_world, base_vector_from_world, world_from_base, world_vector_from_base,
};
use super::state::{
    EndEffectorState, ForceSource, HumanChannel, HumanIntent, PointerRay, SceneLayout, UiCapture,
};
use super::{FrameSystems, SimSystems};

pub mod replay;

pub use replay::{Replay, ReplayFrame, replay_frame, toggle_replay};

/// The order of the human inputs inside [`SimSystems::ReadInput`].
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum HumanInputSystems {
    /// The intent is zeroed for the new step.
    Reset,
    /// Every source adds its force.
    Sources,
    /// Each channel is clipped to [`HumanIntent::MAX_FORCE_N`].
    Clip,
}

/// The keyboard's hand (robosuite's keyboard teleop moves a target, not a force): held
/// keys move a hand point at `speed_m_per_s`, and the hand holds the grip through the
/// mouse's critically damped spring ([`MouseSpring`], [`spring_force`]), so a held key
/// gives a steady motion at that speed, never a runaway. The hand starts where the end
/// effector is, keeps at most [`KeyboardHand::MAX_LEAD_M`] ahead of it, and after the
/// keys are released holds still for [`KeyboardHand::HOLD_AFTER_RELEASE_S`] (the spring
/// settles the arm there) and then lets go.
#[derive(Resource, Debug, Clone)]
pub struct KeyboardHand {
    pub speed_m_per_s: f32,
    /// The hand point while it holds the grip, world frame.
    pub target: Option<Vec3>,
    /// Time since the last key was released, s.
    pub released_for_s: f32,
}

impl Default for KeyboardHand {
    fn default() -> Self {
        Self {
            speed_m_per_s: 0.1,
            target: None,
            released_for_s: 0.0,
        }
    }
}

impl KeyboardHand {
    /// Slowest and fastest speed reachable with `+`/`-`, m/s.
    pub const RANGE_M_PER_S: (f32, f32) = (0.01, 0.5);
    /// The hand's farthest lead over the grip, m (a spring of 300 N/m pulls 30 N there).
    pub const MAX_LEAD_M: f32 = 0.1;
    /// How long the hand holds still after the keys are released, s.
    pub const HOLD_AFTER_RELEASE_S: f32 = 0.5;

    /// One physics step of `dt_s` with the keys' direction `direction` (world frame, unit
    /// or zero) and the end effector at `position`: moves, holds or lets go of the hand.
    pub fn step(&mut self, direction: Vec3, position: Vec3, dt_s: f32) {
        if direction != Vec3::ZERO {
            let hand = self.target.unwrap_or(position) + direction * self.speed_m_per_s * dt_s;
            let lead = hand - position;
            self.target = Some(position + lead.clamp_length_max(Self::MAX_LEAD_M));
            self.released_for_s = 0.0;
        } else if self.target.is_some() {
            self.released_for_s += dt_s;
            if self.released_for_s > Self::HOLD_AFTER_RELEASE_S {
                self.target = None;
            }
        }
    }
}

/// The unit direction (world frame) of the pressed keys, or zero if none (or if opposite
/// keys cancel). Base frame axes: Right/Left arrow = +/-y, Up/Down arrow = +/-x,
/// PageUp/PageDown = +/-z (up/down).
pub fn keyboard_direction(keys: &ButtonInput<KeyCode>) -> Vec3 {
    let axis = |plus: KeyCode, minus: KeyCode| {
        keys.pressed(plus) as i32 as f64 - keys.pressed(minus) as i32 as f64
    };
    let base = [
        axis(KeyCode::ArrowUp, KeyCode::ArrowDown),
        axis(KeyCode::ArrowRight, KeyCode::ArrowLeft),
        axis(KeyCode::PageUp, KeyCode::PageDown),
    ];
    world_vector_from_base(base).normalize_or_zero()
}

/// The mouse spring's parameters: a critically damped spring between the grabbed point
/// and the drag target.
#[derive(Resource, Debug, Clone)]
pub struct MouseSpring {
    /// Spring stiffness, N/m.
    pub stiffness_n_per_m: f32,
    /// Effective mass at the grabbed point, kg, which sets the critical damping.
    pub effective_mass_kg: f32,
    /// A press within this distance of the end effector (from the pointer ray) grabs it, m.
    pub grab_radius_m: f32,
}

impl Default for MouseSpring {
    /// MuJoCo's default of k = 100 per unit mass, on an effective end-effector mass of
    /// 3 kg: 300 N/m, so a 10 cm drag pulls with 30 N.
    fn default() -> Self {
        Self {
            stiffness_n_per_m: 300.0,
            effective_mass_kg: 3.0,
            grab_radius_m: 0.08,
        }
    }
}

/// The critically damped spring of a mouse perturbation (MuJoCo's,
/// docs/method.md#mouse-perturbation):
/// `F = k (target - p) - 2 sqrt(k m) v`, for stiffness `k` (N/m), effective mass `m`
/// (kg), grabbed point `p` moving at `v`. The damping `2 sqrt(k m)` gives damping ratio 1
/// for the mass on the spring.
pub fn spring_force(
    stiffness_n_per_m: f32,
    effective_mass_kg: f32,
    target: Vec3,
    position: Vec3,
    velocity: Vec3,
) -> Vec3 {
    let damping = 2.0 * (stiffness_n_per_m * effective_mass_kg).max(0.0).sqrt();
    stiffness_n_per_m * (target - position) - damping * velocity
}

/// Where a ray meets the plane through `plane_point` with normal `plane_normal`; `None`
/// if the ray is parallel to the plane or the plane is behind the ray's origin.
pub fn ray_plane_intersection(
    origin: Vec3,
    direction: Vec3,
    plane_point: Vec3,
    plane_normal: Vec3,
) -> Option<Vec3> {
    let denominator = direction.dot(plane_normal);
    if denominator.abs() < 1e-6 {
        return None;
    }
    let distance = (plane_point - origin).dot(plane_normal) / denominator;
    (distance >= 0.0 && distance.is_finite()).then(|| origin + direction * distance)
}

/// The distance from `point` to the ray (to its origin if the point is behind it), m.
pub fn ray_point_distance(origin: Vec3, direction: Vec3, point: Vec3) -> f32 {
    let along = (point - origin).dot(direction).max(0.0);
    (origin + direction * along - point).length()
}

/// An ongoing mouse drag of the end effector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grab {
    /// A point of the drag plane (the grabbed point when the drag started), world frame.
    pub plane_point: Vec3,
    /// The drag plane's normal: world up (a horizontal drag), or the camera's view
    /// direction when the drag started with Shift.
    pub plane_normal: Vec3,
    /// Where the cursor's ray meets the drag plane, world frame.
    pub target: Vec3,
    /// The channel the drag drives (fixed for the whole drag).
    pub channel: HumanChannel,
}

/// The mouse drag state, written per frame, read per physics step.
#[derive(Resource, Debug, Clone, Default)]
pub struct MouseDrag {
    pub grab: Option<Grab>,
}

/// One point of the virtual human's intended path: where the hand wants to be at `t_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedWaypoint {
    /// Time since the script started, s.
    pub t_s: f64,
    /// World frame, m.
    pub position: Vec3,
}

/// How the intended position moves between two waypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PathBlend {
    /// A minimum-jerk move per segment (starts and stops at every waypoint).
    #[default]
    MinimumJerk,
    /// Linear between densely sampled waypoints whose timing already is smooth.
    Linear,
}

/// A scripted virtual human: an intended path plus the human arm's impedance,
/// `f = K_h (p_des(t) - p) - D_h v`, on one channel. Between two waypoints `p_des`
/// follows a minimum-jerk profile (Flash and Hogan 1985: `s = 10 u^3 - 15 u^4 + 6 u^5`),
/// so the hand starts and stops smoothly, or a linear blend for densely sampled paths;
/// before the first and after the last waypoint it holds still. It runs headless and
/// behaves the same whatever the robot does.
#[derive(Resource, Debug, Clone)]
pub struct VirtualHuman {
    /// Waypoints in increasing time.
    pub path: Vec<TimedWaypoint>,
    /// Human arm stiffness `K_h`, N/m, world frame.
    pub stiffness_n_per_m: Mat3,
    /// Human arm damping `D_h`, N s/m, world frame.
    pub damping_n_s_per_m: Mat3,
    pub channel: HumanChannel,
    /// Whether the script pushes.
    pub active: bool,
    /// Script time, s (advanced by one physics step each step while active).
    pub elapsed_s: f64,
    pub blend: PathBlend,
    /// A teacher who stiffens as the partner pushes: the arm impedance is scaled by
    /// `1 + stiffening_per_n |f_partner|` (1/N; 0 keeps it constant).
    pub stiffening_per_n: f32,
    /// A teacher who follows the partner instead of the clock ([`Following`]), so no push
    /// means no guiding. `None`: the timed path.
    pub follow: Option<Following>,
    /// From this script time on the person lets go (no force at all); `None`: never.
    pub release_at_s: Option<f64>,
}

/// How a following teacher ([`VirtualHuman::follow`]) aims their hand.
#[derive(Debug, Clone, PartialEq)]
pub enum Following {
    /// At their own path (base frame) at the arm's phase on it plus the lead the partner's
    /// push opens ([`PhaseReference`]): a teacher who knows the way (`demos generate`).
    Path(PhaseReference),
    /// Ahead of the arm along its own motion, by the lead the partner's push along that
    /// motion opens (`x + lead xd/|xd|`, the lead by `gate`): a
    /// teacher who lets the partner choose the way and helps carry along it (the window's
    /// H for a user on the partner channel, [`following_teacher_of_user`]). Where the arm
    /// is slower than [`FOLLOW_MOTION_MIN_SPEED_M_PER_S`] the push gives the way and the
    /// lead is zero: the teacher only damps until the partner has set the arm moving.
    Motion(PhaseGate),
}

/// Below this speed the arm has no direction of motion of its own and a
/// [`Following::Motion`] teacher reads the way from the partner's push, m/s.
pub const FOLLOW_MOTION_MIN_SPEED_M_PER_S: f64 = 0.01;

impl Following {
    /// The intended hand position (base frame) for the arm at `x` moving at `xd` with the
    /// partner pushing `f_e` (base frame, N).
    pub fn next(
        &mut self,
        x: &nalgebra::Vector3<f64>,
        xd: &nalgebra::Vector3<f64>,
        f_e: &nalgebra::Vector3<f64>,
    ) -> nalgebra::Vector3<f64> {
        match self {
            Self::Path(reference) => reference.next(x, f_e),
            Self::Motion(gate) => {
                let speed = xd.norm();
                if speed < FOLLOW_MOTION_MIN_SPEED_M_PER_S {
                    return *x;
                }
                let along = xd / speed;
                x + along * gate.lead_m(f_e.dot(&along))
            }
        }
    }
}

/// A second scripted person for demonstration runs: the teacher guiding the arm while
/// [`VirtualHuman`] (the partner) pushes the object. Inactive unless a run sets it up.
#[derive(Resource, Debug, Clone, Default)]
pub struct VirtualTeacher(pub VirtualHuman);

impl Default for VirtualHuman {
    /// An inactive script with an empty path and a moderate arm impedance (a relaxed human
    /// arm: about 100-300 N/m, Mussa-Ivaldi et al. 1985).
    fn default() -> Self {
        Self {
            path: Vec::new(),
            stiffness_n_per_m: Mat3::from_diagonal(Vec3::splat(150.0)),
            damping_n_s_per_m: Mat3::from_diagonal(Vec3::splat(20.0)),
            channel: HumanChannel::Partner,
            active: false,
            elapsed_s: 0.0,
            blend: PathBlend::MinimumJerk,
            stiffening_per_n: 0.0,
            follow: None,
            release_at_s: None,
        }
    }
}

/// Extra distance a scripted person keeps from an obstacle's safety sphere, m.
const DETOUR_MARGIN_M: f64 = 0.01;
/// Time between the waypoints of a scripted walk, s.
const DENSE_PATH_DT_S: f64 = 0.02;
/// Time between the path samples a follower tracks, s.
pub const FOLLOW_DT_S: f64 = 0.01;

/// The straight segments through `corners` (world, m), resampled every 5 mm and bent
/// around each sphere `(centre, radius)` they come closer to than its radius: a
/// raised-cosine sideways bump of half-width 2.5 r, in the direction from the centre to
/// the segment's closest point, made horizontal (a person goes round at the side, never
/// under or over), of
/// height 1.1 times the push that reaches the sphere, which keeps every sample out of it.
pub fn detour_path(corners: &[Vec3], spheres: &[(Vec3, f32)]) -> Vec<Vec3> {
    let mut out: Vec<Vec3> = Vec::new();
    for pair in corners.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        let length = a.distance(b);
        let n = ((length / 0.005).ceil() as usize).max(1);
        let m = (b - a).normalize_or_zero();
        let mut points: Vec<Vec3> = (0..=n).map(|i| a.lerp(b, i as f32 / n as f32)).collect();
        for &(centre, r) in spheres {
            let along_c = (centre - a).dot(m).clamp(0.0, length);
            let closest = a + m * along_c;
            let offset = closest - centre;
            let d0 = offset.length();
            if d0 >= r {
                continue;
            }
            // Round at the side (world Y up), never under or over: the arm is above the
            // object it carries, so a person taking it below the sphere would drive the
            // arm through it, and over the top the object hanging below the hand would
            // go through it.
            // The wrap of `learned-avoid` judges the side by the same rule and threshold.
            let sideways = Vec3::new(offset.x, 0.0, offset.z);
            let sideways = sideways - m * sideways.dot(m);
            let side = if sideways.length() > impedance_lfd_core::skill::CENTRED_ON_WAY_M as f32 {
                sideways.try_normalize()
            } else {
                None
            }
            .unwrap_or_else(|| m.cross(Vec3::Y).try_normalize().unwrap_or(Vec3::X));
            // The push along `side` that reaches the sphere, `|offset + side h| = r`
            // (r - d0 when `side` is the offset's own direction), with a 10 % margin.
            let along_side = offset.dot(side);
            let height = 1.1 * ((along_side * along_side + r * r - d0 * d0).sqrt() - along_side);
            let half = 2.5 * r;
            for p in &mut points {
                let along = (*p - centre).dot(m);
                if along.abs() < half {
                    let bump = 0.5 * (1.0 + (std::f32::consts::PI * along / half).cos());
                    *p += side * height * bump;
                }
            }
        }
        if !out.is_empty() {
            points.remove(0);
        }
        out.extend(points);
    }
    if out.is_empty() {
        out.extend(corners.first().copied());
    }
    out
}

/// The minimum-jerk blend `s(u) = 10 u^3 - 15 u^4 + 6 u^5` for `u` in [0, 1].
pub fn minimum_jerk(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
}

impl VirtualHuman {
    /// An active script along `path` with isotropic arm stiffness and damping.
    pub fn new(
        path: Vec<TimedWaypoint>,
        stiffness_n_per_m: f32,
        damping_n_s_per_m: f32,
        channel: HumanChannel,
    ) -> Self {
        Self {
            path,
            stiffness_n_per_m: Mat3::from_diagonal(Vec3::splat(stiffness_n_per_m)),
            damping_n_s_per_m: Mat3::from_diagonal(Vec3::splat(damping_n_s_per_m)),
            channel,
            active: true,
            elapsed_s: 0.0,
            blend: PathBlend::MinimumJerk,
            stiffening_per_n: 0.0,
            follow: None,
            release_at_s: None,
        }
    }

    /// The intended hand position at script time `t_s`; `None` for an empty path.
    pub fn desired_position(&self, t_s: f64) -> Option<Vec3> {
        let first = self.path.first()?;
        if t_s <= first.t_s {
            return Some(first.position);
        }
        for pair in self.path.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            if t_s <= b.t_s {
                let span = b.t_s - a.t_s;
                let u = if span > 0.0 {
                    (t_s - a.t_s) / span
                } else {
                    1.0
                };
                let s = match self.blend {
                    PathBlend::MinimumJerk => minimum_jerk(u),
                    PathBlend::Linear => u.clamp(0.0, 1.0),
                };
                return Some(a.position.lerp(b.position, s as f32));
            }
        }
        self.path.last().map(|w| w.position)
    }

    /// The hand's force on an end effector at `position` moving at `velocity` (world
    /// frame), at script time `t_s`: `K_h (p_des(t) - p) - D_h v`. Zero for an empty path.
    pub fn force(&self, t_s: f64, position: Vec3, velocity: Vec3) -> Vec3 {
        self.desired_position(t_s).map_or(Vec3::ZERO, |desired| {
            self.arm_force(desired, position, velocity)
        })
    }

    /// The arm's impedance pulling toward `desired`: `K_h (desired - p) - D_h v`.
    fn arm_force(&self, desired: Vec3, position: Vec3, velocity: Vec3) -> Vec3 {
        self.stiffness_n_per_m * (desired - position) - self.damping_n_s_per_m * velocity
    }

    /// A script along the task scene: it holds still at the start for `hold_s`, then
    /// walks start -> via points -> goal in one minimum-jerk move of the path's length /
    /// `speed_m_per_s`, on `channel`, going around every obstacle's safety sphere as a
    /// person carrying something would (see [`detour_path`]). The arm impedance is kept.
    /// The path is the same whatever controller runs.
    pub fn along_scene(
        &self,
        scene: &TaskScene,
        speed_m_per_s: f64,
        hold_s: f64,
        channel: HumanChannel,
    ) -> Self {
        self.along_waypoints(scene, &scene.via_points_m, speed_m_per_s, hold_s, channel)
    }

    /// The same walk through `waypoints` (base frame) instead of the scene's via points:
    /// start -> waypoints -> goal (a wrong push and a return, say).
    pub fn along_waypoints(
        &self,
        scene: &TaskScene,
        waypoints: &[[f64; 3]],
        speed_m_per_s: f64,
        hold_s: f64,
        channel: HumanChannel,
    ) -> Self {
        let mut corners = vec![world_from_base(scene.start_m)];
        corners.extend(waypoints.iter().map(|v| world_from_base(*v)));
        corners.push(world_from_base(scene.goal_m));
        let spheres: Vec<(Vec3, f32)> = scene
            .obstacles
            .iter()
            .map(|o| {
                (
                    world_from_base(o.center_m),
                    (o.safety_radius_m.max(o.radius_m) + DETOUR_MARGIN_M) as f32,
                )
            })
            .collect();
        let polyline = detour_path(&corners, &spheres);
        let mut arc = vec![0.0f64];
        for pair in polyline.windows(2) {
            arc.push(arc[arc.len() - 1] + pair[0].distance(pair[1]) as f64);
        }
        let length = arc[arc.len() - 1];
        let hold = hold_s.max(0.0);
        let duration = length / speed_m_per_s.max(1e-3);
        let mut path = vec![TimedWaypoint {
            t_s: 0.0,
            position: polyline[0],
        }];
        let steps = (duration / DENSE_PATH_DT_S).ceil().max(1.0) as usize;
        let mut segment = 0;
        for i in 0..=steps {
            let u = i as f64 / steps as f64;
            let s = length * minimum_jerk(u);
            while segment + 2 < arc.len() && arc[segment + 1] < s {
                segment += 1;
            }
            let span = (arc[segment + 1] - arc[segment]).max(1e-12);
            let w = ((s - arc[segment]) / span).clamp(0.0, 1.0) as f32;
            path.push(TimedWaypoint {
                t_s: hold + u * duration,
                position: polyline[segment]
                    .lerp(polyline[(segment + 1).min(polyline.len() - 1)], w),
            });
        }
        path.dedup_by(|b, a| a.t_s == b.t_s);
        Self {
            path,
            channel,
            active: true,
            elapsed_s: 0.0,
            blend: PathBlend::Linear,
            ..self.clone()
        }
    }

    /// This script's path as a person who follows the partner walks it (see
    /// [`VirtualHuman::follow`]): the path sampled every [`FOLLOW_DT_S`] in the base frame,
    /// led by `gate`.
    pub fn following_partner(mut self, gate: PhaseGate) -> Self {
        let end = self.path.last().map_or(0.0, |w| w.t_s);
        let samples = (end / FOLLOW_DT_S).ceil() as usize + 1;
        let points: Vec<nalgebra::Vector3<f64>> = (0..samples)
            .filter_map(|k| self.desired_position(k as f64 * FOLLOW_DT_S))
            .map(|p| nalgebra::Vector3::from(base_from_world(p)))
            .collect();
        self.follow = Some(Following::Path(PhaseReference::new(&points, gate)));
        self
    }

    /// The force this person applies this step, given the partner's force (world frame,
    /// for a follower) — zero once released.
    fn step_force(&mut self, position: Vec3, velocity: Vec3, partner_force: Vec3) -> Vec3 {
        if self.release_at_s.is_some_and(|t| self.elapsed_s >= t) {
            return Vec3::ZERO;
        }
        let Some(follow) = self.follow.as_mut() else {
            return self.force(self.elapsed_s, position, velocity);
        };
        let x = nalgebra::Vector3::from(base_from_world(position));
        let xd = nalgebra::Vector3::from(base_vector_from_world(velocity));
        let f_e = nalgebra::Vector3::from(base_vector_from_world(partner_force));
        let desired = world_from_base(follow.next(&x, &xd, &f_e).into());
        self.arm_force(desired, position, velocity)
    }

    /// Whether the script time is past the last waypoint.
    pub fn finished(&self) -> bool {
        self.path.last().is_none_or(|w| self.elapsed_s >= w.t_s)
    }
}

/// Adds `force` to the channel's force of the intent and marks the source.
pub fn add_to_channel(
    intent: &mut HumanIntent,
    channel: HumanChannel,
    force: Vec3,
    source: ForceSource,
) {
    match channel {
        HumanChannel::Teacher => intent.teacher_force += force,
        HumanChannel::Partner => intent.partner_force += force,
    }
    intent.source = source;
}

impl HumanChannel {
    /// The other channel.
    pub fn toggled(self) -> Self {
        match self {
            Self::Teacher => Self::Partner,
            Self::Partner => Self::Teacher,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Teacher => "teacher",
            Self::Partner => "partner",
        }
    }
}

pub(super) fn plugin(app: &mut App) {
    app.init_resource::<KeyboardHand>()
        .init_resource::<replay::Replay>()
        .init_resource::<MouseSpring>()
        .init_resource::<MouseDrag>()
        .init_resource::<VirtualHuman>()
        .init_resource::<VirtualTeacher>()
        .configure_sets(
            FixedUpdate,
            (
                HumanInputSystems::Reset,
                HumanInputSystems::Sources,
                HumanInputSystems::Clip,
            )
                .chain()
                .in_set(SimSystems::ReadInput),
        )
        .add_systems(
            FixedUpdate,
            (
                reset_intent.in_set(HumanInputSystems::Reset),
                (
                    keyboard_hand_force,
                    mouse_spring_force,
                    virtual_human_force,
                    replay::replay_force,
                )
                    .chain()
                    .in_set(HumanInputSystems::Sources),
                clip_intent.in_set(HumanInputSystems::Clip),
            ),
        )
        .add_systems(
            Update,
            (
                update_pointer_ray,
                // Tab before H: both in one frame start the companion of the new channel.
                (toggle_channel, adjust_keyboard_speed, toggle_virtual_human).chain(),
                grab_with_mouse,
                replay::replay_key,
            )
                .chain()
                .in_set(FrameSystems::Input),
        )
        .add_systems(
            Update,
            (draw_human_forces, replay::draw_replay)
                .in_set(FrameSystems::Ui)
                .run_if(resource_exists::<GizmoConfigStore>),
        );
}

fn reset_intent(mut intent: ResMut<HumanIntent>) {
    intent.teacher_force = Vec3::ZERO;
    intent.partner_force = Vec3::ZERO;
    intent.source = ForceSource::None;
}

fn keyboard_hand_force(
    time: Res<Time>,
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    spring: Res<MouseSpring>,
    end_effector: Res<EndEffectorState>,
    mut hand: ResMut<KeyboardHand>,
    mut intent: ResMut<HumanIntent>,
) {
    let direction = if capture.keyboard {
        Vec3::ZERO
    } else {
        keyboard_direction(&keys)
    };
    hand.step(direction, end_effector.position, time.delta_secs());
    if let Some(target) = hand.target {
        let force = spring_force(
            spring.stiffness_n_per_m,
            spring.effective_mass_kg,
            target,
            end_effector.position,
            end_effector.velocity,
        );
        let channel = intent.active_channel;
        add_to_channel(&mut intent, channel, force, ForceSource::Keyboard);
    }
}

fn mouse_spring_force(
    drag: Res<MouseDrag>,
    spring: Res<MouseSpring>,
    end_effector: Res<EndEffectorState>,
    mut intent: ResMut<HumanIntent>,
) {
    let Some(grab) = drag.grab else {
        return;
    };
    let force = spring_force(
        spring.stiffness_n_per_m,
        spring.effective_mass_kg,
        grab.target,
        end_effector.position,
        end_effector.velocity,
    );
    add_to_channel(&mut intent, grab.channel, force, ForceSource::Mouse);
}

fn virtual_human_force(
    time: Res<Time>,
    end_effector: Res<EndEffectorState>,
    mut human: ResMut<VirtualHuman>,
    mut teacher: ResMut<VirtualTeacher>,
    mut intent: ResMut<HumanIntent>,
) {
    let dt = time.delta_secs_f64();
    for person in [&mut *human, &mut teacher.0] {
        if !person.active {
            continue;
        }
        let mut force = person.step_force(
            end_effector.position,
            end_effector.velocity,
            intent.partner_force,
        );
        if person.stiffening_per_n > 0.0 {
            force *= 1.0 + person.stiffening_per_n * intent.partner_force.length();
        }
        let channel = person.channel;
        add_to_channel(&mut intent, channel, force, ForceSource::Script);
        person.elapsed_s += dt;
    }
}

fn clip_intent(mut intent: ResMut<HumanIntent>) {
    let teacher = intent.teacher_force;
    intent.teacher_force = intent.clip(teacher);
    let partner = intent.partner_force;
    intent.partner_force = intent.clip(partner);
}

/// Writes the ray under the cursor when there is a window and a 3-D camera; headless (no
/// window) it leaves the resource to whoever simulates the pointer.
fn update_pointer_ray(
    windows: Query<&Window, With<PrimaryWindow>>,
    cameras: Query<(&Camera, &GlobalTransform), With<Camera3d>>,
    mut pointer: ResMut<PointerRay>,
) {
    let (Ok(window), Some((camera, transform))) = (windows.single(), cameras.iter().next()) else {
        return;
    };
    pointer.camera_forward = Some(*transform.forward());
    pointer.ray = window
        .cursor_position()
        .and_then(|cursor| camera.viewport_to_world(transform, cursor).ok());
}

fn toggle_channel(
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    mut intent: ResMut<HumanIntent>,
) {
    if !capture.keyboard && keys.just_pressed(KeyCode::Tab) {
        intent.active_channel = intent.active_channel.toggled();
    }
}

/// The virtual human's walking speed along the scene when started from the app, m/s.
pub const VIRTUAL_HUMAN_SPEED_M_PER_S: f64 = 0.15;

/// Starts the virtual human along the current scene (from its start at once, on the
/// active channel), or stops it.
pub fn toggle_virtual_human_along(
    human: &mut VirtualHuman,
    scene: &TaskScene,
    channel: HumanChannel,
) {
    if human.active {
        human.active = false;
    } else {
        *human = human.along_scene(scene, VIRTUAL_HUMAN_SPEED_M_PER_S, 0.0, channel);
    }
}

/// How the scripted teacher follows the partner: up to 6 cm of their path ahead of the
/// arm (0.4 s of it at [`TEACHER_PATH_SPEED_M_PER_S`]), the whole lead from a push of
/// 0.7 N along the path (a light push: the paper's partners spend 0.15-0.4 N s over a
/// whole transport, sec. 4.3). Neighbouring values (0.5 and 1.4 N, a teacher of 150 N/m)
/// were measured too: README, "Co-manipulation".
pub const TEACHER_GATE: PhaseGate = PhaseGate {
    lead_m: 0.06,
    full_push_n: 0.7,
};
/// The scripted teacher's timing of the path (the phase their lead is measured in), m/s.
pub const TEACHER_PATH_SPEED_M_PER_S: f64 = 0.15;
/// The scripted teacher's arm: stiffness (N/m; a human arm holds 100-300 N/m,
/// Mussa-Ivaldi et al. 1985, and 200 N/m is franka_ros's default Cartesian stiffness) and
/// damping (N s/m), stiffening with the partner's push (1/N). The damping is `2 sqrt(K)`,
/// the franka_ros convention and the learned decoder's (`zeta` 2), so the teacher is a
/// controller of the class the skill learns.
pub const TEACHER_STIFFNESS_N_PER_M: f32 = 200.0;
pub const TEACHER_DAMPING_N_S_PER_M: f32 = 28.28;
pub const TEACHER_STIFFENING_PER_N: f32 = 0.15;

/// The teacher of the paper's two-person demonstration, scripted: holding the arm, they
/// follow the partner along the scene (start -> via points -> goal) by [`TEACHER_GATE`]
/// (no push, no guiding), with the arm above. `demos generate` records with it, and the
/// window's H gives it to a user who is the partner.
pub fn following_teacher(scene: &TaskScene) -> VirtualHuman {
    scripted_teacher_arm()
        .along_scene(
            scene,
            TEACHER_PATH_SPEED_M_PER_S,
            0.0,
            HumanChannel::Teacher,
        )
        .following_partner(TEACHER_GATE)
}

/// The scripted teacher's arm, no path yet: [`TEACHER_STIFFNESS_N_PER_M`],
/// [`TEACHER_DAMPING_N_S_PER_M`], stiffening by [`TEACHER_STIFFENING_PER_N`] (a walk
/// built on it keeps them).
fn scripted_teacher_arm() -> VirtualHuman {
    let mut teacher = VirtualHuman::new(
        Vec::new(),
        TEACHER_STIFFNESS_N_PER_M,
        TEACHER_DAMPING_N_S_PER_M,
        HumanChannel::Teacher,
    );
    teacher.stiffening_per_n = TEACHER_STIFFENING_PER_N;
    teacher
}

/// The teacher of the paper's two-person demonstration for a user who is the partner:
/// the arm, gate and stiffening of [`following_teacher`], but aiming ahead of the arm
/// along its own motion ([`Following::Motion`]) instead of at a path of their own, so the
/// user chooses the way and the teacher helps carry along it, as much as the user pushes
/// (no push, no guiding).
///
/// Why not [`following_teacher`]'s scene path: a user who pushes the object around the
/// obstacle another way than that path (the three key takes of the teaching tests swing
/// 7.5-9.5 cm toward the base where that path bulges 6.6 cm) is pulled back by it. In
/// those takes the scene-path teacher's force was 30 N across the motion and up to 51 N
/// along it (its stiffening made it about 1000 N/m against the keyboard hand's 300), the
/// arm stopped 6.6-7 cm short of the goal, and training explained the teacher's force
/// with an NMSE of 1.83 (the trust check allows 0.1), because the teacher was not
/// following the push the skill is trained to answer. This teacher's force lies along
/// the arm's motion, rises with the push and vanishes without it: `K lead - D xd`, the
/// lead a distance along the motion as the controller's is along its plan
/// ([`PhaseReference`]), is the decoder's gated spring, the class the skill learns. On
/// the three key takes of the teaching tests training explains it with NMSE 0.013 at the
/// keyboard's 0.1 m/s. (With the controller's lead in plan time this teacher led in the
/// arm's own time, `x + xd * 0.4 s`: 0.041, where a fixed distance fitted 0.119; README,
/// "Teaching by hand".)
pub fn following_teacher_of_user() -> VirtualHuman {
    let mut teacher = scripted_teacher_arm();
    teacher.follow = Some(Following::Motion(TEACHER_GATE));
    teacher
}

/// A virtual companion for a user teaching alone (the paper's demonstration takes two
/// people): a user on the teacher channel gets a virtual partner walking the scene; a
/// user on the partner channel gets a virtual teacher who follows their push along the
/// way they take ([`following_teacher_of_user`]). Stops whichever companion is active.
pub fn toggle_virtual_companion(
    human: &mut VirtualHuman,
    teacher: &mut VirtualTeacher,
    scene: &TaskScene,
    user_channel: HumanChannel,
) {
    if human.active || teacher.0.active {
        human.active = false;
        teacher.0.active = false;
        return;
    }
    match user_channel {
        HumanChannel::Teacher => {
            *human = human.along_scene(
                scene,
                VIRTUAL_HUMAN_SPEED_M_PER_S,
                0.0,
                HumanChannel::Partner,
            );
        }
        HumanChannel::Partner => teacher.0 = following_teacher_of_user(),
    }
}

/// H starts or stops the virtual companion.
fn toggle_virtual_human(
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    layout: Res<SceneLayout>,
    intent: Res<HumanIntent>,
    mut human: ResMut<VirtualHuman>,
    mut teacher: ResMut<VirtualTeacher>,
) {
    if !capture.keyboard && keys.just_pressed(KeyCode::KeyH) {
        toggle_virtual_companion(
            &mut human,
            &mut teacher,
            &layout.scene,
            intent.active_channel,
        );
    }
}

fn adjust_keyboard_speed(
    keys: Res<ButtonInput<KeyCode>>,
    capture: Res<UiCapture>,
    mut hand: ResMut<KeyboardHand>,
) {
    if capture.keyboard {
        return;
    }
    let (low, high) = KeyboardHand::RANGE_M_PER_S;
    if keys.just_pressed(KeyCode::Equal) || keys.just_pressed(KeyCode::NumpadAdd) {
        hand.speed_m_per_s = (hand.speed_m_per_s * 1.25).clamp(low, high);
    }
    if keys.just_pressed(KeyCode::Minus) || keys.just_pressed(KeyCode::NumpadSubtract) {
        hand.speed_m_per_s = (hand.speed_m_per_s / 1.25).clamp(low, high);
    }
}

/// Left press near the end effector grabs it; while held, the target follows the cursor
/// on the horizontal plane through the grabbed point (along the table, the transport's
/// plane), or with Shift held at the press on the camera-facing plane (to lift or lower);
/// release lets go.
#[expect(
    clippy::too_many_arguments,
    reason = "a Bevy system's parameters are the resources it reads"
)]
pub(crate) fn grab_with_mouse(
    buttons: Res<ButtonInput<MouseButton>>,
    keys: Res<ButtonInput<KeyCode>>,
    pointer: Res<PointerRay>,
    capture: Res<UiCapture>,
    spring: Res<MouseSpring>,
    end_effector: Res<EndEffectorState>,
    intent: Res<HumanIntent>,
    mut drag: ResMut<MouseDrag>,
) {
    if !buttons.pressed(MouseButton::Left) {
        drag.grab = None;
        return;
    }
    let Some(ray) = pointer.ray else {
        return;
    };
    let direction = *ray.direction;
    if let Some(grab) = drag.grab.as_mut() {
        if let Some(target) =
            ray_plane_intersection(ray.origin, direction, grab.plane_point, grab.plane_normal)
        {
            grab.target = target;
        }
        return;
    }
    if !buttons.just_pressed(MouseButton::Left) || capture.pointer {
        return;
    }
    let grabbed = end_effector.position;
    if ray_point_distance(ray.origin, direction, grabbed) <= spring.grab_radius_m {
        let camera_facing = keys.pressed(KeyCode::ShiftLeft) || keys.pressed(KeyCode::ShiftRight);
        drag.grab = Some(Grab {
            plane_point: grabbed,
            plane_normal: if camera_facing {
                pointer.camera_forward.unwrap_or(direction)
            } else {
                Vec3::Y
            },
            target: grabbed,
            channel: intent.active_channel,
        });
    }
}

/// Arrow length per newton of force, m/N.
pub const ARROW_M_PER_N: f32 = 0.01;

fn draw_human_forces(
    mut gizmos: Gizmos,
    intent: Res<HumanIntent>,
    end_effector: Res<EndEffectorState>,
    drag: Res<MouseDrag>,
    human: Res<VirtualHuman>,
    mut last_clips: Local<u64>,
) {
    let clipped_now = intent.clipped_count != *last_clips;
    *last_clips = intent.clipped_count;
    let origin = end_effector.position;
    for (force, color) in [
        (intent.teacher_force, palette::TEACHER),
        (intent.partner_force, palette::PARTNER),
    ] {
        if force.length() > 0.05 {
            let color = if clipped_now { palette::CLIPPED } else { color };
            gizmos.arrow(origin, origin + force * ARROW_M_PER_N, color);
        }
    }
    if let Some(grab) = drag.grab {
        gizmos.line(origin, grab.target, palette::DRAG);
        gizmos.sphere(grab.target, 0.015, palette::DRAG);
    }
    if human.active && human.path.len() >= 2 {
        gizmos.linestrip(human.path.iter().map(|w| w.position), palette::SCRIPT_PATH);
        if let Some(desired) = human.desired_position(human.elapsed_s) {
            gizmos.sphere(desired, 0.02, palette::SCRIPT_PATH);
        }
    }
}
