//! The robot model loaded from URDF: a serial chain from the root link to a tip link,
//! with off-chain branches (fingers) held at zero and lumped into the body they hang from.
//!
//! Frames and units are the URDF's own: metres, radians, kilograms, the root link's frame
//! as the world, gravity along -z of the root. Each moving joint `i` of the chain carries
//! one rigid *body*: the child link of that joint plus every link rigidly attached to it
//! (fixed joints, off-chain joints at q = 0). Fixed joints on the chain are folded into
//! the next moving joint's origin, so the dynamics only sees moving joints.
//!
//! Vendor files load as they are: an inertia tensor no rigid body can have is fixed as
//! [`InertiaPolicy`] says, with a warning naming the link; every error names the file.

use std::collections::{HashMap, HashSet, VecDeque};
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};

/// Errors of loading a URDF into a [`Chain`]. Each names the file or element at fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RobotError {
    #[error("cannot read URDF file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin} is not XML: {message}")]
    NotXml { origin: String, message: String },
    #[error("{origin}: not a valid URDF: {message}")]
    Parse { origin: String, message: String },
    #[error("{origin}: joint '{joint}' has no <parent link=...> element")]
    JointWithoutParent { origin: String, joint: String },
    #[error("joint '{joint}' refers to {role} link '{link}', which does not exist")]
    MissingLink {
        joint: String,
        role: &'static str,
        link: String,
    },
    #[error("link '{link}' is defined twice")]
    DuplicateLink { link: String },
    #[error("joint '{joint}' is defined twice")]
    DuplicateJoint { joint: String },
    #[error("closed kinematic loop: link '{link}' is the child of joints {joints:?}")]
    ClosedLoop { link: String, joints: Vec<String> },
    #[error("closed kinematic loop: links {links:?} form a cycle with no root")]
    Cycle { links: Vec<String> },
    #[error("the URDF has several root links {roots:?}; a robot needs exactly one")]
    SeveralRoots { roots: Vec<String> },
    #[error("the URDF has no links")]
    NoLinks,
    #[error("bad number in {element}: {value} ({reason})")]
    BadNumber {
        element: String,
        value: f64,
        reason: &'static str,
    },
    #[error(
        "joint '{joint}' of type {kind} cannot be simulated (revolute, continuous, prismatic and fixed are supported)"
    )]
    UnsupportedJoint { joint: String, kind: String },
    #[error("tip link '{link}' does not exist")]
    UnknownTip { link: String },
    #[error("the chain from '{root}' to '{tip}' has no revolute or prismatic joint")]
    NoMovableJoints { root: String, tip: String },
    /// Any of the above, found in the URDF named by `origin`.
    #[error("{origin}: {inner}")]
    InUrdf {
        origin: String,
        inner: Box<RobotError>,
    },
}

impl RobotError {
    /// The error itself, without the file it was found in.
    pub fn cause(&self) -> &RobotError {
        match self {
            RobotError::InUrdf { inner, .. } => inner.cause(),
            other => other,
        }
    }

    /// This error, naming the URDF `origin` unless it already does.
    fn in_urdf(self, origin: &str) -> Self {
        match self {
            RobotError::Io { .. }
            | RobotError::NotXml { .. }
            | RobotError::Parse { .. }
            | RobotError::JointWithoutParent { .. }
            | RobotError::InUrdf { .. } => self,
            inner => RobotError::InUrdf {
                origin: origin.to_owned(),
                inner: Box::new(inner),
            },
        }
    }
}

/// What the loader does with a link's inertia tensor that no rigid body can have: one
/// whose principal moments violate the triangle inequality `A + B >= C` (which also
/// rules out negative moments, so a tensor that is not positive semi-definite fails it
/// too), or a rotational inertia on a link without mass. CAD exports of vendor URDFs
/// often carry the first (the uFactory xArm6's link2 and link3), hand-written files the
/// second (PyBullet's Panda gives its massless flange and grasp frame 0.1 kg m^2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InertiaPolicy {
    /// Load the nearest consistent tensor (see [`nearest_consistent_inertia`]; zero for a
    /// massless link) and warn.
    #[default]
    Balance,
    /// Keep every tensor as the file gives it, and warn: M(q) may then not be positive
    /// definite.
    AsIs,
    /// What PyBullet's URDF importer does (with `URDF_USE_INERTIA_FROM_FILE`), for side
    /// by side comparisons: a tensor failing the triangle inequality becomes zero (the
    /// link a point mass at its centre of mass), a massless link's tensor is kept.
    Pybullet,
    /// Refuse the file.
    Strict,
}

impl std::str::FromStr for InertiaPolicy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "balance" => Ok(Self::Balance),
            "as-is" => Ok(Self::AsIs),
            "pybullet" => Ok(Self::Pybullet),
            "strict" => Ok(Self::Strict),
            other => Err(format!(
                "unknown inertia policy '{other}' (balance, as-is, pybullet or strict)"
            )),
        }
    }
}

/// How to load a URDF.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct UrdfOptions {
    /// The tip link (default: the end of the longest chain, see [`Chain::from_urdf`]).
    pub tip: Option<String>,
    /// What to do with inconsistent inertia tensors.
    pub inertia: InertiaPolicy,
    /// Directories searched for `package://` meshes before `ROS_PACKAGE_PATH` and the
    /// URDF's own directory and its ancestors.
    pub package_path: Vec<PathBuf>,
}

/// The type of a moving joint of the chain. Continuous joints are revolute joints with
/// infinite position limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
}

/// One moving joint of the chain, root to tip.
#[derive(Debug, Clone)]
pub struct ChainJoint {
    pub name: String,
    pub kind: JointKind,
    /// Parent body frame -> this joint's frame at q = 0 (fixed joints folded in).
    pub origin: Isometry3<f64>,
    /// Unit axis in the joint (= child body) frame.
    pub axis: Unit<Vector3<f64>>,
    /// Position limits (rad or m); infinite for continuous joints.
    pub lower: f64,
    pub upper: f64,
    /// Velocity limit (rad/s or m/s); infinite if the URDF gives none.
    pub velocity_limit: f64,
    /// Effort limit (N m or N); infinite if the URDF gives none.
    pub effort_limit: f64,
    /// Viscous damping (N m s/rad or N s/m) from `<dynamics damping>`; 0 without it.
    pub damping: f64,
    /// Coulomb friction level (N m or N) from `<dynamics friction>`; 0 without it. It acts
    /// smoothed, `-friction tanh(qd / friction_velocity)` ([`ChainJoint::friction_torque`]).
    pub friction: f64,
    /// The speed (rad/s or m/s) over which the Coulomb friction builds up,
    /// [`FRICTION_VELOCITY_RAD_PER_S`] or [`FRICTION_VELOCITY_M_PER_S`]. URDF has no
    /// element for it.
    pub friction_velocity: f64,
    /// Reflected rotor inertia (kg m^2 or kg), added to the diagonal of `M(q)`. URDF has
    /// no element for it, so it loads as 0; see [`Chain::set_armature`].
    pub armature: f64,
}

/// The speed over which a revolute joint's Coulomb friction builds up, rad/s. Gaz et al.
/// (RA-L 2019, "Dynamic Identification of the Franka Emika Panda Robot With Retrieval of
/// Feasible Parameters Using Penalty-Based Optimization") identify the Panda's friction
/// as the sigmoid `phi1 / (1 + exp(-phi2 (qd + phi3)))` less its value at rest, which is
/// `(phi1 / 2) tanh(phi2 qd / 2)` up to the small offset `phi3`: a Coulomb level
/// `phi1 / 2` reached over `2 / phi2` = 0.12 to 0.39 rad/s on its seven joints (median
/// 0.22). The rounded median serves every revolute joint.
pub const FRICTION_VELOCITY_RAD_PER_S: f64 = 0.2;
/// The same for prismatic joints, m/s (no published value; about a tenth of a finger's
/// travel per second).
pub const FRICTION_VELOCITY_M_PER_S: f64 = 0.01;

impl ChainJoint {
    /// The joint's friction torque (N m or N) at velocity `qd`: viscous damping plus a
    /// Coulomb friction smoothed by `tanh`, `-damping qd - friction tanh(qd / v)`. It is
    /// odd, zero at rest (no chattering there) and its slope at rest,
    /// `damping + friction / v`, is the stiffest damping a fixed-step integrator sees.
    pub fn friction_torque(&self, qd: f64) -> f64 {
        let coulomb = if self.friction > 0.0 {
            self.friction * (qd / self.friction_velocity).tanh()
        } else {
            0.0
        };
        -self.damping * qd - coulomb
    }
}

/// Mass properties of a rigid body in its own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidInertia {
    /// kg
    pub mass: f64,
    /// Centre of mass in the body frame (m).
    pub com: Vector3<f64>,
    /// Rotational inertia about the centre of mass, body axes (kg m^2).
    pub inertia: Matrix3<f64>,
}

impl RigidInertia {
    /// No mass.
    pub fn zero() -> Self {
        Self {
            mass: 0.0,
            com: Vector3::zeros(),
            inertia: Matrix3::zeros(),
        }
    }

    /// These mass properties expressed in a frame where this body's frame sits at `pose`.
    pub fn transformed(&self, pose: &Isometry3<f64>) -> Self {
        let r = pose.rotation.to_rotation_matrix();
        Self {
            mass: self.mass,
            com: (pose * nalgebra::Point3::from(self.com)).coords,
            inertia: r.matrix() * self.inertia * r.matrix().transpose(),
        }
    }

    /// The union of two rigid bodies expressed in the same frame (parallel-axis theorem).
    pub fn combined(&self, other: &Self) -> Self {
        let mass = self.mass + other.mass;
        if mass <= 0.0 {
            // Massless bodies (a frame with a rotational inertia kept as-is): no COM.
            return Self {
                inertia: self.inertia + other.inertia,
                ..Self::zero()
            };
        }
        let com = (self.com * self.mass + other.com * other.mass) / mass;
        let shift = |b: &Self| {
            let d = b.com - com;
            b.mass * (Matrix3::identity() * d.norm_squared() - d * d.transpose())
        };
        Self {
            mass,
            com,
            inertia: self.inertia + shift(self) + other.inertia + shift(other),
        }
    }
}

/// A payload carried by the end effector: mass properties in the tip frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Payload {
    /// kg
    pub mass: f64,
    /// Centre of mass in the tip frame (m).
    pub com: Vector3<f64>,
    /// Rotational inertia about its centre of mass, tip axes (kg m^2).
    pub inertia: Matrix3<f64>,
}

impl Payload {
    /// A solid box of `mass` kg and full side lengths `size` (m), centred at `com`.
    pub fn solid_box(mass: f64, size: Vector3<f64>, com: Vector3<f64>) -> Self {
        let (x, y, z) = (size.x * size.x, size.y * size.y, size.z * size.z);
        Self {
            mass,
            com,
            inertia: Matrix3::from_diagonal(&Vector3::new(y + z, x + z, x + y)) * (mass / 12.0),
        }
    }
}

/// A primitive or mesh shape, in the frame of its `origin` (cylinders and capsules
/// along z, as in URDF).
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    Box {
        size: Vector3<f64>,
    },
    Cylinder {
        radius: f64,
        length: f64,
    },
    Capsule {
        radius: f64,
        length: f64,
    },
    Sphere {
        radius: f64,
    },
    /// A mesh whose file exists; `approx` is a primitive stand-in for renderers and
    /// collision engines that cannot read the file format.
    Mesh {
        path: PathBuf,
        scale: Vector3<f64>,
        approx: Box<Shape>,
    },
}

/// One visual or collision shape of a link.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeInstance {
    /// Link frame -> shape frame.
    pub origin: Isometry3<f64>,
    pub shape: Shape,
    /// RGBA in 0..1 if the URDF gives a colour.
    pub rgba: Option<[f64; 4]>,
}

/// A URDF link with its geometry, placed on a body of the chain.
#[derive(Debug, Clone)]
pub struct LinkGeometry {
    pub name: String,
    /// 0 = the fixed base (root), `i + 1` = the body of moving joint `i`.
    pub body: usize,
    /// Body frame -> link frame (off-chain joints at q = 0).
    pub link_in_body: Isometry3<f64>,
    pub visuals: Vec<ShapeInstance>,
    pub collisions: Vec<ShapeInstance>,
}

/// A serial chain loaded from URDF, ready for kinematics and dynamics (`dynamics.rs`).
#[derive(Debug, Clone)]
pub struct Chain {
    pub name: String,
    pub root_link: String,
    pub tip_link: String,
    /// Moving joints, root to tip.
    pub joints: Vec<ChainJoint>,
    /// Mass properties of each moving joint's body (payload included), body frame.
    pub bodies: Vec<RigidInertia>,
    /// Mass properties as loaded, without payload.
    pub(crate) bodies_nominal: Vec<RigidInertia>,
    /// Mass of everything on the fixed base (kg); it does not enter the dynamics.
    pub base_mass: f64,
    /// Last body frame -> tip link frame.
    pub tip_offset: Isometry3<f64>,
    /// Every link of the URDF with its geometry and the body it rides on.
    pub links: Vec<LinkGeometry>,
    /// Gravity in the root frame (m/s^2).
    pub gravity: Vector3<f64>,
    /// The payload carried at the tip, if any.
    pub payload: Option<Payload>,
    /// Non-fatal problems found while loading (missing meshes, odd limits).
    pub warnings: Vec<String>,
}

/// Standard gravity (m/s^2).
pub const STANDARD_GRAVITY: f64 = 9.81;

impl Chain {
    /// Loads a URDF file; `tip` picks the end of the chain (default: the end of the
    /// longest chain, see [`Chain::from_urdf`]). Mesh paths resolve relative to the file.
    pub fn from_urdf_file(path: &Path, tip: Option<&str>) -> Result<Self, RobotError> {
        Self::from_urdf_file_with(
            path,
            &UrdfOptions {
                tip: tip.map(str::to_owned),
                ..UrdfOptions::default()
            },
        )
    }

    /// Loads a URDF file with `options`; every error names the file.
    pub fn from_urdf_file_with(path: &Path, options: &UrdfOptions) -> Result<Self, RobotError> {
        let text = std::fs::read_to_string(path).map_err(|source| RobotError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_urdf_str_with(&text, &path.display().to_string(), path.parent(), options)
    }

    /// Loads URDF text; `origin` names it in errors, `base_dir` resolves mesh paths.
    pub fn from_urdf_str(
        text: &str,
        origin: &str,
        base_dir: Option<&Path>,
        tip: Option<&str>,
    ) -> Result<Self, RobotError> {
        let options = UrdfOptions {
            tip: tip.map(str::to_owned),
            ..UrdfOptions::default()
        };
        Self::from_urdf_str_with(text, origin, base_dir, &options)
    }

    /// Loads URDF text with `options`; `origin` names it in every error.
    pub fn from_urdf_str_with(
        text: &str,
        origin: &str,
        base_dir: Option<&Path>,
        options: &UrdfOptions,
    ) -> Result<Self, RobotError> {
        let robot = parse_urdf(text, origin)?;
        Self::from_urdf(&robot, base_dir, options).map_err(|e| e.in_urdf(origin))
    }

    /// Builds the chain from a parsed URDF. The default tip is the end of the longest
    /// chain: most joints from the root, ties broken by the summed length of the joint
    /// offsets (so a TCP frame wins over a shorter finger), then by name.
    pub fn from_urdf(
        robot: &urdf_rs::Robot,
        base_dir: Option<&Path>,
        options: &UrdfOptions,
    ) -> Result<Self, RobotError> {
        let mut warnings = Vec::new();
        let tree = Tree::new(robot)?;
        validate_numbers(robot)?;
        let tip_index = match options.tip.as_deref() {
            Some(name) => *tree
                .link_index
                .get(name)
                .ok_or_else(|| RobotError::UnknownTip {
                    link: name.to_owned(),
                })?,
            None => tree.default_tip(robot),
        };
        let chain_joints = tree.joints_to(robot, tip_index);
        let BodyPlacement {
            body_of,
            in_body,
            joints,
        } = BodyPlacement::of(robot, &tree, &chain_joints, &mut warnings)?;
        if joints.is_empty() {
            return Err(RobotError::NoMovableJoints {
                root: robot.links[tree.root].name.clone(),
                tip: robot.links[tip_index].name.clone(),
            });
        }

        // The links' mass properties. Those on the fixed base do not enter the dynamics:
        // their tensors are taken as they are, without a check.
        let link_inertias = robot
            .links
            .iter()
            .zip(&body_of)
            .map(|(link, &body)| match body {
                0 => link_inertia(link, InertiaPolicy::AsIs, &mut Vec::new()),
                _ => link_inertia(link, options.inertia, &mut warnings),
            })
            .collect::<Result<Vec<_>, _>>()?;

        // Lump the links' inertias into their bodies.
        let mut bodies = vec![RigidInertia::zero(); joints.len()];
        let mut base_mass = 0.0;
        let mut links = Vec::with_capacity(robot.links.len());
        for (l, link) in robot.links.iter().enumerate() {
            let inertial = link_inertias[l].transformed(&in_body[l]);
            if body_of[l] == 0 {
                base_mass += inertial.mass;
            } else {
                let b = &mut bodies[body_of[l] - 1];
                *b = b.combined(&inertial);
            }
            let shapes = LinkShapes {
                link,
                inertia: &link_inertias[l],
                base_dir,
                package_path: &options.package_path,
            };
            links.push(LinkGeometry {
                name: link.name.clone(),
                body: body_of[l],
                link_in_body: in_body[l],
                visuals: shapes.visuals(&robot.materials, &mut warnings),
                collisions: shapes.collisions(&mut warnings),
            });
        }
        for (i, b) in bodies.iter().enumerate() {
            if b.mass <= 0.0 {
                warnings.push(format!(
                    "the body of joint '{}' has no mass; its dynamics rely on the bodies beyond it",
                    joints[i].name
                ));
            }
        }
        let tip_offset = in_body[tip_index];
        Ok(Self {
            name: robot.name.clone(),
            root_link: robot.links[tree.root].name.clone(),
            tip_link: robot.links[tip_index].name.clone(),
            joints,
            bodies_nominal: bodies.clone(),
            bodies,
            base_mass,
            tip_offset,
            links,
            gravity: Vector3::new(0.0, 0.0, -STANDARD_GRAVITY),
            payload: None,
            warnings,
        })
    }

    /// Number of moving joints (degrees of freedom).
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// Sets (or removes) the payload carried at the tip; its mass properties are added to
    /// the last body.
    pub fn set_payload(&mut self, payload: Option<Payload>) -> Result<(), RobotError> {
        let n = self.dof();
        self.bodies[n - 1] = self.bodies_nominal[n - 1];
        if let Some(p) = payload {
            check_inertia(
                "payload",
                p.mass,
                &p.inertia,
                [p.com.x, p.com.y, p.com.z].into_iter(),
            )?;
            let in_tip = RigidInertia {
                mass: p.mass,
                com: p.com,
                inertia: p.inertia,
            };
            let in_body = in_tip.transformed(&self.tip_offset);
            self.bodies[n - 1] = self.bodies[n - 1].combined(&in_body);
        }
        self.payload = payload;
        Ok(())
    }

    /// Sets every moving joint's reflected rotor inertia (kg m^2 / kg), the `armature`
    /// of MuJoCo models. A geared motor's rotor adds `gear^2 I_rotor` to each joint's own
    /// inertia; without it the distal joints of an arm are so light (the Panda's joint 7
    /// sees about 0.01 kg m^2) that a 1 kHz controller's velocity damping, applied as a
    /// sample-and-hold, exceeds the explicit stability bound `D dt / I < 2`.
    pub fn set_armature(&mut self, armature: f64) -> Result<(), RobotError> {
        if !armature.is_finite() || armature < 0.0 {
            return Err(RobotError::BadNumber {
                element: "armature".into(),
                value: armature,
                reason: "must be a finite non-negative number",
            });
        }
        for j in &mut self.joints {
            j.armature = armature;
        }
        Ok(())
    }

    /// Total moving mass (kg), payload included.
    pub fn moving_mass(&self) -> f64 {
        self.bodies.iter().map(|b| b.mass).sum()
    }

    /// Joint names, root to tip.
    pub fn joint_names(&self) -> impl Iterator<Item = &str> {
        self.joints.iter().map(|j| j.name.as_str())
    }
}

/// Parses URDF text into urdf-rs's model, turning its errors into [`RobotError`]s that
/// name the element at fault where we can find it.
pub fn parse_urdf(text: &str, origin: &str) -> Result<urdf_rs::Robot, RobotError> {
    let trimmed = text.trim_start_matches('\u{feff}').trim_start();
    if !trimmed.starts_with('<') {
        let first: String = trimmed.chars().take(40).collect();
        return Err(RobotError::NotXml {
            origin: origin.to_owned(),
            message: format!("it starts with {first:?}, not '<'"),
        });
    }
    match urdf_rs::read_from_string(text) {
        Ok(robot) => Ok(robot),
        Err(e) => {
            if let Some(joint) = joint_without_parent(text) {
                return Err(RobotError::JointWithoutParent {
                    origin: origin.to_owned(),
                    joint,
                });
            }
            let message = e.to_string();
            let lower = message.to_lowercase();
            if lower.contains("malformed")
                || lower.contains("unexpected end")
                || lower.contains("mismatched")
            {
                Err(RobotError::NotXml {
                    origin: origin.to_owned(),
                    message,
                })
            } else {
                Err(RobotError::Parse {
                    origin: origin.to_owned(),
                    message,
                })
            }
        }
    }
}

/// A light scan of the text for a `<joint>` element with no `<parent>` child, to name
/// it in the error (urdf-rs only says a field is missing).
fn joint_without_parent(text: &str) -> Option<String> {
    let mut rest = text;
    while let Some(start) = rest.find("<joint") {
        let after = &rest[start + 6..];
        if !after.starts_with(|c: char| c.is_whitespace() || c == '>' || c == '/') {
            rest = after;
            continue;
        }
        let tag_end = after.find('>')?;
        let tag = &after[..tag_end];
        let name = tag
            .split("name")
            .nth(1)
            .and_then(|s| s.split(['"', '\'']).nth(1))
            .unwrap_or("?")
            .to_owned();
        let body = if tag.ends_with('/') {
            ""
        } else {
            let close = after[tag_end..]
                .find("</joint>")
                .map_or(after.len(), |i| tag_end + i);
            &after[tag_end..close]
        };
        if !body.contains("<parent") {
            return Some(name);
        }
        rest = &after[tag_end..];
    }
    None
}

/// The link tree: each link's parent joint and child joints, checked for loops.
struct Tree {
    link_index: HashMap<String, usize>,
    parent_joint: Vec<Option<usize>>,
    children: Vec<Vec<usize>>,
    root: usize,
}

impl Tree {
    fn new(robot: &urdf_rs::Robot) -> Result<Self, RobotError> {
        if robot.links.is_empty() {
            return Err(RobotError::NoLinks);
        }
        let mut link_index = HashMap::new();
        for (i, l) in robot.links.iter().enumerate() {
            if link_index.insert(l.name.clone(), i).is_some() {
                return Err(RobotError::DuplicateLink {
                    link: l.name.clone(),
                });
            }
        }
        let mut seen = HashSet::new();
        let mut parent_joint: Vec<Option<usize>> = vec![None; robot.links.len()];
        let mut children = vec![Vec::new(); robot.links.len()];
        for (j, joint) in robot.joints.iter().enumerate() {
            if !seen.insert(joint.name.as_str()) {
                return Err(RobotError::DuplicateJoint {
                    joint: joint.name.clone(),
                });
            }
            let find = |role: &'static str, name: &str| {
                link_index
                    .get(name)
                    .copied()
                    .ok_or_else(|| RobotError::MissingLink {
                        joint: joint.name.clone(),
                        role,
                        link: name.to_owned(),
                    })
            };
            let parent = find("parent", &joint.parent.link)?;
            let child = find("child", &joint.child.link)?;
            if let Some(other) = parent_joint[child] {
                return Err(RobotError::ClosedLoop {
                    link: joint.child.link.clone(),
                    joints: vec![robot.joints[other].name.clone(), joint.name.clone()],
                });
            }
            parent_joint[child] = Some(j);
            children[parent].push(j);
        }
        let roots: Vec<usize> = (0..robot.links.len())
            .filter(|&l| parent_joint[l].is_none())
            .collect();
        // Links on a cycle have parents but are unreachable from any root.
        let mut reachable = vec![false; robot.links.len()];
        let mut stack = roots.clone();
        while let Some(l) = stack.pop() {
            reachable[l] = true;
            for &j in &children[l] {
                let c = link_index[&robot.joints[j].child.link];
                if !reachable[c] {
                    stack.push(c);
                }
            }
        }
        let cycle: Vec<String> = (0..robot.links.len())
            .filter(|&l| !reachable[l])
            .map(|l| robot.links[l].name.clone())
            .collect();
        if !cycle.is_empty() {
            return Err(RobotError::Cycle { links: cycle });
        }
        if roots.len() > 1 {
            return Err(RobotError::SeveralRoots {
                roots: roots.iter().map(|&l| robot.links[l].name.clone()).collect(),
            });
        }
        Ok(Self {
            link_index,
            parent_joint,
            children,
            root: roots[0],
        })
    }

    /// The joints from the root to link `tip`, in that order.
    fn joints_to(&self, robot: &urdf_rs::Robot, tip: usize) -> Vec<usize> {
        let mut joints = Vec::new();
        let mut link = tip;
        while let Some(j) = self.parent_joint[link] {
            joints.push(j);
            link = self.link_index[&robot.joints[j].parent.link];
        }
        joints.reverse();
        joints
    }

    /// The end of the longest chain (see [`Chain::from_urdf`]).
    fn default_tip(&self, robot: &urdf_rs::Robot) -> usize {
        let mut best = (0usize, 0.0f64, self.root);
        let mut stack = vec![(self.root, 0usize, 0.0f64)];
        while let Some((l, depth, length)) = stack.pop() {
            let better = depth > best.0
                || (depth == best.0 && length > best.1 + 1e-12)
                || (depth == best.0
                    && (length - best.1).abs() <= 1e-12
                    && robot.links[l].name < robot.links[best.2].name);
            if better {
                best = (depth, length, l);
            }
            for &j in &self.children[l] {
                let joint = &robot.joints[j];
                let offset = Vector3::from(joint.origin.xyz.0).norm();
                stack.push((
                    self.link_index[&joint.child.link],
                    depth + 1,
                    length + offset,
                ));
            }
        }
        best.2
    }
}

/// Where each link of a URDF sits on the chain: on which body (0 the fixed base, `i + 1`
/// the body of moving joint `i`) and where in that body's frame, with the chain's moving
/// joints in order from the root.
struct BodyPlacement {
    body_of: Vec<usize>,
    /// Body frame -> link frame (off-chain joints at q = 0).
    in_body: Vec<Isometry3<f64>>,
    joints: Vec<ChainJoint>,
}

impl BodyPlacement {
    /// Walks the tree from the root: a moving joint of `chain_joints` starts a new body,
    /// any other joint (fixed, or an off-chain finger held at q = 0) keeps its child on its
    /// parent's body. Every joint's numbers are checked; a joint type the chain cannot hold
    /// is refused.
    fn of(
        robot: &urdf_rs::Robot,
        tree: &Tree,
        chain_joints: &[usize],
        warnings: &mut Vec<String>,
    ) -> Result<Self, RobotError> {
        let chain_set: HashSet<usize> = chain_joints.iter().copied().collect();
        let n_links = robot.links.len();
        let mut body_of = vec![0usize; n_links];
        let mut in_body = vec![Isometry3::identity(); n_links];
        let mut joints = Vec::new();
        let mut queue = VecDeque::from([tree.root]);
        let mut moving_index: HashMap<usize, usize> = HashMap::new();
        for &j in chain_joints {
            let joint = &robot.joints[j];
            if matches!(
                joint.joint_type,
                urdf_rs::JointType::Revolute
                    | urdf_rs::JointType::Continuous
                    | urdf_rs::JointType::Prismatic
            ) {
                moving_index.insert(j, moving_index.len());
            }
        }
        while let Some(parent) = queue.pop_front() {
            for &j in &tree.children[parent] {
                let joint = &robot.joints[j];
                let child = tree.link_index[&joint.child.link];
                let origin = pose(&joint.origin);
                if let (true, Some(&k)) = (chain_set.contains(&j), moving_index.get(&j)) {
                    joints.push((k, chain_joint(joint, in_body[parent] * origin, warnings)?));
                    body_of[child] = k + 1;
                    in_body[child] = Isometry3::identity();
                } else {
                    match joint.joint_type {
                        urdf_rs::JointType::Fixed
                        | urdf_rs::JointType::Revolute
                        | urdf_rs::JointType::Continuous
                        | urdf_rs::JointType::Prismatic => {}
                        ref other => {
                            return Err(RobotError::UnsupportedJoint {
                                joint: joint.name.clone(),
                                kind: format!("{other:?}").to_lowercase(),
                            });
                        }
                    }
                    if joint.joint_type != urdf_rs::JointType::Fixed {
                        // Off-chain moving joint (a finger): held at q = 0; its numbers are
                        // still checked, its limits do not matter.
                        chain_joint(joint, origin, &mut Vec::new())?;
                    }
                    body_of[child] = body_of[parent];
                    in_body[child] = in_body[parent] * origin;
                }
                queue.push_back(child);
            }
        }
        joints.sort_by_key(|(k, _)| *k);
        Ok(Self {
            body_of,
            in_body,
            joints: joints.into_iter().map(|(_, j)| j).collect(),
        })
    }
}

/// Turns one link's URDF visuals and collisions into [`ShapeInstance`]s; a mesh that
/// cannot be used becomes the link's inertia-equivalent box at its centre of mass.
struct LinkShapes<'a> {
    link: &'a urdf_rs::Link,
    inertia: &'a RigidInertia,
    base_dir: Option<&'a Path>,
    package_path: &'a [PathBuf],
}

impl LinkShapes<'_> {
    fn visuals(
        &self,
        materials: &[urdf_rs::Material],
        warnings: &mut Vec<String>,
    ) -> Vec<ShapeInstance> {
        let geometries = self.link.visual.iter().map(|v| {
            (
                &v.origin,
                &v.geometry,
                material_rgba(v.material.as_ref(), materials),
            )
        });
        self.resolve(geometries.collect(), warnings)
    }

    fn collisions(&self, warnings: &mut Vec<String>) -> Vec<ShapeInstance> {
        let geometries = self
            .link
            .collision
            .iter()
            .map(|c| (&c.origin, &c.geometry, None));
        self.resolve(geometries.collect(), warnings)
    }

    fn resolve(
        &self,
        geometries: Vec<(&urdf_rs::Pose, &urdf_rs::Geometry, Option<[f64; 4]>)>,
        warnings: &mut Vec<String>,
    ) -> Vec<ShapeInstance> {
        let approx = fallback_shape(self.inertia);
        geometries
            .into_iter()
            .filter_map(|(p, g, rgba)| {
                resolve_shape(
                    g,
                    (self.base_dir, self.package_path),
                    &self.link.name,
                    &approx,
                    warnings,
                )
                .map(|(shape, at_com)| ShapeInstance {
                    origin: if at_com {
                        Isometry3::from_parts(
                            Translation3::from(self.inertia.com),
                            UnitQuaternion::identity(),
                        )
                    } else {
                        pose(p)
                    },
                    shape,
                    rgba,
                })
            })
            .collect()
    }
}

fn pose(p: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = p.xyz.0;
    let [r, pi, yaw] = p.rpy.0;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(r, pi, yaw),
    )
}

/// A link's mass properties in its own frame; an inconsistent rotational inertia is
/// treated as `policy` says (a warning naming the link, or an error).
fn link_inertia(
    link: &urdf_rs::Link,
    policy: InertiaPolicy,
    warnings: &mut Vec<String>,
) -> Result<RigidInertia, RobotError> {
    let i = &link.inertial.inertia;
    let origin = pose(&link.inertial.origin);
    let mut local = Matrix3::new(
        i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz,
    );
    let mass = link.inertial.mass.value;
    let element = format!("link '{}' <inertial><inertia>", link.name);
    if mass <= 0.0 {
        if local == Matrix3::zeros() {
            return Ok(RigidInertia::zero());
        }
        // No mass, no rotational inertia: a consistent massless link has none.
        let found = "a link without mass has a rotational inertia";
        match policy {
            InertiaPolicy::Strict => {
                return Err(RobotError::BadNumber {
                    element,
                    value: local.abs().max(),
                    reason: "a link without mass cannot have a rotational inertia; \
                             without --strict it is dropped with a warning",
                });
            }
            InertiaPolicy::AsIs | InertiaPolicy::Pybullet => warnings.push(format!(
                "{element}: {found} (principal moments {}); kept as given (--inertia {})",
                fmt_moments(&principal_moments(&local)),
                if policy == InertiaPolicy::AsIs {
                    "as-is"
                } else {
                    "pybullet"
                },
            )),
            InertiaPolicy::Balance => {
                warnings.push(format!(
                    "{element}: {found} (principal moments {}); ignored, as its mass is zero; \
                     --inertia as-is keeps it, --strict refuses the file",
                    fmt_moments(&principal_moments(&local)),
                ));
                local = Matrix3::zeros();
            }
        }
        let r = origin.rotation.to_rotation_matrix();
        return Ok(RigidInertia {
            mass: 0.0,
            com: origin.translation.vector,
            inertia: r.matrix() * local * r.matrix().transpose(),
        });
    }
    if let Some(found) = inertia_inconsistency(&local) {
        let moments = principal_moments(&local);
        match policy {
            InertiaPolicy::Pybullet => {
                warnings.push(format!(
                    "{element}: {found} (principal moments {}); set to zero, as PyBullet's \
                     importer does (--inertia pybullet)",
                    fmt_moments(&moments),
                ));
                local = Matrix3::zeros();
            }
            InertiaPolicy::Strict => {
                return Err(RobotError::BadNumber {
                    element,
                    value: moments[0],
                    reason: if found.contains("triangle") {
                        "principal moments violate the triangle inequality; without --strict \
                         the nearest consistent tensor is loaded with a warning"
                    } else {
                        "inertia matrix is not positive (semi-)definite; without --strict \
                         the nearest consistent tensor is loaded with a warning"
                    },
                });
            }
            InertiaPolicy::AsIs => warnings.push(format!(
                "{element}: {found} (principal moments {}); kept as given (--inertia as-is), \
                 so the mass matrix may not be positive definite",
                fmt_moments(&moments),
            )),
            InertiaPolicy::Balance => {
                let fixed = nearest_consistent_inertia(&local);
                let change = (fixed - local).norm() / local.norm().max(f64::MIN_POSITIVE);
                warnings.push(format!(
                    "{element}: {found} (principal moments {}); loaded the nearest consistent \
                     tensor, principal moments {} ({:.2} % change, same principal axes); \
                     --inertia as-is keeps the file's tensor, --strict refuses the file",
                    fmt_moments(&moments),
                    fmt_moments(&principal_moments(&fixed)),
                    100.0 * change,
                ));
                local = fixed;
            }
        }
    }
    let r = origin.rotation.to_rotation_matrix();
    Ok(RigidInertia {
        mass: link.inertial.mass.value,
        com: origin.translation.vector,
        inertia: r.matrix() * local * r.matrix().transpose(),
    })
}

fn fmt_moments(m: &[f64; 3]) -> String {
    format!("{:.6e}, {:.6e}, {:.6e} kg m^2", m[0], m[1], m[2])
}

/// The principal moments of a symmetric tensor, ascending.
fn principal_moments(inertia: &Matrix3<f64>) -> [f64; 3] {
    let eig = inertia.symmetric_eigenvalues();
    let mut m = [eig[0], eig[1], eig[2]];
    m.sort_by(f64::total_cmp);
    m
}

/// Why no rigid body has this rotational inertia, or `None` if one can: the principal
/// moments must satisfy the triangle inequality (which implies they are non-negative),
/// to a relative tolerance of 1e-9.
fn inertia_inconsistency(inertia: &Matrix3<f64>) -> Option<&'static str> {
    let scale = inertia.abs().max().max(1e-12);
    let [a, b, c] = principal_moments(inertia);
    if a < -1e-9 * scale {
        Some("inertia matrix is not positive (semi-)definite")
    } else if a + b < c - 1e-9 * scale {
        Some("principal moments violate the triangle inequality")
    } else {
        None
    }
}

/// The consistent rotational inertia nearest to `inertia` in the Frobenius norm: the same
/// principal axes, with the principal moments projected onto the cone of moments that
/// satisfy the triangle inequality `a + b >= c` (all permutations).
///
/// MuJoCo's `balanceinertia` instead replaces all three diagonal moments by their mean;
/// this is the smallest correction, so a tensor that just misses the inequality (a CAD
/// rounding) changes by just that much. For a symmetric matrix and a constraint on its
/// sorted eigenvalues only, the nearest matrix shares its eigenvectors (the Hoffman-Wielandt
/// inequality), so the problem is the projection of a 3-vector onto a polyhedral cone:
/// the nearest feasible point among the projections onto each face of the cone.
pub fn nearest_consistent_inertia(inertia: &Matrix3<f64>) -> Matrix3<f64> {
    let eig = inertia.symmetric_eigen();
    let moments = eig.eigenvalues;
    let normals = [
        Vector3::new(1.0, 1.0, -1.0),
        Vector3::new(1.0, -1.0, 1.0),
        Vector3::new(-1.0, 1.0, 1.0),
    ];
    let feasible = |x: &Vector3<f64>| {
        let tol = 1e-12 * x.abs().max().max(1e-300);
        normals.iter().all(|n| n.dot(x) >= -tol)
    };
    let mut best = Vector3::zeros(); // the apex, feasible always
    let mut best_distance = moments.norm();
    // Faces: no constraint active (the point itself), one plane, or one edge (two planes).
    let mut candidates = vec![moments];
    for n in &normals {
        candidates.push(moments - n * (n.dot(&moments) / n.norm_squared()));
    }
    for (a, b) in [(0, 1), (0, 2), (1, 2)] {
        let edge = normals[a].cross(&normals[b]).normalize();
        candidates.push(edge * edge.dot(&moments));
    }
    for candidate in candidates {
        let distance = (candidate - moments).norm();
        if feasible(&candidate) && distance < best_distance {
            best = candidate;
            best_distance = distance;
        }
    }
    let v = eig.eigenvectors;
    let fixed = v * Matrix3::from_diagonal(&best) * v.transpose();
    (fixed + fixed.transpose()) / 2.0
}

fn chain_joint(
    joint: &urdf_rs::Joint,
    origin: Isometry3<f64>,
    warnings: &mut Vec<String>,
) -> Result<ChainJoint, RobotError> {
    let axis = Vector3::from(joint.axis.xyz.0);
    let axis = Unit::try_new(axis, 1e-9).ok_or_else(|| RobotError::BadNumber {
        element: format!("joint '{}' <axis xyz>", joint.name),
        value: axis.norm(),
        reason: "the axis has zero length",
    })?;
    let limit = &joint.limit;
    let (kind, mut lower, mut upper) = match joint.joint_type {
        urdf_rs::JointType::Revolute => (JointKind::Revolute, limit.lower, limit.upper),
        urdf_rs::JointType::Continuous => (JointKind::Revolute, f64::NEG_INFINITY, f64::INFINITY),
        urdf_rs::JointType::Prismatic => (JointKind::Prismatic, limit.lower, limit.upper),
        ref other => {
            return Err(RobotError::UnsupportedJoint {
                joint: joint.name.clone(),
                kind: format!("{other:?}").to_lowercase(),
            });
        }
    };
    if lower > upper {
        return Err(RobotError::BadNumber {
            element: format!("joint '{}' <limit lower>", joint.name),
            value: lower,
            reason: "lower limit above the upper limit",
        });
    }
    if lower == upper && joint.joint_type != urdf_rs::JointType::Continuous {
        warnings.push(format!(
            "joint '{}' has equal position limits ({lower}); treated as unlimited",
            joint.name
        ));
        lower = f64::NEG_INFINITY;
        upper = f64::INFINITY;
    }
    let positive_or_inf = |v: f64, what: &str, warnings: &mut Vec<String>| {
        if v > 0.0 {
            v
        } else {
            if joint.joint_type != urdf_rs::JointType::Continuous || what == "effort" {
                warnings.push(format!(
                    "joint '{}' has no {what} limit; treated as unlimited",
                    joint.name
                ));
            }
            f64::INFINITY
        }
    };
    let velocity_limit = positive_or_inf(limit.velocity, "velocity", warnings);
    let effort_limit = positive_or_inf(limit.effort, "effort", warnings);
    let (damping, friction) = joint
        .dynamics
        .as_ref()
        .map_or((0.0, 0.0), |d| (d.damping, d.friction));
    if joint.mimic.is_some() {
        warnings.push(format!(
            "joint '{}' mimics '{}'; on the chain it is simulated as an independent joint",
            joint.name,
            joint.mimic.as_ref().map_or("", |m| m.joint.as_str())
        ));
    }
    Ok(ChainJoint {
        name: joint.name.clone(),
        kind,
        origin,
        axis,
        lower,
        upper,
        velocity_limit,
        effort_limit,
        damping,
        friction,
        friction_velocity: match kind {
            JointKind::Revolute => FRICTION_VELOCITY_RAD_PER_S,
            JointKind::Prismatic => FRICTION_VELOCITY_M_PER_S,
        },
        armature: 0.0,
    })
}

/// Checks every number the dynamics uses: finite poses and axes, non-negative masses,
/// positive semi-definite inertias that satisfy the triangle inequality, sane limits.
fn validate_numbers(robot: &urdf_rs::Robot) -> Result<(), RobotError> {
    let finite = |element: String, values: &[f64]| -> Result<(), RobotError> {
        match values.iter().find(|v| !v.is_finite()) {
            Some(&value) => Err(RobotError::BadNumber {
                element,
                value,
                reason: "not a finite number",
            }),
            None => Ok(()),
        }
    };
    for link in &robot.links {
        let o = &link.inertial.origin;
        finite(
            format!("link '{}' <inertial><origin>", link.name),
            &[o.xyz.0, o.rpy.0].concat(),
        )?;
        let i = &link.inertial.inertia;
        check_mass_and_finite(
            &format!("link '{}' <inertial>", link.name),
            link.inertial.mass.value,
            [i.ixx, i.ixy, i.ixz, i.iyy, i.iyz, i.izz].into_iter(),
        )?;
        for v in &link.visual {
            finite(
                format!("link '{}' <visual><origin>", link.name),
                &[v.origin.xyz.0, v.origin.rpy.0].concat(),
            )?;
        }
        for c in &link.collision {
            finite(
                format!("link '{}' <collision><origin>", link.name),
                &[c.origin.xyz.0, c.origin.rpy.0].concat(),
            )?;
        }
    }
    for joint in &robot.joints {
        let o = &joint.origin;
        finite(
            format!("joint '{}' <origin>", joint.name),
            &[o.xyz.0, o.rpy.0].concat(),
        )?;
        finite(format!("joint '{}' <axis>", joint.name), &joint.axis.xyz.0)?;
        let l = &joint.limit;
        if matches!(
            joint.joint_type,
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Prismatic
        ) {
            finite(
                format!("joint '{}' <limit lower/upper>", joint.name),
                &[l.lower, l.upper],
            )?;
        }
        for (what, v) in [("effort", l.effort), ("velocity", l.velocity)] {
            if v.is_nan() || v < 0.0 {
                return Err(RobotError::BadNumber {
                    element: format!("joint '{}' <limit {what}>", joint.name),
                    value: v,
                    reason: "must be a non-negative number",
                });
            }
        }
        if let Some(d) = &joint.dynamics {
            for (what, v) in [("damping", d.damping), ("friction", d.friction)] {
                if !v.is_finite() || v < 0.0 {
                    return Err(RobotError::BadNumber {
                        element: format!("joint '{}' <dynamics {what}>", joint.name),
                        value: v,
                        reason: "must be a finite non-negative number",
                    });
                }
            }
        }
    }
    Ok(())
}

/// A non-negative finite mass and finite inertia entries.
fn check_mass_and_finite(
    element: &str,
    mass: f64,
    values: impl Iterator<Item = f64>,
) -> Result<(), RobotError> {
    if !mass.is_finite() || mass < 0.0 {
        return Err(RobotError::BadNumber {
            element: format!("{element} <mass>"),
            value: mass,
            reason: "mass must be finite and non-negative",
        });
    }
    for v in values {
        if !v.is_finite() {
            return Err(RobotError::BadNumber {
                element: format!("{element} <inertia>"),
                value: v,
                reason: "not a finite number",
            });
        }
    }
    Ok(())
}

/// [`check_mass_and_finite`], and a rotational inertia some rigid body can have.
fn check_inertia(
    element: &str,
    mass: f64,
    inertia: &Matrix3<f64>,
    values: impl Iterator<Item = f64>,
) -> Result<(), RobotError> {
    check_mass_and_finite(element, mass, values.chain(inertia.iter().copied()))?;
    match inertia_inconsistency(inertia) {
        Some(reason) => Err(RobotError::BadNumber {
            element: format!("{element} <inertia>"),
            value: principal_moments(inertia)[0],
            reason,
        }),
        None => Ok(()),
    }
}

fn material_rgba(
    material: Option<&urdf_rs::Material>,
    materials: &[urdf_rs::Material],
) -> Option<[f64; 4]> {
    let m = material?;
    m.color.as_ref().map(|c| c.rgba.0).or_else(|| {
        materials
            .iter()
            .find(|g| g.name == m.name)
            .and_then(|g| g.color.as_ref())
            .map(|c| c.rgba.0)
    })
}

/// A primitive of the link's inertia-equivalent box, for meshes we cannot use.
fn fallback_shape(inertia: &RigidInertia) -> Shape {
    if inertia.mass <= 0.0 {
        return Shape::Sphere { radius: 0.02 };
    }
    let d = inertia.inertia.diagonal() / inertia.mass;
    let side = |a: f64, b: f64, c: f64| (6.0 * (b + c - a)).max(0.0).sqrt().clamp(0.01, 1.0);
    Shape::Box {
        size: Vector3::new(
            side(d.x, d.y, d.z),
            side(d.y, d.x, d.z),
            side(d.z, d.x, d.y),
        ),
    }
}

/// Turns a URDF geometry into a [`Shape`]; a mesh whose file is missing becomes the
/// fallback primitive (placed at the centre of mass: the bool) with a warning.
fn resolve_shape(
    geometry: &urdf_rs::Geometry,
    (base_dir, package_path): (Option<&Path>, &[PathBuf]),
    link: &str,
    approx: &Shape,
    warnings: &mut Vec<String>,
) -> Option<(Shape, bool)> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    let shape = match geometry {
        urdf_rs::Geometry::Box { size } => Shape::Box {
            size: Vector3::from(size.0),
        },
        urdf_rs::Geometry::Cylinder { radius, length } => Shape::Cylinder {
            radius: *radius,
            length: *length,
        },
        urdf_rs::Geometry::Capsule { radius, length } => Shape::Capsule {
            radius: *radius,
            length: *length,
        },
        urdf_rs::Geometry::Sphere { radius } => Shape::Sphere { radius: *radius },
        urdf_rs::Geometry::Mesh { filename, scale } => {
            let scale = scale
                .as_ref()
                .map_or(Vector3::repeat(1.0), |s| Vector3::from(s.0));
            return match resolve_mesh_path(filename, base_dir, package_path) {
                Some(path) => Some((
                    Shape::Mesh {
                        path,
                        scale,
                        approx: Box::new(approx.clone()),
                    },
                    false,
                )),
                None => {
                    warnings.push(format!(
                        "link '{link}': mesh '{filename}' not found; using a primitive stand-in"
                    ));
                    Some((approx.clone(), true))
                }
            };
        }
    };
    let ok = match &shape {
        Shape::Box { size } => size.iter().all(|&v| positive(v)),
        Shape::Cylinder { radius, length } | Shape::Capsule { radius, length } => {
            positive(*radius) && length.is_finite() && *length >= 0.0
        }
        Shape::Sphere { radius } => positive(*radius),
        Shape::Mesh { .. } => true,
    };
    if ok {
        Some((shape, false))
    } else {
        warnings.push(format!("link '{link}': degenerate shape {shape:?} skipped"));
        None
    }
}

/// Resolves `package://pkg/rel`, `file://abs` and relative mesh paths to an existing
/// file. `package://` is searched in `package_path`, then `ROS_PACKAGE_PATH`, then the
/// URDF's directory and its ancestors (in each root: a directory named `pkg`, or the
/// root itself if it is named `pkg`).
pub fn resolve_mesh_path(
    filename: &str,
    base_dir: Option<&Path>,
    package_path: &[PathBuf],
) -> Option<PathBuf> {
    let existing = |p: PathBuf| p.is_file().then_some(p);
    if let Some(rest) = filename.strip_prefix("package://") {
        let (package, relative) = rest.split_once('/')?;
        let mut roots: Vec<PathBuf> = package_path.to_vec();
        roots.extend(
            std::env::var_os("ROS_PACKAGE_PATH")
                .map(|v| std::env::split_paths(&v).collect::<Vec<_>>())
                .unwrap_or_default(),
        );
        if let Some(dir) = base_dir {
            roots.extend(dir.ancestors().map(Path::to_path_buf));
        }
        for root in roots {
            if root.file_name().is_some_and(|n| n == package)
                && let Some(p) = existing(root.join(relative))
            {
                return Some(p);
            }
            if let Some(p) = existing(root.join(package).join(relative)) {
                return Some(p);
            }
        }
        return None;
    }
    if let Some(abs) = filename.strip_prefix("file://") {
        return existing(PathBuf::from(abs));
    }
    let path = Path::new(filename);
    if path.is_absolute() {
        existing(path.to_path_buf())
    } else {
        existing(base_dir.unwrap_or(Path::new(".")).join(path))
    }
}
