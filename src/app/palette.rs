//! The app's colours, in one place: the scene and the arm, the scene editor's markers and
//! the planned reference, the human's force arrows.

use bevy::prelude::*;

// The scene and the arm.
pub const TABLE: Color = Color::srgb(0.55, 0.38, 0.22);
pub const FLOOR: Color = Color::srgb(0.35, 0.37, 0.40);
pub const ARM: Color = Color::srgb(0.92, 0.92, 0.94);
pub const ARM_JOINT: Color = Color::srgb(0.15, 0.15, 0.17);

// The scene editor's markers.
pub const START: Color = Color::srgb(0.1, 0.7, 0.2);
pub const GOAL: Color = Color::srgb(0.85, 0.15, 0.15);
pub const VIA: Color = Color::srgb(0.1, 0.5, 0.9);
pub const OBSTACLE: Color = Color::srgb(0.55, 0.2, 0.65);
pub const SAFETY: Color = Color::srgba(0.85, 0.35, 0.9, 0.6);
pub const HOVER: Color = Color::srgb(1.0, 0.9, 0.1);
/// The learned reference and its tangent points.
pub const PLAN: Color = Color::srgb(0.0, 0.8, 0.8);

// The human's forces and the scripted human's path.
pub const TEACHER: Color = Color::srgb(0.1, 0.75, 0.25);
pub const PARTNER: Color = Color::srgb(0.95, 0.55, 0.1);
pub const CLIPPED: Color = Color::srgb(0.9, 0.1, 0.1);
pub const DRAG: Color = Color::srgb(0.2, 0.4, 0.95);
pub const SCRIPT_PATH: Color = Color::srgb(0.6, 0.3, 0.8);
