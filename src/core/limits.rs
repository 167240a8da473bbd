//! Practical ranges of the numbers the program reads from files and the command line, and
//! the checks that apply them at the boundary, so that nothing out of range reaches the
//! simulation, the planner or the control loop. Every error names the field.
//!
//! The ranges are generous for the task (a 7-joint arm of 0.86 m reach carrying an object
//! across a table) and tight enough that no value inside them can make a run allocate,
//! loop or write without bound.

use crate::recording::{RecordingSidecar, TaskScene};
use crate::skill::SkillMeta;

/// Every scene point lies within this distance of the robot base, m (the Panda reaches
/// 0.86 m).
pub const WORKSPACE_RADIUS_M: f64 = 2.0;
/// Largest obstacle or safety radius, m.
pub const MAX_RADIUS_M: f64 = 1.0;
/// Most obstacles, and most via points, in one scene.
pub const MAX_SCENE_ITEMS: usize = 64;
/// Longest simulated or planned motion, s (ten minutes; a demonstration lasts seconds).
pub const MAX_DURATION_S: f64 = 600.0;
/// Most joints of a recorded robot.
pub const MAX_JOINTS: usize = 32;
/// Highest recording rate, Hz (the physics runs at 1 kHz).
pub const MAX_RATE_HZ: f64 = 10_000.0;
/// Longest name of a recording, scenario or skill, bytes.
pub const MAX_NAME_LEN: usize = 100;
/// Stiffness the control loop may command, N/m.
pub const MAX_STIFFNESS_N_PER_M: f64 = 1e5;
/// Largest Cartesian force a file or option may ask for, N.
pub const MAX_FORCE_N: f64 = 1e4;
/// Largest speed a file may give, m/s.
pub const MAX_SPEED_M_PER_S: f64 = 10.0;
/// The controller modes a recording may name.
pub const RECORDING_MODES: [&str; 4] = ["zero-gravity", "fixed", "learned", "learned-avoid"];
/// The human-force sources a recording may name.
pub const RECORDING_SOURCES: [&str; 6] = [
    "mouse",
    "keyboard",
    "script",
    "replay",
    "manual",
    "recovered",
];

/// A value outside its range: the field's path (`scene.obstacles[0].radius_m`) and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("field `{field}`: {reason}")]
pub struct FieldError {
    pub field: String,
    pub reason: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Checks `lo <= value <= hi` (and finiteness); `unit` is printed after the bounds.
pub fn check_range(
    field: &str,
    value: f64,
    lo: f64,
    hi: f64,
    unit: &str,
) -> Result<(), FieldError> {
    if value.is_finite() && value >= lo && value <= hi {
        return Ok(());
    }
    Err(FieldError::new(
        field,
        format!("{value} is outside [{lo}, {hi}]{}", unit_suffix(unit)),
    ))
}

/// Checks `0 < value <= hi`.
pub fn check_positive(field: &str, value: f64, hi: f64, unit: &str) -> Result<(), FieldError> {
    if value.is_finite() && value > 0.0 && value <= hi {
        return Ok(());
    }
    Err(FieldError::new(
        field,
        format!(
            "{value} must be positive and at most {hi}{}",
            unit_suffix(unit)
        ),
    ))
}

fn unit_suffix(unit: &str) -> String {
    if unit.is_empty() {
        String::new()
    } else {
        format!(" {unit}")
    }
}

/// Checks `count <= max`.
pub fn check_count(field: &str, count: usize, max: usize) -> Result<(), FieldError> {
    if count <= max {
        return Ok(());
    }
    Err(FieldError::new(
        field,
        format!("{count} entries, at most {max} are allowed"),
    ))
}

/// Checks that `name` can be used as a file name inside an output directory: 1 to
/// [`MAX_NAME_LEN`] bytes of letters, digits, `-`, `_` and `.`, not starting with `.`
/// (so it cannot be `..`, hidden, or name another directory).
pub fn check_file_name(field: &str, name: &str) -> Result<(), FieldError> {
    let ok_chars = name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if !name.is_empty() && name.len() <= MAX_NAME_LEN && ok_chars && !name.starts_with('.') {
        return Ok(());
    }
    Err(FieldError::new(
        field,
        format!(
            "{name:?} is not a plain file name (1-{MAX_NAME_LEN} letters, digits, '-', '_' or '.', not starting with '.')"
        ),
    ))
}

/// Checks that a point is finite and within [`WORKSPACE_RADIUS_M`] of the base.
pub fn check_point(field: &str, p: &[f64; 3]) -> Result<(), FieldError> {
    if p.iter().any(|v| !v.is_finite()) {
        return Err(FieldError::new(field, format!("{p:?} is not finite")));
    }
    let norm = p.iter().map(|v| v * v).sum::<f64>().sqrt();
    if norm > WORKSPACE_RADIUS_M {
        return Err(FieldError::new(
            field,
            format!("{p:?} is {norm:.3} m from the robot base, more than {WORKSPACE_RADIUS_M} m"),
        ));
    }
    Ok(())
}

/// Checks a task scene: points in the workspace, radii positive, safety radii at least
/// the radii, bounded counts. `prefix` names the scene's field (`scene`; empty for a
/// scene file of its own).
pub fn check_scene(prefix: &str, scene: &TaskScene) -> Result<(), FieldError> {
    let prefix = if prefix.is_empty() {
        String::new()
    } else {
        format!("{prefix}.")
    };
    check_point(&format!("{prefix}start_m"), &scene.start_m)?;
    check_point(&format!("{prefix}goal_m"), &scene.goal_m)?;
    check_count(
        &format!("{prefix}via_points_m"),
        scene.via_points_m.len(),
        MAX_SCENE_ITEMS,
    )?;
    check_count(
        &format!("{prefix}obstacles"),
        scene.obstacles.len(),
        MAX_SCENE_ITEMS,
    )?;
    for (i, v) in scene.via_points_m.iter().enumerate() {
        check_point(&format!("{prefix}via_points_m[{i}]"), v)?;
    }
    for (i, o) in scene.obstacles.iter().enumerate() {
        let field = |name: &str| format!("{prefix}obstacles[{i}].{name}");
        check_point(&field("center_m"), &o.center_m)?;
        check_positive(&field("radius_m"), o.radius_m, MAX_RADIUS_M, "m")?;
        check_range(
            &field("safety_radius_m"),
            o.safety_radius_m,
            o.radius_m,
            MAX_RADIUS_M,
            "m (at least radius_m)",
        )?;
    }
    Ok(())
}

/// Checks a recording's sidecar (all but its format version, which the reader checks).
pub fn check_sidecar(sidecar: &RecordingSidecar) -> Result<(), FieldError> {
    check_file_name("name", &sidecar.name)?;
    check_positive("rate_hz", sidecar.rate_hz, MAX_RATE_HZ, "Hz")?;
    if sidecar.joints == 0 || sidecar.joints > MAX_JOINTS {
        return Err(FieldError::new(
            "joints",
            format!("{} is outside [1, {MAX_JOINTS}]", sidecar.joints),
        ));
    }
    check_one_of("mode", &sidecar.mode, &RECORDING_MODES)?;
    check_one_of("source", &sidecar.source, &RECORDING_SOURCES)?;
    check_range("duration_s", sidecar.duration_s, 0.0, 1e6, "s")?;
    check_scene("scene", &sidecar.scene)
}

/// Checks that `value` is one of `allowed`.
pub fn check_one_of(field: &str, value: &str, allowed: &[&str]) -> Result<(), FieldError> {
    if allowed.contains(&value) {
        return Ok(());
    }
    Err(FieldError::new(
        field,
        format!("{value:?} is not one of {}", allowed.join(", ")),
    ))
}

/// Checks everything in `skill.json` that the planner and the control loop use: finite
/// values in practical ranges, ordered bounds, a proper rotation.
pub fn check_skill_meta(meta: &SkillMeta) -> Result<(), FieldError> {
    check_range("lead_m", meta.lead_m, 0.0, 10.0, "m")?;
    check_positive("duration_s", meta.duration_s, MAX_DURATION_S, "s")?;
    check_positive("full_push_n", meta.full_push_n, MAX_FORCE_N, "N")?;
    check_positive("force_limit_n", meta.force_limit_n, MAX_FORCE_N, "N")?;
    let r = nalgebra::Matrix3::from_fn(|i, j| meta.model_rotation[i][j]);
    if r.iter().any(|v| !v.is_finite()) {
        return Err(FieldError::new("model_rotation", "has a non-finite entry"));
    }
    let orthogonality = (r * r.transpose() - nalgebra::Matrix3::identity())
        .abs()
        .max();
    if orthogonality > 1e-6 || (r.determinant() - 1.0).abs() > 1e-6 {
        return Err(FieldError::new(
            "model_rotation",
            format!(
                "is not a rotation (|R R^T - I| = {orthogonality:.3e}, det = {:.6})",
                r.determinant()
            ),
        ));
    }
    let [lo, hi] = meta.stiffness_range_n_per_m;
    check_range(
        "stiffness_range_n_per_m[0]",
        lo,
        0.0,
        MAX_STIFFNESS_N_PER_M,
        "N/m",
    )?;
    check_range(
        "stiffness_range_n_per_m[1]",
        hi,
        lo,
        MAX_STIFFNESS_N_PER_M,
        "N/m (at least the lower bound)",
    )?;
    for (name, bound, limit, unit) in [
        ("xd_box", &meta.xd_box, MAX_SPEED_M_PER_S, "m/s"),
        ("f_e_box", &meta.f_e_box, MAX_FORCE_N, "N"),
        ("x_box", &meta.x_box, WORKSPACE_RADIUS_M, "m"),
    ] {
        for (axis, (&lo, &hi)) in bound[0].iter().zip(&bound[1]).enumerate() {
            check_range(&format!("{name}[0][{axis}]"), lo, -limit, limit, unit)?;
            check_range(
                &format!("{name}[1][{axis}]"),
                hi,
                lo,
                limit,
                &format!("{unit} (at least {name}[0][{axis}])"),
            )?;
        }
    }
    check_count("recordings", meta.recordings.len(), 100_000)?;
    if let Some(tank) = &meta.energy_tank {
        tank.check()
            .map_err(|reason| FieldError::new("energy_tank", reason))?;
    }
    check_scene("scene", &meta.scene)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::{SceneObstacle, transport_scene};

    #[test]
    fn the_transport_scene_passes_and_its_neighbours_fail_by_field() {
        check_scene("scene", &transport_scene()).unwrap();
        let mut far = transport_scene();
        far.via_points_m.push([1e30, 0.0, 0.0]);
        let err = check_scene("scene", &far).unwrap_err().to_string();
        assert!(err.contains("scene.via_points_m[0]"), "{err}");
        let mut edge = transport_scene();
        edge.via_points_m.push([0.0, 0.0, WORKSPACE_RADIUS_M]);
        check_scene("scene", &edge).unwrap();
        edge.via_points_m[0][2] = WORKSPACE_RADIUS_M * 1.001;
        assert!(check_scene("scene", &edge).is_err());
        let mut negative = transport_scene();
        negative.obstacles[0].radius_m = -0.04;
        let err = check_scene("scene", &negative).unwrap_err().to_string();
        assert!(err.contains("scene.obstacles[0].radius_m"), "{err}");
        let mut inside = transport_scene();
        inside.obstacles[0].safety_radius_m = 0.03;
        let err = check_scene("scene", &inside).unwrap_err().to_string();
        assert!(err.contains("safety_radius_m"), "{err}");
        let mut many = transport_scene();
        many.obstacles = vec![
            SceneObstacle {
                center_m: [0.5, 0.0, 0.2],
                radius_m: 0.01,
                safety_radius_m: 0.01,
            };
            MAX_SCENE_ITEMS + 1
        ];
        assert!(check_scene("scene", &many).is_err());
        many.obstacles.pop();
        check_scene("scene", &many).unwrap();
    }

    #[test]
    fn file_names_stay_inside_their_directory() {
        for good in ["demo-00", "transport", "a.b_c-1", "x"] {
            check_file_name("name", good).unwrap();
        }
        let long = "a".repeat(MAX_NAME_LEN + 1);
        for bad in [
            "", "..", "../../x", "a/b", "a\\b", ".hidden", "/abs", "a b", "a\0b", &long,
        ] {
            assert!(check_file_name("name", bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn ranges_reject_non_finite_values_and_accept_their_bounds() {
        check_range("f", 0.0, 0.0, 1.0, "").unwrap();
        check_range("f", 1.0, 0.0, 1.0, "").unwrap();
        for bad in [f64::NAN, f64::INFINITY, -1e-12, 1.0 + 1e-12] {
            assert!(check_range("f", bad, 0.0, 1.0, "").is_err(), "{bad}");
        }
        assert!(check_positive("f", 0.0, 1.0, "").is_err());
        check_positive("f", 1e-300, 1.0, "").unwrap();
    }
}
