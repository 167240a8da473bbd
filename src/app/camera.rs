//! An orbit camera on the mouse: right-drag orbits, middle-drag (or shift + right-drag)
//! pans, the wheel zooms. The left button is left free for grabbing and placing things.

use bevy::input::mouse::{AccumulatedMouseMotion, AccumulatedMouseScroll, MouseScrollUnit};
use bevy::prelude::*;

use super::FrameSystems;

/// The orbit state: the camera looks at `focus` from `radius` away at `yaw`, `pitch`.
#[derive(Component, Debug, Clone)]
pub struct OrbitCamera {
    pub focus: Vec3,
    pub radius: f32,
    /// Rotation about world Y, rad.
    pub yaw: f32,
    /// Elevation above the horizontal, rad.
    pub pitch: f32,
}

impl Default for OrbitCamera {
    fn default() -> Self {
        Self {
            focus: Vec3::new(0.3, 0.35, 0.0),
            radius: 2.4,
            yaw: 0.75,
            pitch: 0.45,
        }
    }
}

impl OrbitCamera {
    /// The camera transform for this orbit state.
    pub fn transform(&self) -> Transform {
        let rotation = Quat::from_euler(EulerRot::YXZ, self.yaw, -self.pitch, 0.0);
        let eye = self.focus + rotation * Vec3::new(0.0, 0.0, self.radius);
        Transform::from_translation(eye).looking_at(self.focus, Vec3::Y)
    }
}

pub(super) fn plugin(app: &mut App) {
    app.add_systems(Startup, spawn_camera)
        .add_systems(Update, orbit_with_mouse.in_set(FrameSystems::Camera));
}

fn spawn_camera(mut commands: Commands) {
    let orbit = OrbitCamera::default();
    commands.spawn((
        Name::new("camera"),
        Camera3d::default(),
        orbit.transform(),
        orbit,
    ));
}

fn orbit_with_mouse(
    buttons: Res<ButtonInput<MouseButton>>,
    keys: Res<ButtonInput<KeyCode>>,
    motion: Res<AccumulatedMouseMotion>,
    scroll: Res<AccumulatedMouseScroll>,
    mut cameras: Query<(&mut OrbitCamera, &mut Transform)>,
) {
    let shift = keys.pressed(KeyCode::ShiftLeft) || keys.pressed(KeyCode::ShiftRight);
    let delta = motion.delta;
    let wheel = match scroll.unit {
        MouseScrollUnit::Line => scroll.delta.y,
        MouseScrollUnit::Pixel => scroll.delta.y / 40.0,
    };
    for (mut orbit, mut transform) in &mut cameras {
        let pan =
            buttons.pressed(MouseButton::Middle) || (shift && buttons.pressed(MouseButton::Right));
        if pan && delta != Vec2::ZERO {
            let right = transform.right();
            let up = transform.up();
            let scale = orbit.radius * 0.0015;
            orbit.focus += (-delta.x * *right + delta.y * *up) * scale;
        } else if buttons.pressed(MouseButton::Right) && delta != Vec2::ZERO {
            orbit.yaw -= delta.x * 0.005;
            orbit.pitch = (orbit.pitch + delta.y * 0.005).clamp(-1.5, 1.5);
        }
        if wheel != 0.0 {
            orbit.radius = (orbit.radius * (1.0 - 0.1 * wheel)).clamp(0.3, 20.0);
        }
        *transform = orbit.transform();
    }
}
